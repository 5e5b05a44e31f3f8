"""Test records: construction with validation, coulomb counting, resampling.

A :class:`Test` is one cycler test on one cell: time stamps (s), current (A,
positive on discharge), terminal voltage (V), the soak temperature (degC),
the SoC at the first sample and the capacity/coulombic efficiency used to
count charge.  Arrays are ``numpy`` float64 at this edge of the library.

Time convention (zero-order hold): sample ``k`` holds its current and voltage
over ``[t_k, t_{k+1})``.  Coulomb counting and resampling both follow it, so
resampling by window averaging conserves charge exactly.  A gap in time (a
step longer than :data:`GAP_FACTOR` median periods and :data:`GAP_MIN_S`
seconds) is treated the same way, the sample before it held over the whole
gap; :func:`make_test` warns about it, with the current and charge held, so
that a test can be split there when the cell did something else.

Reading and writing campaign folders lives in :mod:`lpvjax.campaign`.
"""

from __future__ import annotations

import warnings
from typing import Literal

import equinox as eqx
import numpy as np

from .errors import DataError, DataWarning

Role = Literal["fit", "validate", "ocv-test"]
ROLES: tuple[str, ...] = ("fit", "validate", "ocv-test")

#: Allowed SoC excursion during coulomb counting before it is called an error.
SOC_TOLERANCE = 0.02
#: Terminal voltage bounds (V) accepted for a single cell.
VOLTAGE_RANGE = (0.0, 5.0)
#: Largest coulombic efficiency accepted; values in (1, 1.02] get a warning (measurement error).
MAX_COULOMBIC_EFFICIENCY = 1.02
#: A time step longer than GAP_FACTOR median periods and GAP_MIN_S seconds is a gap (warned about).
GAP_FACTOR = 10.0
GAP_MIN_S = 300.0


class Test(eqx.Module):
    """One isothermal cycler test (arrays in SI units, numpy float64).

    Attributes:
        time_s: sample times (s), strictly increasing, shape (N,).
        current_a: current (A), positive on discharge, shape (N,).
        voltage_v: terminal voltage (V), shape (N,).
        temperature_c: soak / chamber temperature of the test (degC).
        initial_soc: SoC at the first sample (fraction, 0..1).
        capacity_ah: capacity used for coulomb counting (Ah).
        coulombic_efficiency: efficiency applied to charging current only.
        role: ``"fit"``, ``"validate"`` or ``"ocv-test"``.
        measured_temperature_c: measured cell temperature (degC), or None.
        source: where the test came from (file path or ``"<array>"``).
        extra: other manifest keys of the dataset entry, as
            ``((key, json_text), ...)`` so that a round trip keeps them.
    """

    __test__ = False  # not a pytest test class

    time_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    temperature_c: float
    initial_soc: float
    capacity_ah: float
    coulombic_efficiency: float = 1.0
    role: str = eqx.field(default="fit", static=True)
    measured_temperature_c: np.ndarray | None = None
    source: str = eqx.field(default="<array>", static=True)
    extra: tuple[tuple[str, str], ...] = eqx.field(default=(), static=True)

    @property
    def n_samples(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])


# --------------------------------------------------------------------------
# validation


def first_out_of_range(x: np.ndarray, lo: float, hi: float) -> tuple[int, int] | None:
    """``(index of the first sample outside [lo, hi], how many are)``, or None when all are inside."""
    bad = np.flatnonzero((x < lo) | (x > hi))
    return (int(bad[0]), int(bad.size)) if bad.size else None


def _where(source: str, column: str, index: int, *, csv_rows: bool) -> str:
    """Human-readable location of one sample."""
    if csv_rows:  # header is line 1, sample 0 is line 2
        return f"{source}, column '{column}', line {index + 2} (sample {index})"
    return f"{source}, '{column}', sample {index}"


def _check_finite(x: np.ndarray, source: str, column: str, csv_rows: bool) -> None:
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        k = int(bad[0])
        raise DataError(
            f"{_where(source, column, k, csv_rows=csv_rows)}: value {x[k]!r} is not finite "
            f"({bad.size} such samples in all). Remove or repair these samples "
            "(lpvjax never drops samples silently)."
        )


