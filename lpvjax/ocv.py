"""Open-circuit voltage OCV(z, T): table, jit-friendly evaluation, extraction.

:class:`OCVTable` holds OCV (V) on a grid of SoC (fraction) by temperature
(degC) and evaluates it by bilinear interpolation, inside ``jax.jit`` too.
A table with one temperature applies at every temperature.  Evaluating
outside the SoC range (or outside the temperature range of a multi-
temperature table) is an error unless ``extrapolate=True`` is passed, in
which case the end segments are extended linearly.

:func:`extract_ocv` builds a table from raw slow-rate tests (role
``ocv-test``), averaging the discharge and charge curves on a common SoC grid
as Plett's ESC toolbox does, optionally compensating the ohmic drop.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .data import Test, first_out_of_range, soc
from .errors import DataError


class OCVTable(eqx.Module):
    """OCV (V) tabulated on SoC (fraction) x temperature (degC).

    Attributes:
        soc: strictly increasing SoC grid, shape (n_z,).
        temperature_c: strictly increasing temperatures, shape (n_T,).
        ocv_v: OCV values (V), shape (n_T, n_z).
    """

    soc: Float[Array, " n_z"]
    temperature_c: Float[Array, " n_T"]
    ocv_v: Float[Array, "n_T n_z"]

    def __check_init__(self):
        if any(isinstance(x, jax.core.Tracer) for x in (self.soc, self.temperature_c, self.ocv_v)):
            return  # inside a transformation: validated when it was built on the host
        s, t, v = (np.asarray(x) for x in (self.soc, self.temperature_c, self.ocv_v))
        if s.ndim != 1 or s.size < 2 or np.any(np.diff(s) <= 0):
            raise DataError("OCV table: 'soc' must hold at least 2 strictly increasing values.")
        if t.ndim != 1 or t.size < 1 or np.any(np.diff(t) <= 0):
            raise DataError("OCV table: 'temperature_c' must be strictly increasing.")
        if v.shape != (t.size, s.size):
            raise DataError(
                f"OCV table: 'ocv_v' has shape {v.shape}, expected ({t.size}, {s.size}) "
                "(temperatures x SoC points)."
            )
        if not np.all(np.isfinite(v)):
            raise DataError("OCV table: 'ocv_v' holds NaN or inf values.")

    def __call__(
        self, z: ArrayLike, temperature_c: ArrayLike, *, extrapolate: bool = False
    ) -> Float[Array, "..."]:
        """OCV (V) at SoC ``z`` and temperature ``temperature_c`` (broadcast)."""
        return _evaluate_padded(self, z, temperature_c, extrapolate, derivative=False)

    def dz(
        self, z: ArrayLike, temperature_c: ArrayLike, *, extrapolate: bool = False
    ) -> Float[Array, "..."]:
        """dOCV/dz (V per unit SoC) at ``z``, ``temperature_c`` (segment slope)."""
        return _evaluate_padded(self, z, temperature_c, extrapolate, derivative=True)

    @property
    def soc_range(self) -> tuple[float, float]:
        s = np.asarray(self.soc)
        return float(s[0]), float(s[-1])

    @property
    def temperature_range(self) -> tuple[float, float]:
        t = np.asarray(self.temperature_c)
        return float(t[0]), float(t[-1])


def make_ocv_table(soc_grid, temperature_c, ocv_v) -> OCVTable:
    """Build an :class:`OCVTable` from numpy-like arrays (validated, float64).

    ``ocv_v`` has shape (n_T, n_z); a 1-D ``ocv_v`` with a scalar temperature
    gives a single-temperature table.
    """
    t = np.atleast_1d(np.asarray(temperature_c, np.float64))
    v = np.asarray(ocv_v, np.float64)
    if v.ndim == 1:
        v = v[None, :]
    s = np.asarray(soc_grid, np.float64)
    return OCVTable(jnp.asarray(s), jnp.asarray(t), jnp.asarray(v))


#: OCV (V) bounds accepted for a single cell; above 100 the table is taken to be in mV.
OCV_RANGE = (0.0, 5.0)
#: Largest fall of OCV (V) between neighbouring SoC points tolerated in measured tables.
OCV_DIP_TOLERANCE_V = 0.005
#: A value beyond both of its SoC neighbours by more than this (V) is called a single-point outlier.
OCV_OUTLIER_V = 0.05


def check_ocv_values(
    soc_grid: np.ndarray,
    temperature_c: np.ndarray,
    ocv_v: np.ndarray,
    *,
    source: str = "OCV table",
    lines: np.ndarray | None = None,
) -> None:
    """Sanity checks of an OCV table (V) on SoC ``soc_grid`` x ``temperature_c`` (degC).

    Raises :class:`~lpvjax.errors.DataError` naming the source, the line
    (``lines[t, z]``, the CSV line of each value, when given), the value and
    the fix, for

    - values outside (0, 5) V, with a hint "looks like mV" above 100;
    - a single-point outlier: a value beyond both of its SoC neighbours by more
      than :data:`OCV_OUTLIER_V` (50 mV; a typo, a dropped digit);
    - OCV falling with SoC by more than :data:`OCV_DIP_TOLERANCE_V` (5 mV)
      between neighbouring points (measured tables may dip by a few mV), with a
      hint when the whole curve falls (SoC reversed: depth of discharge).
    """
    v = np.asarray(ocv_v, np.float64)
    z = np.asarray(soc_grid, np.float64)
    temps = np.asarray(temperature_c, np.float64)

    def at(a: int, b: int) -> str:
        if lines is not None:
            return f"{source}, column 'ocv_v', line {int(lines[a, b])}"
        return f"{source}, soc {z[b]:g} at {temps[a]:g} degC"

    lo, hi = OCV_RANGE
    if np.nanmax(v) > 100.0:
        a, b = np.unravel_index(int(np.nanargmax(v)), v.shape)
        raise DataError(
            f"{at(a, b)}: OCV {v[a, b]:g} V is far above any single cell's; the table looks like mV. "
            "Divide ocv_v by 1000 (the column is in volts)."
        )
    bad = np.argwhere((v <= lo) | (v >= hi))
    if bad.size:
        a, b = bad[0]
        raise DataError(
            f"{at(a, b)}: OCV {v[a, b]:g} V is outside ({lo:g}, {hi:g}) V for a single cell "
            f"({len(bad)} such values). Check that the column is the cell's OCV in volts."
        )
    tol = OCV_DIP_TOLERANCE_V
    for a in range(v.shape[0]):
        row = v[a]
        if row.size >= 3:
            nb_lo = np.minimum(row[:-2], row[2:])
            nb_hi = np.maximum(row[:-2], row[2:])
            dev = np.maximum(nb_lo - row[1:-1], row[1:-1] - nb_hi)
            k = int(np.argmax(dev))
            if dev[k] > OCV_OUTLIER_V:
                b = k + 1
                side = "below" if row[b] < nb_lo[k] else "above"
                raise DataError(
                    f"{at(a, b)}: OCV {row[b]:.6g} V at soc {z[b]:g}, {temps[a]:g} degC is {1e3 * dev[k]:.0f} mV "
                    f"{side} both neighbouring points ({row[b - 1]:.6g} and {row[b + 1]:.6g} V): a single-point "
                    "outlier. Fix that value (a typo or a dropped digit?)."
                )
        drops = -np.diff(row)
        if drops.size and drops.max() > tol:
            b = int(np.argmax(drops > tol))
            if np.count_nonzero(drops > 0) > drops.size / 2:
                raise DataError(
                    f"{at(a, b + 1)}: OCV at {temps[a]:g} degC falls with SoC ({row[0]:.4g} V at soc {z[0]:g}, "
                    f"{row[-1]:.4g} V at soc {z[-1]:g}); it must rise from empty to full. Is the soc column "
                    "depth of discharge (use 1 - DoD) or reversed?"
                )
            raise DataError(
                f"{at(a, b + 1)}: OCV falls by {1e3 * drops[b]:.1f} mV from {row[b]:.6g} V at soc {z[b]:g} to "
                f"{row[b + 1]:.6g} V at soc {z[b + 1]:g} ({temps[a]:g} degC); OCV must rise with SoC (dips up "
                f"to {1e3 * tol:g} mV are tolerated in measured tables). Fix or smooth those points."
            )


def _segment(grid: Array, x: Array) -> tuple[Array, Array]:
    """Index of the grid segment holding x (end segments extended) and weight in it."""
    k = jnp.clip(jnp.searchsorted(grid, x, side="right") - 1, 0, grid.shape[0] - 2)
    w = (x - grid[k]) / (grid[k + 1] - grid[k])
    return k, w


#: Host calls are padded to a multiple of this many points so that one compiled evaluator
#: serves arrays of any length (padding repeats the first point and is cut off).
_PAD = 4096


def _evaluate_padded(table: OCVTable, z, temperature_c, extrapolate: bool, derivative: bool):
    """Evaluate on the host with padded shapes (no recompiling per length); trace through otherwise."""
    if any(isinstance(x, jax.core.Tracer) for x in (z, temperature_c, table.ocv_v)):
        return _evaluate(table, z, temperature_c, extrapolate, derivative)
    z, temp = np.broadcast_arrays(np.asarray(z, np.float64), np.asarray(temperature_c, np.float64))
    shape, n = z.shape, z.size
    if n == 0:
        return jnp.zeros(shape)
    check_coverage(table, z.ravel(), temp.ravel(), extrapolate=extrapolate, source="OCV evaluation")
    total = -(-n // _PAD) * _PAD
    zf, tf = (np.concatenate([a.ravel(), np.full(total - n, a.ravel()[0])]) for a in (z, temp))
    # checked above (the traced check's rule), so the program needs no error callback (one that has one is never kept in
    # the persistent compilation cache); cut the padding on the host: an eager slice of a device
    # array compiles once per length
    return jnp.asarray(np.asarray(_evaluate(table, zf, tf, True, derivative))[:n].reshape(shape))


@eqx.filter_jit
def _evaluate(table: OCVTable, z, temperature_c, extrapolate: bool, derivative: bool):
    z, temp = jnp.broadcast_arrays(jnp.asarray(z, jnp.float64), jnp.asarray(temperature_c, jnp.float64))
    s, tg, v = (jnp.asarray(x) for x in (table.soc, table.temperature_c, table.ocv_v))
    if not extrapolate:
        z = eqx.error_if(
            z,
            (z < s[0]) | (z > s[-1]),
            "OCV evaluated at a SoC outside the table's SoC range; extend the table, check the "
            "coulomb counting, or pass extrapolate=True to extend the end segments linearly.",
        )
    k, w = _segment(s, z)
    if derivative:
        rows = (v[:, k + 1] - v[:, k]) / (s[k + 1] - s[k])  # (n_T, ...)
    else:
        rows = v[:, k] * (1.0 - w) + v[:, k + 1] * w
    if tg.shape[0] == 1:
        return rows[0]
    if not extrapolate:
        temp = eqx.error_if(
            temp,
            (temp < tg[0]) | (temp > tg[-1]),
            "OCV evaluated at a temperature outside the table's temperature range; add a table "
            "at that temperature or pass extrapolate=True to extend it linearly in temperature.",
        )
    j, u = _segment(tg, temp)
    lo = jnp.take_along_axis(rows, j[None], axis=0)[0]
    hi = jnp.take_along_axis(rows, (j + 1)[None], axis=0)[0]
    return lo * (1.0 - u) + hi * u


def check_coverage(
    table: OCVTable,
    z: np.ndarray,
    temperature_c: np.ndarray,
    *,
    extrapolate: bool = False,
    source: str = "<array>",
) -> None:
    """Host-side check that (z, T) lies in the table; the error names the first sample."""
    if extrapolate:
        return
    lo, hi = table.soc_range
    if (out := first_out_of_range(z, lo, hi)) is not None:
        k, count = out
        raise DataError(
            f"{source}, sample {k}: SoC {z[k]:.4f} is outside the OCV table's SoC range "
            f"[{lo:g}, {hi:g}] ({count} samples). Extend the OCV table, check initial_soc and "
            "capacity_ah, or pass extrapolate=True."
        )
    if np.asarray(table.temperature_c).size > 1:
        tlo, thi = table.temperature_range
        if (out := first_out_of_range(temperature_c, tlo, thi)) is not None:
            k = out[0]
            raise DataError(
                f"{source}, sample {k}: temperature {temperature_c[k]:g} degC is outside the OCV "
                f"table's range [{tlo:g}, {thi:g}] degC. Add OCV data at that temperature or pass "
                "extrapolate=True."
            )


def overvoltage(test: Test, ocv: OCVTable, *, extrapolate: bool = False) -> np.ndarray:
    """Over-voltage ``y = V - OCV(z, T)`` (V) of ``test`` at its soak temperature, shape (N,).

    SoC ``z`` comes from :func:`~lpvjax.data.soc` (coulomb counting); SoC or
    temperature outside the table is an error unless ``extrapolate``.
    """
    z = soc(test)
    temp = np.full_like(z, test.temperature_c)
    check_coverage(ocv, z, temp, extrapolate=extrapolate, source=test.source)
    return test.voltage_v - np.asarray(ocv(z, temp, extrapolate=extrapolate))


# --------------------------------------------------------------------------
# extraction from slow-rate tests


def _slow_segments(test: Test, max_c_rate: float, min_duration_s: float) -> list[slice]:
    """Constant-current slow segments (|i| <= max_c_rate * Q, within 5 % of their start)."""
    i = test.current_a
    limit = max_c_rate * test.capacity_ah
    slow = (np.abs(i) > 1e-3 * test.capacity_ah) & (np.abs(i) <= limit)
    segs, k, n = [], 0, len(i)
    while k < n:
        if not slow[k]:
            k += 1
            continue
        j = k + 1
        while j < n and slow[j] and abs(i[j] - i[k]) <= 0.05 * abs(i[k]) and np.sign(i[j]) == np.sign(i[k]):
            j += 1
        if test.time_s[j - 1] - test.time_s[k] >= min_duration_s:
            segs.append(slice(k, j))
        k = j
    return segs


def _step_resistances(test: Test, seg: slice) -> list[float]:
    """Ohmic resistance estimates (ohm) from the voltage steps at a segment's start and end."""
    out = []
    for k in (seg.start, seg.stop):
        if 0 < k < test.n_samples:
            di = test.current_a[k] - test.current_a[k - 1]
            dv = test.voltage_v[k] - test.voltage_v[k - 1]
            if abs(di) > 1e-9 and -dv / di > 0:
                out.append(-dv / di)
    return out


