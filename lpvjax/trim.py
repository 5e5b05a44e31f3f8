"""The end-of-discharge knee: where a test leaves the range a linear over-voltage model can follow.

Near the bottom of a discharge the OCV falls steeply and the over-voltage
grows far faster than the current (diffusion limitation, the voltage
cut-off): a few hundred samples there carry errors of hundreds of mV that
no LPV model of the paper's class can follow, and in a least-squares fit
they outweigh the whole rest of the test.  :func:`knee` finds that tail
from the data alone, and :func:`trim` cuts it; identification and scoring
both use it and report it (nothing is dropped silently).

The rule: let ``y_ref`` be the largest ``|y|`` (over-voltage, V) in the
upper ``1 - tail_fraction`` of the test's SoC span.  The knee is the first
sample in the lowest ``tail_fraction`` of the span whose ``|y|`` exceeds
``factor * y_ref``; the trim starts at the beginning of the load segment
that contains it (just after the preceding rest).  A test without such a
sample is kept whole.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from .data import Test, make_test, soc
from .ocv import overvoltage

#: Key of :attr:`Test.extra` that marks a test :func:`trim` cut (with the seconds cut).
TRIMMED_KEY = "knee_trimmed_s"

#: Defaults of :func:`knee`.
KNEE_FACTOR = 2.0
KNEE_TAIL_FRACTION = 0.25


@dataclass(frozen=True)
class Knee:
    """Where a test's end-of-discharge knee starts.

    Attributes:
        source: the test.
        index: first sample trimmed (the test keeps samples ``[0, index)``).
        time_s: its time stamp (s).
        soc: its coulomb-counted SoC (fraction).
        reference_mv: largest |over-voltage| (mV) in the upper part of the SoC span.
        peak_mv: largest |over-voltage| (mV) in the trimmed tail.
        trimmed_s: duration trimmed (s).
    """

    source: str
    index: int
    time_s: float
    soc: float
    reference_mv: float
    peak_mv: float
    trimmed_s: float

    def describe(self) -> str:
        return (
            f"{self.source}: trimmed the last {self.trimmed_s:.0f} s (from t = {self.time_s:.0f} s, SoC "
            f"{self.soc:.3f}): the end-of-discharge knee, where |over-voltage| reaches {self.peak_mv:.0f} mV "
            f"against at most {self.reference_mv:.0f} mV higher up, beyond what a linear model follows"
        )


def knee(test: Test, ocv, *, factor: float = KNEE_FACTOR, tail_fraction: float = KNEE_TAIL_FRACTION) -> Knee | None:
    """The end-of-discharge knee of ``test`` (see the module docstring), or ``None``.

    A test that :func:`trim` already cut has none (trimming is idempotent).
    """
    if any(k == TRIMMED_KEY for k, _ in test.extra):
        return None
    z = soc(test)
    y = np.abs(overvoltage(test, ocv, extrapolate=True))
    lo, hi = float(z.min()), float(z.max())
    edge = lo + tail_fraction * (hi - lo)
    upper = z > edge
    if not upper.any() or not (~upper).any():
        return None
    y_ref = float(y[upper].max())
    over = np.flatnonzero((~upper) & (y > factor * y_ref))
    if over.size == 0:
        return None
    k = int(over[0])
    rest = np.flatnonzero(np.abs(test.current_a[:k]) <= 1e-3 * max(np.abs(test.current_a).max(), 1e-12) + 0.01 * test.capacity_ah)
    start = int(rest[-1]) + 1 if rest.size else k
    return Knee(
        source=test.source.rsplit("/", 1)[-1],
        index=start,
        time_s=float(test.time_s[start]),
        soc=float(z[start]),
        reference_mv=1e3 * y_ref,
        peak_mv=1e3 * float(y[start:].max()),
        trimmed_s=float(test.time_s[-1] - test.time_s[start]),
    )


def trim(test: Test, at: Knee | None) -> Test:
    """``test`` without its samples from ``at.index`` on (the test itself when ``at`` is None)."""
    if at is None:
        return test
    k = at.index
    return make_test(
        test.time_s[:k], test.current_a[:k], test.voltage_v[:k], temperature_c=test.temperature_c,
        initial_soc=test.initial_soc, capacity_ah=test.capacity_ah,
        coulombic_efficiency=test.coulombic_efficiency, role=test.role,
        measured_temperature_c=None if test.measured_temperature_c is None else test.measured_temperature_c[:k],
        source=test.source, extra=test.extra + ((TRIMMED_KEY, json.dumps(at.trimmed_s)),),
    )


def trim_knees(tests, ocv) -> tuple[list[Test], tuple[Knee, ...]]:
    """Every test without its knee, and the knees found (to report)."""
    found = [knee(t, ocv) for t in tests]
    return [trim(t, k) for t, k in zip(tests, found)], tuple(k for k in found if k is not None)