def _validate_arrays(
    time_s: np.ndarray,
    current_a: np.ndarray,
    voltage_v: np.ndarray,
    measured_temperature_c: np.ndarray | None,
    source: str,
    csv_rows: bool,
) -> None:
    n = time_s.shape[0]
    for name, arr in (("current_a", current_a), ("voltage_v", voltage_v)) + (
        (("temperature_c", measured_temperature_c),) if measured_temperature_c is not None else ()
    ):
        if arr.ndim != 1 or arr.shape[0] != n:
            raise DataError(
                f"{source}: '{name}' has shape {arr.shape}, expected ({n},) like time_s. "
                "Pass one value per time stamp."
            )
    if time_s.ndim != 1:
        raise DataError(f"{source}: 'time_s' must be one-dimensional, got shape {time_s.shape}.")
    if n < 2:
        raise DataError(f"{source}: a test needs at least 2 samples, got {n}.")
    for name, arr in (("time_s", time_s), ("current_a", current_a), ("voltage_v", voltage_v)):
        _check_finite(arr, source, name, csv_rows)
    if measured_temperature_c is not None:
        _check_finite(measured_temperature_c, source, "temperature_c", csv_rows)
    dt = np.diff(time_s)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise DataError(
            f"{_where(source, 'time_s', k, csv_rows=csv_rows)}: time {time_s[k]!r} s is not "
            f"after the previous sample's {time_s[k - 1]!r} s; time must be strictly increasing "
            f"({bad.size} such samples). Sort the rows or remove duplicated time stamps."
        )
    lo, hi = VOLTAGE_RANGE
    bad = np.flatnonzero((voltage_v <= lo) | (voltage_v >= hi))
    if bad.size:
        k = int(bad[0])
        raise DataError(
            f"{_where(source, 'voltage_v', k, csv_rows=csv_rows)}: voltage {voltage_v[k]!r} V is "
            f"outside ({lo}, {hi}) V for a single cell ({bad.size} such samples). Check that the "
            "column is in volts (not mV) and is the cell, not the pack, voltage."
        )


def _check_gaps(test: Test, csv_rows: bool) -> None:
    """Warn about gaps in time (longer than GAP_FACTOR median periods and GAP_MIN_S) and say how they are treated."""
    t = test.time_s
    dt = np.diff(t)
    med = float(np.median(dt))
    limit = max(GAP_FACTOR * med, GAP_MIN_S)
    gaps = np.flatnonzero(dt > limit)
    if not gaps.size:
        return
    k = int(gaps[0])  # the gap lies between samples k and k+1
    longest = float(dt[gaps].max())
    i = float(test.current_a[k])
    lost = abs(i) * dt[k] / 3600.0
    charge = (f" The current before the gap is {i:.4g} A, so {lost:.4g} Ah are counted over it: if the cell rested "
              "during the gap, set that sample's current to 0." if abs(i) > 1e-3 * test.capacity_ah else "")
    warnings.warn(
        f"{_where(test.source, 'time_s', k + 1, csv_rows=csv_rows)}: a gap of {dt[k]:.6g} s after "
        f"t = {t[k]:.6g} s (the median period is {med:.4g} s; {gaps.size} gap(s) longer than {limit:.4g} s, the "
        f"longest {longest:.6g} s). lpvjax treats a gap as the sample before it held over the gap (zero-order "
        f"hold: current {i:.4g} A, voltage {test.voltage_v[k]:.6g} V) in coulomb counting and resampling, so the "
        f"voltage relaxation inside it is not seen.{charge} If the cell did something else during the gap, split "
        "the test there into two datasets.",
        DataWarning,
        stacklevel=5,
    )


