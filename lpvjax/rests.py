"""The OCV that the tests read at rest: a model-free check of the OCV table over temperature.

A cycler test starts after a soak at its temperature, so the cell is relaxed during the
rest that opens the test: its voltage there *is* the OCV at the test's initial SoC and
temperature.  :func:`leading_rests` reads it against the campaign's OCV table,
``V - OCV(z0, T)`` (mV), one reading per test that opens with a rest of at least
``min_rest_s``; :func:`temperature_slopes` fits ``offset = c + s (T - reference_c)`` to the
readings that start at the same SoC, so ``s`` (mV/K) is the temperature dependence of the
OCV that the table lacks (the entropic coefficient where the table was measured at one
temperature) and ``c`` the table's error at ``reference_c`` (an SoC error, hysteresis).

This is the potentiometric measurement of an entropic coefficient, from rests the tests
already hold.  :func:`lpvjax.diagnose` uses it as direct evidence for or against an effect
that changes the rested voltage with temperature (``Effect.rest_slope_mv_per_k``): the model's
own slow branches can absorb such an offset on the tests it was fitted to, so that the RMS
error alone no longer shows it (the DFN entropic campaign of the README).

:func:`longest_rest_s` is how long the tests rest at most: the slowest relaxation they can
show (:func:`lpvjax.diagnose.repair` caps the base model's time constants by it).

Host-side numpy; nothing is jitted.  Units: s, A, V at the API; readings in mV.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._constants import REST_C_RATE
from ._stats import lag1_autocorrelation
from .data import Test, soc
from .errors import LpvjaxError
from .ocv import OCVTable

__all__ = ["MIN_REST_S", "RestReading", "RestSlope", "leading_rests", "longest_rest_s", "rest_threshold_a",
           "temperature_slopes"]

#: Shortest opening rest (s) read as an OCV.
MIN_REST_S = 60.0
#: Readings whose initial SoCs differ by at most this share one SoC group.
SOC_TOLERANCE = 0.05
#: Smallest temperature span (K) of a group for a slope.
MIN_SPAN_K = 10.0
#: A slope is significant when it exceeds this many standard errors ...
SLOPE_SIGMAS = 4.0
#: ... and this magnitude (mV/K): below it an entropic term moves the OCV by less than
#: 1 mV over a 20 K span.
MIN_SLOPE_MV_PER_K = 0.05
#: Floor (mV) of a reading's standard error: a cycler's voltage resolution and the OCV
#: table's own interpolation error, which no number of samples averages away.
READING_FLOOR_MV = 0.1
#: A sample rests where ``|i|`` is below ``rest_c_rate`` (C-rate) times the capacity, or below this
#: many standard deviations of the current's noise at rest, if that is larger: a small cell's
#: recorded current can be noisier than its rest threshold (5 mA on 0.17 Ah is 0.03 C).
REST_NOISE_SIGMAS = 5.0
#: The noise at rest is estimated from the samples whose ``|i|`` is below this C-rate.
NEAR_ZERO_C_RATE = 0.1
#: The two robust scales of :func:`rest_threshold_a` must agree within this factor to be noise.
NOISE_SCALE_AGREEMENT = 1.5
#: A rest whose voltage still drifts by more than this (mV) over its second half, and by more
#: than 4 standard errors of that drift, is not relaxed (e.g. a test that starts right after a
#: charge): its reading is kept but left out of :func:`temperature_slopes`.
MAX_DRIFT_MV = 1.0


@dataclass(frozen=True, kw_only=True)
class RestReading:
    """One test's opening rest, read against the OCV table.

    Attributes:
        source: the test's file.
        temperature_c: its soak temperature (degC).
        soc: its initial SoC (fraction).
        offset_mv: mean of ``V - OCV(soc, temperature_c)`` over the second half of the rest (mV).
        se_mv: its standard error (mV): the scatter over that half, for its effective number of
            samples (lag-1 autocorrelation), at least :data:`READING_FLOOR_MV`.
        rest_s: the rest's length (s).
        samples: samples averaged.
        drift_mv: how much the voltage moves over that half (mV, a least-squares line).
        relaxed: whether that drift is within :data:`MAX_DRIFT_MV` or its noise (4 standard
            errors); an unrelaxed reading is not used for a slope.
    """

    source: str
    temperature_c: float
    soc: float
    offset_mv: float
    se_mv: float
    rest_s: float
    samples: int
    drift_mv: float = 0.0
    relaxed: bool = True

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True, kw_only=True)
class RestSlope:
    """The temperature dependence of the rested voltage at one initial SoC.

    Attributes:
        soc: mean initial SoC of the group.
        slope_mv_per_k: ``s`` of ``offset = c + s (T - reference_c)`` (mV/K), weighted least squares.
        se_mv_per_k: its standard error (mV/K), scaled up by the scatter about the line when that
            exceeds the readings' own errors.
        offset_mv: ``c``, the table's error at ``reference_c`` (mV).
        reference_c: the reference temperature (degC).
        temperatures_c, sources: the readings used.
    """

    soc: float
    slope_mv_per_k: float
    se_mv_per_k: float
    offset_mv: float
    reference_c: float
    temperatures_c: tuple[float, ...]
    sources: tuple[str, ...]

    @property
    def significant(self) -> bool:
        """Whether the rests show a temperature dependence (:data:`SLOPE_SIGMAS`, :data:`MIN_SLOPE_MV_PER_K`)."""
        s = abs(self.slope_mv_per_k)
        return bool(s > SLOPE_SIGMAS * self.se_mv_per_k and s >= MIN_SLOPE_MV_PER_K)

    def tolerance_mv_per_k(self) -> float:
        """How far (mV/K) a model's slope at this SoC may lie from the measured one and still agree."""
        return max(SLOPE_SIGMAS * self.se_mv_per_k, 0.5 * abs(self.slope_mv_per_k), MIN_SLOPE_MV_PER_K)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["significant"] = self.significant
        return d

    def describe(self) -> str:
        span = f"{min(self.temperatures_c):g} to {max(self.temperatures_c):g} degC"
        return (f"SoC {self.soc:.2f}: {self.slope_mv_per_k:+.3f} +- {self.se_mv_per_k:.3f} mV/K over {span} "
                f"({len(self.sources)} tests; {self.offset_mv:+.2f} mV at {self.reference_c:g} degC)"
                + ("" if self.significant else ", not significant"))


