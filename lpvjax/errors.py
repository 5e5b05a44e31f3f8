"""Exception and warning types of lpvjax, in one place.  Every error says what was wrong and how to fix it.

The hierarchy::

    ValueError
    └── LpvjaxError                      base of every lpvjax error
        ├── DataError                    bad input: a file, array, option, knot  (CLI exit 2)
        │   ├── ExcitationError          the data do not excite the model enough
        │   ├── ModelFileError           a model file cannot be read
        │   ├── SubspaceError            bad input to subspace identification
        │   ├── DiagnoseError            the tests cannot be diagnosed as asked
        │   ├── CellParameterError       a synthetic cell's parameters are invalid
        │   └── PhysicsCampaignError     bad settings of a physics-based campaign
        └── FitError                     identification/refinement produced no model  (CLI exit 1)
            └── UnstableModelError       (also a SubspaceError) the identified A is too unstable

    UserWarning
    ├── DataWarning                      legal data that look wrong
    └── SubspaceWarning                  subspace identification took a fallback path

:data:`EXIT_BY_CLASS` and :func:`exit_code` are the one mapping from these classes to the exit status of
the command line (:mod:`lpvjax.cli`).  ``LpvjaxError`` stays a ``ValueError`` so that code written
against ``except ValueError`` keeps working.
"""

from __future__ import annotations

#: Exit statuses of the command line: success, a fit or computation failed, bad input, interrupted.
EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class LpvjaxError(ValueError):
    """Base class of lpvjax's errors (a ``ValueError``).

    Raised as such it means bad input (CLI exit 2); the subclasses :class:`DataError` and
    :class:`FitError` say which kind of failure it is.
    """


class DataError(LpvjaxError):
    """Bad input: a campaign folder, CSV file, array, option or SoC knot is malformed.

    The message names the file, the column and the row (1-based line number
    of the CSV file, header = line 1) or the sample index of an array.
    """


class FitError(LpvjaxError):
    """Identification or refinement ran on valid input but could not produce a model."""


class OrderError(FitError):
    """The order asked for has no RC reading (complex modes, or modes that meet at a bound).

    ``reason`` is that cause alone, without the advice of the message.
    """

    def __init__(self, message: str, reason: str = ""):
        super().__init__(message)
        self.reason = reason


class ExcitationError(DataError):
    """The scheduling input is not persistently exciting enough to identify.

    ``knots`` are the SoC knots whose spline channels the check found zero, flat or
    collinear (empty when no knot channel is to blame), so that a caller can identify
    without them (:func:`lpvjax.pipeline.fit_campaign` does, per temperature).
    """

    def __init__(self, message: str, knots: tuple[float, ...] = ()):
        super().__init__(message)
        self.knots = tuple(float(k) for k in knots)


class ModelFileError(DataError):
    """A model file cannot be read."""


class SubspaceError(DataError):
    """Bad input to subspace identification (the message says the fix)."""


class UnstableModelError(SubspaceError, FitError):
    """The identified ``A`` is too unstable to fit ``B``, ``D`` and ``x0`` by simulation."""


class DiagnoseError(DataError):
    """The model and tests cannot be diagnosed as asked (too little data, unknown effect, ...)."""


class CellParameterError(DataError):
    """A synthetic cell's parameters or an effect's configuration are invalid."""


class PhysicsCampaignError(DataError):
    """Bad settings for a physics-based campaign (the message says the fix)."""


class DataWarning(UserWarning):
    """Data that is legal but looks wrong (mA instead of A, flipped sign ...)."""


class SubspaceWarning(UserWarning):
    """Subspace identification went on, but on a fallback path or with a suspicious result."""


#: Exception class -> CLI exit status, most specific first (the first ``isinstance`` match wins).
EXIT_BY_CLASS: tuple[tuple[type[BaseException], int], ...] = (
    (KeyboardInterrupt, EXIT_INTERRUPTED),
    (FitError, EXIT_FAILED),
    (LpvjaxError, EXIT_BAD_INPUT),
    (FileNotFoundError, EXIT_BAD_INPUT),
    (Exception, EXIT_FAILED),
)


def exit_code(error: BaseException) -> int:
    """The command-line exit status of ``error``, by its class (see :data:`EXIT_BY_CLASS`).

    Args:
        error: the exception that ended a command.

    Returns:
        130 for an interrupt, 1 for a :class:`FitError` or an unexpected exception, 2 for any
        other :class:`LpvjaxError` (bad input) or a missing file.
    """
    for cls, code in EXIT_BY_CLASS:
        if isinstance(error, cls):
            return code
    return EXIT_FAILED