def _check_time_units(test: Test, csv_rows: bool) -> None:
    """Warn when time_s looks like hours or minutes (a very short test sampled very fast)."""
    med = float(np.median(np.diff(test.time_s)))
    if med < 0.05 and test.duration_s < 1000.0 and test.n_samples > 100:
        warnings.warn(
            f"{test.source}: time_s spans only {test.duration_s:.4g} s with a median step of {med:.3g} s "
            f"({test.n_samples} samples); the column looks like hours (or minutes), not seconds. Multiply it by "
            "3600 (or 60) if so.",
            DataWarning,
            stacklevel=5,
        )


def _check_plausibility(test: Test, csv_rows: bool = False) -> None:
    """Warn (with the evidence) when current looks like mA or has the wrong sign, time like hours, or has gaps."""
    _check_time_units(test, csv_rows)
    _check_gaps(test, csv_rows)
    i, v = test.current_a, test.voltage_v
    peak = float(np.max(np.abs(i)))
    c_rate = peak / test.capacity_ah
    if c_rate > 50.0:
        warnings.warn(
            f"{test.source}: peak |current| is {peak:.4g} A = {c_rate:.0f}C for a "
            f"{test.capacity_ah:g} Ah cell; the current may be in mA. Divide it by 1000 if so.",
            DataWarning,
            stacklevel=4,
        )
    # at a current step the ohmic drop makes dV have the opposite sign of dI
    di, dv = np.diff(i), np.diff(v)
    steps = np.abs(di) > 0.05 * max(peak, 1e-12)
    n_steps = int(np.count_nonzero(steps))
    if n_steps >= 5:
        rising = int(np.count_nonzero(np.sign(dv[steps]) == np.sign(di[steps])))
        falling = int(np.count_nonzero(np.sign(dv[steps]) == -np.sign(di[steps])))
        if rising > 2 * falling and rising >= 5:
            warnings.warn(
                f"{test.source}: at {rising} of {n_steps} current steps the voltage moved in the "
                f"same direction as the current (opposite at only {falling}); with current "
                "positive on discharge it should drop when the current rises. The current sign "
                "convention looks reversed: negate current_a.",
                DataWarning,
                stacklevel=4,
            )


def make_test(
    time_s,
    current_a,
    voltage_v,
    *,
    temperature_c: float,
    initial_soc: float,
    capacity_ah: float,
    coulombic_efficiency: float = 1.0,
    role: Role = "fit",
    measured_temperature_c=None,
    source: str = "<array>",
    extra: tuple[tuple[str, str], ...] = (),
) -> Test:
    """Build a validated :class:`Test` from arrays (notebook entry point).

    Arguments are in SI units: ``time_s`` (s), ``current_a`` (A, positive on
    discharge), ``voltage_v`` (V), ``temperature_c`` (degC), ``capacity_ah``
    (Ah).  Raises :class:`~lpvjax.errors.DataError` naming the sample on
    non-finite values, non-increasing time, voltage outside (0, 5) V, bad
    scalars (booleans are not numbers), or SoC leaving [-0.02, 1.02] during
    coulomb counting; warns (:class:`~lpvjax.errors.DataWarning`) when current
    looks like mA or has the opposite sign convention, when time looks like
    hours, on gaps in time (see :func:`_check_gaps`: a gap is held by the
    sample before it), and on a coulombic efficiency in (1, 1.02] (accepted:
    measurement error; above 1.02 it is an error).
    """
    return _build_test(time_s, current_a, voltage_v, temperature_c=temperature_c, initial_soc=initial_soc,
                       capacity_ah=capacity_ah, coulombic_efficiency=coulombic_efficiency, role=role,
                       measured_temperature_c=measured_temperature_c, source=source, extra=extra)


def _make_csv_test(time_s, current_a, voltage_v, *, where: str | None = None, **scalars) -> Test:
    """:func:`make_test` for columns read from the CSV file ``source``: messages name its 1-based
    line numbers instead of sample indices, and ``where`` (e.g. the manifest entry) the scalars' origin."""
    return _build_test(time_s, current_a, voltage_v, csv_rows=True, where=where, **scalars)