def _check_rest_c_rate(where: str, rest_c_rate: float) -> None:
    if not (np.isfinite(rest_c_rate) and rest_c_rate > 0):
        raise LpvjaxError(f"{where}: rest_c_rate = {rest_c_rate!r} must be a positive C-rate.")


def rest_threshold_a(test: Test, rest_c_rate: float = REST_C_RATE) -> float:
    """The current (A) below which a sample of ``test`` rests: ``rest_c_rate`` (C-rate) times its
    capacity, or :data:`REST_NOISE_SIGMAS` times the current's noise at rest if that is larger.

    The noise is estimated from the samples below :data:`NEAR_ZERO_C_RATE` by two robust scales:
    ``1.4826 median |i|`` (a small constant load, such as a C/30 OCV discharge, inflates it) and
    ``1.4826 median |di| / sqrt(2)`` over consecutive such samples (a load that varies from
    sample to sample inflates it).  For white noise about a commanded zero current the two
    agree; the smaller is used where they agree within :data:`NOISE_SCALE_AGREEMENT`, and no
    noise estimate otherwise (nor with fewer than 10 such samples)."""
    _check_rest_c_rate("rest_threshold_a", rest_c_rate)
    i = np.asarray(test.current_a, np.float64)
    q = float(test.capacity_ah)
    near = np.abs(i) < NEAR_ZERO_C_RATE * q
    pairs = near[1:] & near[:-1]
    sigma = 0.0
    if near.sum() >= 10 and pairs.sum() >= 10:
        level = 1.4826 * float(np.median(np.abs(i[near])))
        step = 1.4826 * float(np.median(np.abs(np.diff(i)[pairs]))) / np.sqrt(2.0)
        if max(level, step) <= NOISE_SCALE_AGREEMENT * min(level, step):
            sigma = min(level, step)
    return max(rest_c_rate * q, REST_NOISE_SIGMAS * sigma)


