"""Exception types.  Every error says what was wrong and how to fix it."""

from __future__ import annotations


class LpvjaxError(ValueError):
    """Base class of lpvjax's input errors (a ``ValueError``)."""


class DataError(LpvjaxError):
    """A campaign folder, CSV file or array is malformed.

    The message names the file, the column and the row (1-based line number
    of the CSV file, header = line 1) or the sample index of an array.
    """


class ExcitationError(LpvjaxError):
    """The scheduling input is not persistently exciting enough to identify."""


class DataWarning(UserWarning):
    """Data that is legal but looks wrong (mA instead of A, flipped sign ...)."""