def _build_test(
    time_s, current_a, voltage_v, *, temperature_c, initial_soc, capacity_ah, coulombic_efficiency: float = 1.0,
    role: Role = "fit", measured_temperature_c=None, source: str = "<array>",
    extra: tuple[tuple[str, str], ...] = (), csv_rows: bool = False, where: str | None = None,
) -> Test:
    """The work of :func:`make_test` and :func:`_make_csv_test`."""
    _csv_rows, _where = csv_rows, where
    t = np.asarray(time_s, dtype=np.float64)
    i = np.asarray(current_a, dtype=np.float64)
    v = np.asarray(voltage_v, dtype=np.float64)
    tm = None if measured_temperature_c is None else np.asarray(measured_temperature_c, np.float64)
    where = _where or source
    if role not in ROLES:
        raise DataError(f"{where}: unknown role {role!r}; use one of {', '.join(ROLES)}.")
    for name, val, ok, hint in (
        ("capacity_ah", capacity_ah, lambda x: x > 0, "a positive capacity in Ah"),
        ("initial_soc", initial_soc, lambda x: 0.0 <= x <= 1.0, "a fraction in [0, 1]"),
        ("coulombic_efficiency", coulombic_efficiency, lambda x: 0.0 < x <= MAX_COULOMBIC_EFFICIENCY,
         f"in (0, {MAX_COULOMBIC_EFFICIENCY:g}]"),
        ("temperature_c", temperature_c, lambda x: -100.0 < x < 200.0, "degrees Celsius"),
    ):
        if isinstance(val, (bool, np.bool_)):
            raise DataError(f"{where}: {name} = {val!r} is a boolean, not a number; give {hint}.")
        try:
            fval = float(val)
        except (TypeError, ValueError):
            raise DataError(f"{where}: {name} = {val!r} is not a number; give {hint}.") from None
        if not np.isfinite(fval) or not ok(fval):
            raise DataError(f"{where}: {name} = {val!r} is invalid; give {hint}.")
    if float(coulombic_efficiency) > 1.0:
        warnings.warn(
            f"{where}: coulombic_efficiency = {float(coulombic_efficiency):g} is above 1 (more charge stored than "
            "put in); accepted as measurement error, but check it (it is usually 0.98..1).",
            DataWarning,
            stacklevel=3,
        )
    _validate_arrays(t, i, v, tm, source, _csv_rows)
    test = Test(
        time_s=t,
        current_a=i,
        voltage_v=v,
        temperature_c=float(temperature_c),
        initial_soc=float(initial_soc),
        capacity_ah=float(capacity_ah),
        coulombic_efficiency=float(coulombic_efficiency),
        role=role,
        measured_temperature_c=tm,
        source=source,
        extra=tuple(extra),
    )
    _check_plausibility(test, _csv_rows)
    _soc(test, check=True, csv_rows=_csv_rows)  # raises if SoC leaves the allowed range
    return test


# --------------------------------------------------------------------------
# coulomb counting, over-voltage


def soc(test: Test, *, check: bool = True) -> np.ndarray:
    """State of charge by coulomb counting, shape (N,), fraction.

    ``z[0] = initial_soc`` and ``z[k+1] = z[k] - eta_k i_k (t_{k+1} - t_k) / (3600 Q)``
    with ``eta_k = coulombic_efficiency`` when ``i_k < 0`` (charge) and 1
    otherwise: the current of sample ``k`` holds until the next sample.

    With ``check`` (default) a SoC outside ``[-0.02, 1.02]`` raises a
    :class:`~lpvjax.errors.DataError` naming the first offending sample.
    """
    return _soc(test, check=check, csv_rows=False)