def _curve_on_grid(z: np.ndarray, v: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Bin-free interpolation of the sweep (z, v) onto grid; NaN outside its SoC span."""
    order = np.argsort(z, kind="stable")
    zs, vs = z[order], v[order]
    zu, inv = np.unique(zs, return_inverse=True)
    vu = np.bincount(inv, weights=vs) / np.bincount(inv)
    out = np.interp(grid, zu, vu)
    out[(grid < zu[0]) | (grid > zu[-1])] = np.nan
    return out


def extract_ocv(
    tests: Sequence[Test],
    soc_grid: ArrayLike | None = None,
    *,
    ohmic_compensation: bool = True,
    max_c_rate: float = 1.0 / 15.0,
    min_duration_s: float = 1800.0,
) -> OCVTable:
    """OCV table from raw slow-rate tests (role ``ocv-test``), one row per temperature.

    At each soak temperature, every constant-current segment slower than
    ``max_c_rate`` (C-rate) and longer than ``min_duration_s`` is a piece of
    a discharge or charge curve of terminal voltage against coulomb-counted
    SoC.  With ``ohmic_compensation`` the voltage is corrected by ``R i``,
    with ``R`` the voltage step over the current step at the segment onset.
    The two curves are interpolated on ``soc_grid`` (default 0:0.005:1) and
    averaged where both exist; where only one exists it is used, shifted by
    half the charge/discharge gap at the nearest SoC where both exist (the
    approximate-OCV construction of Plett's ESC toolbox).

    Raises :class:`~lpvjax.errors.DataError` if a temperature lacks a
    discharge or a charge curve, or if the curves leave part of ``soc_grid``
    uncovered (it names the SoC range and how to fix it).
    """
    grid = np.linspace(0.0, 1.0, 201) if soc_grid is None else np.asarray(soc_grid, np.float64)
    tests = [t for t in tests if t.role == "ocv-test"]
    if not tests:
        raise DataError("extract_ocv: no test with role 'ocv-test' was given.")
    temps = sorted({t.temperature_c for t in tests})
    rows = []
    for temp in temps:
        curves: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {1: [], -1: []}
        pieces, resist = [], []
        for t in (t for t in tests if t.temperature_c == temp):
            z = soc(t)
            for seg in _slow_segments(t, max_c_rate, min_duration_s):
                pieces.append((t, seg, z[seg]))
                resist += _step_resistances(t, seg)
        r = min(resist) if (ohmic_compensation and resist) else 0.0
        for t, seg, z in pieces:
            v = t.voltage_v[seg] + r * t.current_a[seg]
            curves[int(np.sign(t.current_a[seg.start]))].append((z, v))
        for sign, name in ((1, "discharge"), (-1, "charge")):
            if not curves[sign]:
                raise DataError(
                    f"extract_ocv: no slow {name} segment (|i| <= {max_c_rate:.3g}C, >= "
                    f"{min_duration_s:g} s) among the ocv-tests at {temp:g} degC. Add that test "
                    "or relax max_c_rate / min_duration_s."
                )
        vd, vc = (
            _curve_on_grid(
                np.concatenate([z for z, _ in curves[s]]), np.concatenate([v for _, v in curves[s]]), grid
            )
            for s in (1, -1)
        )
        both = np.isfinite(vd) & np.isfinite(vc)
        if not both.any():
            raise DataError(
                f"extract_ocv: at {temp:g} degC the discharge and charge curves share no SoC range."
            )
        ocv = 0.5 * (vd + vc)
        first, last = np.flatnonzero(both)[[0, -1]]
        half_gap_lo = 0.5 * (vd[first] - vc[first])
        half_gap_hi = 0.5 * (vd[last] - vc[last])
        for idx in np.flatnonzero(~both):
            hg = half_gap_lo if idx < first else half_gap_hi
            if np.isfinite(vd[idx]):
                ocv[idx] = vd[idx] - hg
            elif np.isfinite(vc[idx]):
                ocv[idx] = vc[idx] + hg
        missing = np.flatnonzero(~np.isfinite(ocv))
        if missing.size:
            raise DataError(
                f"extract_ocv: at {temp:g} degC no slow curve covers SoC "
                f"{grid[missing[0]]:.3f}..{grid[missing[-1]]:.3f}. Pass a soc_grid inside the "
                "range the tests cover, or add tests that reach it."
            )
        rows.append(ocv)
    return make_ocv_table(grid, np.array(temps), np.array(rows))