def _reading(test: Test, ocv: OCVTable, min_rest_s: float, rest_c_rate: float) -> RestReading | None:
    i = np.asarray(test.current_a, np.float64)
    t = np.asarray(test.time_s, np.float64)
    loaded = np.abs(i) >= rest_threshold_a(test, rest_c_rate)
    n = int(np.argmax(loaded)) if loaded.any() else i.size
    if n < 4 or t[n - 1] - t[0] < min_rest_s:
        return None
    z = soc(test, check=False)[:n]
    lo, hi = ocv.soc_range
    if z.min() < lo or z.max() > hi:
        return None  # outside the table: nothing to read it against
    half = slice(n // 2, n)
    temp = np.full(z[half].shape, float(test.temperature_c))
    d = 1e3 * (np.asarray(test.voltage_v, np.float64)[half] - np.asarray(ocv(z[half], temp, extrapolate=True)))
    r = d - d.mean()
    rho = lag1_autocorrelation(r, cap=0.99)
    n_eff = max(d.size * (1.0 - rho) / (1.0 + rho), 1.0)
    se = max(float(d.std()) / np.sqrt(n_eff), READING_FLOOR_MV)
    # relaxation: the drift of a least-squares line over the half, against the noise about that line
    th = t[half] - t[half].mean()
    span, sxx = float(t[n - 1] - t[half][0]), float(th @ th)
    slope = float(th @ r) / sxx if sxx > 0 else 0.0
    drift = slope * span
    e = r - slope * th
    rho_e = lag1_autocorrelation(e, cap=0.99)
    noise = float(e.std()) * np.sqrt((1.0 + rho_e) / (1.0 - rho_e) / sxx) * span if sxx > 0 else 0.0
    return RestReading(source=test.source, temperature_c=float(test.temperature_c), soc=float(z[0]),
                       offset_mv=float(d.mean()), se_mv=se, rest_s=float(t[n - 1] - t[0]), samples=int(d.size),
                       drift_mv=float(drift), relaxed=bool(abs(drift) <= max(MAX_DRIFT_MV, 4.0 * noise)))


def leading_rests(
    tests: Sequence[Test], ocv: OCVTable, *, min_rest_s: float = MIN_REST_S, rest_c_rate: float = REST_C_RATE,
) -> tuple[RestReading, ...]:
    """Read the opening rest of every test that has one against ``ocv``.

    A test's opening rest is its samples before the current first reaches
    :func:`rest_threshold_a` (``rest_c_rate`` in C-rate, or the noise at rest); it is read when
    it lasts at least ``min_rest_s`` seconds and its SoC lies inside the table.  Tests without
    one are left out (the result may be empty).
    """
    if not (np.isfinite(min_rest_s) and min_rest_s > 0):
        raise LpvjaxError(f"leading_rests: min_rest_s = {min_rest_s!r} must be a positive number of seconds.")
    _check_rest_c_rate("leading_rests", rest_c_rate)
    out = (_reading(t, ocv, float(min_rest_s), float(rest_c_rate)) for t in tests)
    return tuple(r for r in out if r is not None)


def longest_rest_s(tests: Sequence[Test], *, rest_c_rate: float = REST_C_RATE) -> float:
    """The longest rest (s) of any of ``tests``: consecutive samples with ``|i|`` below
    :func:`rest_threshold_a` (``rest_c_rate``, or the noise at rest), each held until the next
    sample; 0 if none rests."""
    _check_rest_c_rate("longest_rest_s", rest_c_rate)
    best = 0.0
    for test in tests:
        t = np.asarray(test.time_s, np.float64)
        rest = np.abs(np.asarray(test.current_a, np.float64)) < rest_threshold_a(test, rest_c_rate)
        held = np.cumsum(np.where(rest, np.diff(t, append=t[-1]), 0.0))
        since_load = held - np.maximum.accumulate(np.where(rest, 0.0, held))  # rest time since the last load
        best = max(best, float(since_load.max(initial=0.0)))
    return best


def _slope(group: Sequence[RestReading], reference_c: float) -> RestSlope:
    x = np.array([r.temperature_c - reference_c for r in group])
    y = np.array([r.offset_mv for r in group])
    w = 1.0 / np.array([r.se_mv for r in group]) ** 2
    a = np.stack([np.ones_like(x), x], axis=1)
    cov = np.linalg.inv(a.T @ (w[:, None] * a))
    c, s = cov @ (a.T @ (w * y))
    dof = len(group) - 2
    chi2 = float(np.sum(w * (y - c - s * x) ** 2))
    scale = max(chi2 / dof, 1.0) if dof > 0 else 1.0
    return RestSlope(soc=float(np.mean([r.soc for r in group])), slope_mv_per_k=float(s),
                     se_mv_per_k=float(np.sqrt(cov[1, 1] * scale)), offset_mv=float(c), reference_c=float(reference_c),
                     temperatures_c=tuple(r.temperature_c for r in group), sources=tuple(r.source for r in group))


def temperature_slopes(
    readings: Sequence[RestReading], *, reference_c: float = 25.0, soc_tolerance: float = SOC_TOLERANCE,
    min_span_k: float = MIN_SPAN_K,
) -> tuple[RestSlope, ...]:
    """The rested voltage's temperature slope at each initial SoC that readings share.

    Readings are grouped by initial SoC (each group spans at most ``soc_tolerance``, from its
    lowest SoC); a group whose temperatures span at least ``min_span_k`` gets a
    :class:`RestSlope`.  With two distinct temperatures the line goes through them; with more
    its scatter scales the standard error.  Readings of rests that are not relaxed
    (``RestReading.relaxed``) are left out.
    """
    if not np.isfinite(reference_c):
        raise LpvjaxError(f"temperature_slopes: reference_c = {reference_c!r} must be a finite temperature (degC).")
    if not (np.isfinite(soc_tolerance) and 0 <= soc_tolerance < 1):
        raise LpvjaxError(f"temperature_slopes: soc_tolerance = {soc_tolerance!r} must be an SoC span in [0, 1).")
    if not (np.isfinite(min_span_k) and min_span_k > 0):
        raise LpvjaxError(f"temperature_slopes: min_span_k = {min_span_k!r} must be a positive span of kelvin.")
    out = []
    pending = sorted((r for r in readings if r.relaxed), key=lambda r: r.soc)
    while pending:
        group = [r for r in pending if r.soc <= pending[0].soc + soc_tolerance]
        pending = pending[len(group):]
        temps = [r.temperature_c for r in group]
        if max(temps) - min(temps) >= min_span_k:
            out.append(_slope(group, reference_c))
    return tuple(out)