def _soc(test: Test, *, check: bool, csv_rows: bool) -> np.ndarray:
    """:func:`soc`; ``csv_rows`` names the offending sample by its line of the CSV file ``test.source``."""
    i = test.current_a
    eta = np.where(i < 0.0, test.coulombic_efficiency, 1.0)
    dq = eta[:-1] * i[:-1] * np.diff(test.time_s) / (3600.0 * test.capacity_ah)
    z = test.initial_soc - np.concatenate([[0.0], np.cumsum(dq)])
    if check:
        lo, hi = -SOC_TOLERANCE, 1.0 + SOC_TOLERANCE
        bad = np.flatnonzero((z < lo) | (z > hi))
        if bad.size:
            k = int(bad[0])
            where = _where(test.source, "current_a", k, csv_rows=csv_rows)
            c_rate = float(np.max(np.abs(i))) / test.capacity_ah
            hint = f" (peak current is {c_rate:.0f}C: it looks like mA)" if c_rate > 50 else ""
            med = float(np.median(np.diff(test.time_s)))
            cause = ("The capacity, the initial SoC or the current sign (positive on discharge) is likely "
                     f"wrong{hint}.")
            if med >= 100.0:  # 1 Hz data logged in ms: a 10 h test looks like 10 000 h
                cause = (f"time_s looks like milliseconds: its median step is {med:.4g} s and the test lasts "
                         f"{test.duration_s / 3600:.4g} h. Divide time_s by 1000 if so; otherwise the capacity, "
                         f"the initial SoC or the current sign is likely wrong{hint}.")
            raise DataError(
                f"{where}: coulomb-counted SoC reaches {z[k]:.4f} at t = {test.time_s[k]:g} s, "
                f"outside [{lo:g}, {hi:g}] (initial_soc {test.initial_soc:g}, capacity "
                f"{test.capacity_ah:g} Ah). {cause}"
            )
    return z


def sample_periods(time_s: np.ndarray) -> np.ndarray:
    """Hold time of each sample (s): ``t_{k+1} - t_k``, the last repeating the one before."""
    dt = np.diff(time_s)
    return np.concatenate([dt, dt[-1:]])


# --------------------------------------------------------------------------
# resampling


def _window_means(t: np.ndarray, x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of the zero-order-hold signal (t, x) over windows [edges[j], edges[j+1])."""
    dt = np.diff(t)
    cum = np.concatenate([[0.0], np.cumsum(x[:-1] * dt)])  # integral up to t_k
    k = np.clip(np.searchsorted(t, edges, side="right") - 1, 0, len(t) - 1)
    integral = cum[k] + x[k] * (edges - t[k])
    return np.diff(integral) / np.diff(edges)


def resample(test: Test, period_s: float = 1.0) -> Test:
    """Resample to a uniform period by averaging over each window (anti-aliasing).

    The signals are zero-order-hold (sample k holds over ``[t_k, t_{k+1})``);
    new sample j is the time average over ``[t_0 + j T, t_0 + (j+1) T)`` and is
    stamped at the window start.  Only whole windows inside ``[t_0, t_{N-1}]``
    are kept.  Charge (hence coulomb-counted SoC at window edges) is conserved
    exactly; non-uniform input time stamps are handled.
    """
    period_s = float(period_s)
    if not np.isfinite(period_s) or period_s <= 0:
        raise DataError(f"resample: period_s = {period_s!r} must be a positive number of seconds.")
    t = test.time_s
    n_win = int(np.floor((t[-1] - t[0]) / period_s + 1e-9))
    if n_win < 2:
        raise DataError(
            f"{test.source}: lasts {t[-1] - t[0]:g} s, shorter than two periods of {period_s:g} s; "
            "choose a shorter period_s."
        )
    edges = t[0] + period_s * np.arange(n_win + 1)
    # the last window must end inside the data: its end is the last sample's start at most
    edges[-1] = min(edges[-1], t[-1])
    tm = test.measured_temperature_c
    return eqx.tree_at(
        lambda s: (s.time_s, s.current_a, s.voltage_v, s.measured_temperature_c),
        test,
        (
            edges[:-1].copy(),
            _window_means(t, test.current_a, edges),
            _window_means(t, test.voltage_v, edges),
            None if tm is None else _window_means(t, tm, edges),
        ),
        is_leaf=lambda x: x is None,
    )


def median_period(test: Test) -> float:
    """Median sampling period (s) of a test."""
    return float(np.median(np.diff(test.time_s)))
