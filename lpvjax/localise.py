"""Where does the voltage residual live?  Breakdowns of measured - simulated voltage.

Given one :class:`ResidualRecord` per test (time, current, SoC and the
residual ``measured - simulated`` terminal voltage), :func:`localise` splits
the pooled residual by

- ``test``: each record (per-test RMS);
- ``temperature``: the records' soak temperatures (degC);
- ``soc``: SoC bands (default 10 % wide);
- ``current``: rest, and charge / discharge each in C-rate bins;
- ``rest_load``: rest versus load;
- ``since_direction_change``: time since the current last changed direction
  (log bins);
- ``frequency``: frequency bands of the residual's periodogram, with the
  mean (DC) part as its own row;
- cross tables such as ``current x temperature`` (``crosses``).

Every row reports the number of samples, the RMS and the mean of the residual
(mV) and its share of the total squared error (a fraction; the shares of one
breakdown sum to 1).  :meth:`Localisation.format` prints aligned text tables,
:meth:`Localisation.to_dict` gives JSON-ready data and
:meth:`Localisation.hotspots` names the rows whose RMS most exceeds the
overall RMS.  :func:`lpvjax.plots.discrepancy_report` draws it.

Conventions: SI units at the API (s, A, V, Ah, degC), current positive on
discharge, SoC a fraction.  The residual is ``measured - simulated``: a
positive mean means the model's voltage is too low.  Every sample counts
once when tests are pooled (resample tests to a common period with
:func:`lpvjax.data.resample` first if their rates differ and the pooled
numbers should weigh time, not samples).  This is host-side reporting: pure
numpy, nothing is jitted.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import equinox as eqx
import numpy as np

from ._constants import REST_C_RATE
from .errors import DataError, LpvjaxError

__all__ = [
    "BREAKDOWNS",
    "Localisation",
    "ResidualRecord",
    "Row",
    "localise",
    "residual_record",
    "time_since_direction_change",
]

#: Names of the breakdowns, in the order of :attr:`Localisation.tables` (crosses follow).
BREAKDOWNS: tuple[str, ...] = (
    "test",
    "temperature",
    "soc",
    "current",
    "rest_load",
    "since_direction_change",
    "frequency",
)
#: Breakdowns that split samples (the ones a cross table can combine).
_SAMPLE_BREAKDOWNS = ("test", "temperature", "soc", "current", "rest_load", "since_direction_change")

_TITLES = {
    "test": "per test",
    "temperature": "by soak temperature",
    "soc": "by SoC band",
    "current": "by current direction and C-rate",
    "rest_load": "rest vs load",
    "since_direction_change": "by time since the last current-direction change",
    "frequency": "by frequency band (periodogram of each test's residual)",
}
_KEY_HEADERS = {
    "test": "test",
    "temperature": "temperature",
    "soc": "SoC band",
    "current": "current",
    "rest_load": "state",
    "since_direction_change": "time since change",
    "frequency": "band",
}

_BEFORE_LOAD = "before first load"


# --------------------------------------------------------------------------
# records


class ResidualRecord(eqx.Module):
    """The residual of one test, with what it is broken down by (numpy float64, SI units).

    Attributes:
        source: where the test came from (file name); named in every error.
        temperature_c: soak temperature of the test (degC).
        time_s: sample times (s), strictly increasing, shape (N,).
        current_a: current (A), positive on discharge, shape (N,).
        soc: state of charge (fraction), shape (N,).
        residual_v: measured - simulated terminal voltage (V), shape (N,).
        capacity_ah: cell capacity (Ah) for the C-rate bins; without it the
            current breakdown has only rest / charge / discharge and rest is
            ``|i| < rest_current_a`` (see :func:`localise`).

    Construction checks the arrays (same length, at least 2 samples, finite,
    time strictly increasing) and raises :class:`~lpvjax.errors.DataError`
    naming the source and the sample index.
    """

    source: str = eqx.field(static=True)
    temperature_c: float
    time_s: np.ndarray
    current_a: np.ndarray
    soc: np.ndarray
    residual_v: np.ndarray
    capacity_ah: float | None = None

    def __init__(self, *, source: str = "<array>", temperature_c: float, time_s, current_a, soc, residual_v,
                 capacity_ah: float | None = None):
        self.source = str(source)
        self.temperature_c = _scalar(temperature_c, "temperature_c", self.source)
        self.time_s = np.asarray(time_s, dtype=np.float64)
        self.current_a = np.asarray(current_a, dtype=np.float64)
        self.soc = np.asarray(soc, dtype=np.float64)
        self.residual_v = np.asarray(residual_v, dtype=np.float64)
        self.capacity_ah = None if capacity_ah is None else _scalar(capacity_ah, "capacity_ah", self.source)

    def __check_init__(self):
        _check_record(self)

    @property
    def n_samples(self) -> int:
        return int(np.shape(self.time_s)[0])


def _scalar(value, name: str, source: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise DataError(f"ResidualRecord {source!r}: {name} = {value!r} is not a number.") from None
    if not math.isfinite(x):
        raise DataError(f"ResidualRecord {source!r}: {name} = {value!r} is not finite; give a real number.")
    return x


def _check_record(rec: ResidualRecord, position: int | None = None) -> None:
    """Raise a :class:`DataError` naming the source (and sample) of what is wrong with ``rec``."""
    where = f"ResidualRecord {rec.source!r}" + (f" (record {position})" if position is not None else "")
    if not isinstance(rec.temperature_c, (float, int)) or not math.isfinite(float(rec.temperature_c)):
        raise DataError(f"{where}: temperature_c = {rec.temperature_c!r} must be a finite number (degC).")
    if rec.capacity_ah is not None and not (
        isinstance(rec.capacity_ah, (float, int)) and math.isfinite(rec.capacity_ah) and rec.capacity_ah > 0
    ):
        raise DataError(f"{where}: capacity_ah = {rec.capacity_ah!r} must be a positive number of Ah, or None.")
    arrays = (("time_s", rec.time_s), ("current_a", rec.current_a), ("soc", rec.soc), ("residual_v", rec.residual_v))
    for name, arr in arrays:
        if not isinstance(arr, np.ndarray) or arr.ndim != 1:
            raise DataError(
                f"{where}: '{name}' must be a one-dimensional array, got shape {np.shape(arr)}; pass one value "
                "per sample."
            )
    n = rec.time_s.shape[0]
    if n == 0:
        raise DataError(f"{where}: has no samples; drop the record or give it its test's samples.")
    for name, arr in arrays[1:]:
        if arr.shape[0] != n:
            k = min(n, arr.shape[0])
            raise DataError(
                f"{where}: '{name}' has {arr.shape[0]} samples but 'time_s' has {n}, so sample {k} has no "
                f"partner; pass the arrays of the same samples (all from one test, none resampled alone)."
            )
    if n < 2:
        raise DataError(f"{where}: has 1 sample (index 0); a residual breakdown needs at least 2 per record.")
    for name, arr in arrays:
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            k = int(bad[0])
            raise DataError(
                f"{where}: '{name}' sample {k} (t = {float(rec.time_s[k])!r} s) is {float(arr[k])!r} ({bad.size} non-finite "
                "samples in all). Drop those samples from every array of the record, or repair the simulation "
                "or data that produced them; localise never drops samples silently."
            )
    bad = np.flatnonzero(np.diff(rec.time_s) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise DataError(
            f"{where}: 'time_s' sample {k} ({float(rec.time_s[k])!r} s) is not after sample {k - 1} "
            f"({float(rec.time_s[k - 1])!r} s); time must be strictly increasing ({bad.size} such samples). Sort the "
            "samples or remove duplicated time stamps."
        )


def residual_record(test, simulated_voltage_v, soc=None, *, source: str | None = None) -> ResidualRecord:
    """The :class:`ResidualRecord` of an :class:`lpvjax.data.Test` and its simulation.

    ``simulated_voltage_v`` is the simulated terminal voltage (V), shape (N,),
    or an :class:`lpvjax.simulate.Simulation` (its ``voltage_v``, and its
    ``soc`` when ``soc`` is not given).  ``soc`` (fraction, shape (N,))
    defaults to the coulomb-counted :func:`lpvjax.data.soc` of the test.  The
    residual is ``test.voltage_v - simulated`` (V); temperature and capacity
    are the test's.
    """
    from .data import soc as coulomb_soc

    name = test.source if source is None else source
    if soc is None and getattr(simulated_voltage_v, "soc", None) is not None:
        soc = simulated_voltage_v.soc
    sim = getattr(simulated_voltage_v, "voltage_v", simulated_voltage_v)
    sim = np.asarray(sim, dtype=np.float64)
    meas = np.asarray(test.voltage_v, dtype=np.float64)
    if sim.shape != meas.shape:
        k = min(sim.size, meas.size)
        raise DataError(
            f"ResidualRecord {name!r}: the simulated voltage has shape {sim.shape} but the test has {meas.shape} "
            f"samples, so sample {k} has no partner; simulate the same (not resampled) test."
        )
    z = coulomb_soc(test, check=False) if soc is None else soc
    return ResidualRecord(
        source=name,
        temperature_c=test.temperature_c,
        time_s=test.time_s,
        current_a=test.current_a,
        soc=z,
        residual_v=meas - sim,
        capacity_ah=test.capacity_ah,
    )


# --------------------------------------------------------------------------
# result


@dataclass(frozen=True)
class Row:
    """One line of a breakdown.

    Attributes:
        label: what the row holds ("charge > 2C", "SoC 20-30 %", "0.01-0.1 Hz" ...).
        n: number of samples (frequency rows: periodogram bins; the DC row:
            one per test).
        rms_mv: RMS of the residual over the row (mV); NaN when ``n == 0``.
            Frequency rows: RMS of the residual's component in the band over
            all samples (Parseval), so for uniformly sampled tests the rows'
            ``rms_mv**2`` sum to the overall ``rms_mv**2`` (resampled tests
            count their resampled samples).
        mean_mv: mean residual (mV); NaN when ``n == 0``; 0 for frequency bands.
        share: the row's fraction of the total squared error (the shares of
            a breakdown sum to 1; NaN if the residual is zero everywhere).
    """

    label: str
    n: int
    rms_mv: float
    mean_mv: float
    share: float
    #: fingerprint of the row's sample set (equal for rows holding the same samples); not reported
    samples_key: str = field(default="", repr=False, compare=False)

    def to_dict(self) -> dict:
        return {"label": self.label, "n": int(self.n), "rms_mv": _json(self.rms_mv),
                "mean_mv": _json(self.mean_mv), "share": _json(self.share)}


def _json(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class Localisation:
    """The breakdowns of a residual (see :func:`localise`).

    Attributes:
        tables: ``{breakdown name: rows}`` in the order of :data:`BREAKDOWNS`,
            then the cross tables (``"current x temperature"`` ...).
        overall: the whole residual as one row (label ``"all"``, share 1).
        titles: a human title of each table.
        count_headers: what ``Row.n`` counts in each table (samples / bins).
        notes: how things were computed where it matters (frequency bands,
            resampling, thresholds).
        settings: the bin edges and thresholds used (JSON-ready).
    """

    tables: dict[str, tuple[Row, ...]]
    overall: Row
    titles: dict[str, str]
    count_headers: dict[str, str]
    notes: tuple[str, ...] = ()
    settings: dict = field(default_factory=dict)

    @property
    def overall_rms_mv(self) -> float:
        return self.overall.rms_mv

    @property
    def per_test_rms_mv(self) -> dict[str, float]:
        """``{source: RMS (mV)}`` of each record."""
        return {r.label: r.rms_mv for r in self.tables["test"]}

    def __getitem__(self, name: str) -> tuple[Row, ...]:
        return self.tables[name]

    def row(self, table: str, label: str) -> Row:
        """The row ``label`` of table ``table`` (KeyError naming the labels there)."""
        for r in self.tables[table]:
            if r.label == label:
                return r
        raise KeyError(f"{label!r} is not a row of {table!r}; rows: {[r.label for r in self.tables[table]]}")

    # ---- reporting

    def hotspots(self, k: int = 3, *, min_samples: int | None = None) -> list[str]:
        """Up to ``k`` sentences on the rows whose RMS most exceeds the overall RMS.

        Candidates are the rows of every sample breakdown and cross table
        with at least ``min_samples`` samples (default: 1 % of all samples,
        at least 10) and fewer than all samples (a row holding everything is
        the whole, not a place); rows covering the same samples as an
        earlier one (``rest`` in two tables, one test per temperature) are
        named once.  Ranked by RMS / overall RMS, only rows above 1x.  The
        frequency bands are never candidates (a band's RMS cannot exceed
        the overall); read that table itself.
        """
        total = self.overall.n
        if min_samples is None:
            min_samples = max(10, math.ceil(0.01 * total))
        overall = self.overall.rms_mv
        if not (overall > 0):
            return []
        seen, cands = set(), []
        for name, rows in self.tables.items():
            if name == "frequency":
                continue
            for r in rows:
                if r.n < min_samples or r.n >= total or not (r.rms_mv > overall):
                    continue
                key = r.samples_key or (name, r.label)
                if key in seen:
                    continue
                seen.add(key)
                cands.append((r.rms_mv / overall, name, r))
        cands.sort(key=lambda c: -c[0])
        out = []
        for ratio, name, r in cands[: max(0, int(k))]:
            sign = "measured above simulated" if r.mean_mv > 0 else "measured below simulated"
            out.append(
                f"{_describe(name, r.label)}: RMS {r.rms_mv:.2f} mV ({ratio:.1f}x the overall {overall:.2f} mV); "
                f"mean {r.mean_mv:+.2f} mV ({sign}); {r.n} samples, {100 * r.share:.0f} % of the squared error."
            )
        return out

    def format(self, *, hotspots: int = 3) -> str:
        """Aligned text tables (units in the headers), the notes and ``hotspots`` sentences."""
        o = self.overall
        n_tests = len(self.tables.get("test", ()))
        lines = [
            "Residual localisation (residual = measured - simulated terminal voltage)",
            (f"overall: {n_tests} test{'s' if n_tests != 1 else ''}, {o.n} samples, RMS {o.rms_mv:.3f} mV, "
             f"mean {o.mean_mv:+.3f} mV"),
        ]
        for name, rows in self.tables.items():
            key = _KEY_HEADERS.get(name, name.replace(" x ", " at "))
            header = (key, self.count_headers.get(name, "samples"), "RMS (mV)", "mean (mV)", "share of SE (%)")
            body = [
                (r.label, str(r.n), _num(r.rms_mv, ".3f"), _num(r.mean_mv, "+.3f"), _num(100 * r.share, ".1f"))
                for r in rows
            ]
            width = [max(len(x[j]) for x in [header, *body]) for j in range(5)]

            def fmt(cells, width=width):
                return "  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(cells, width)))

            lines += ["", f"{self.titles.get(name, name)}", fmt(header), "  ".join("-" * w for w in width)]
            lines += [fmt(b) for b in body]
        if self.notes:
            lines += ["", "notes:"] + [f"- {n}" for n in self.notes]
        if hotspots:
            spots = self.hotspots(hotspots)
            lines += ["", "hotspots (RMS above the overall):"]
            lines += [f"- {s}" for s in spots] if spots else ["- none: no part of the data stands out."]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()

    def to_dict(self) -> dict:
        """JSON-ready: ``overall``, ``tables`` (title, count, rows), ``notes``, ``settings``, ``hotspots``."""
        return {
            "residual": "measured - simulated terminal voltage (mV)",
            "overall": self.overall.to_dict(),
            "tables": {
                name: {"title": self.titles.get(name, name), "count": self.count_headers.get(name, "samples"),
                       "rows": [r.to_dict() for r in rows]}
                for name, rows in self.tables.items()
            },
            "notes": list(self.notes),
            "settings": dict(self.settings),
            "hotspots": self.hotspots(),
        }


def _num(x: float, spec: str) -> str:
    return format(x, spec) if math.isfinite(x) else "-"


def _describe(table: str, label: str) -> str:
    if table == "test":
        return f"test {label}"
    if table == "temperature":
        return f"at {label}"
    if table == "since_direction_change":
        return label if label == _BEFORE_LOAD else f"{label} after a current-direction change"
    if table == "rest_load":
        return {"rest": "at rest", "load": "under load"}.get(label, label)
    return label


# --------------------------------------------------------------------------
# breakdowns


def _edges(values, name: str, *, positive: bool = True) -> np.ndarray:
    e = np.asarray(values, dtype=np.float64).ravel()
    if e.size == 0 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0) or (positive and e[0] <= 0):
        raise LpvjaxError(
            f"localise: {name} = {values!r} must be {'positive, ' if positive else ''}finite and strictly increasing."
        )
    return e


def _soc_edges(soc_bands) -> np.ndarray:
    if np.ndim(soc_bands) == 0:
        w = float(soc_bands)
        if not (0.0 < w <= 1.0):
            raise LpvjaxError(f"localise: soc_bands = {soc_bands!r}: a band width must be a fraction in (0, 1].")
        m = math.ceil(1.0 / w - 1e-9)
        e = np.round(w * np.arange(m + 1), 12)
        e[-1] = 1.0
        return e
    e = _edges(soc_bands, "soc_bands", positive=False)
    if e.size < 2:
        raise LpvjaxError(f"localise: soc_bands = {soc_bands!r}: give a width or at least two SoC edges (fractions).")
    return e


def _g(x: float) -> str:
    return f"{x:g}"


def _bin_labels(edges: np.ndarray, unit: str, scale: float = 1.0, sep: str = " ") -> list[str]:
    """Labels of the bins ``(<e0, e0-e1, ..., >e_last)``."""
    v = [_g(scale * e) for e in edges]
    return ([f"< {v[0]}{sep}{unit}"] + [f"{a}-{b}{sep}{unit}" for a, b in itertools.pairwise(v)]
            + [f"> {v[-1]}{sep}{unit}"])


class _Groups:
    """Per-sample group codes over the pooled samples with their labels; ``optional`` rows vanish when empty."""

    def __init__(self, codes: np.ndarray, labels: list[str], optional: frozenset[int] = frozenset()):
        self.codes, self.labels, self.optional = codes, labels, optional


def _rows(groups: _Groups, r: np.ndarray, total_sse: float, keep_empty: bool = True) -> tuple[Row, ...]:
    m = len(groups.labels)
    n = np.bincount(groups.codes, minlength=m)
    s = np.bincount(groups.codes, weights=r, minlength=m)
    ss = np.bincount(groups.codes, weights=r * r, minlength=m)
    members = np.split(np.argsort(groups.codes, kind="stable"), np.cumsum(n)[:-1])
    out = []
    for j, label in enumerate(groups.labels):
        if n[j] == 0 and (j in groups.optional or not keep_empty):
            continue
        rms = 1e3 * math.sqrt(ss[j] / n[j]) if n[j] else math.nan
        mean = 1e3 * float(s[j]) / n[j] if n[j] else math.nan
        share = float(ss[j]) / total_sse if total_sse > 0 else math.nan
        key = hashlib.blake2b(members[j].tobytes(), digest_size=12).hexdigest()
        out.append(Row(label, int(n[j]), rms, mean, share, key))
    return tuple(out)


def _rest_mask(rec: ResidualRecord, rest_c_rate: float, rest_current_a: float) -> np.ndarray:
    limit = rest_c_rate * rec.capacity_ah if rec.capacity_ah is not None else rest_current_a
    return np.abs(rec.current_a) < limit


def time_since_direction_change(time_s, current_a, rest) -> np.ndarray:
    """Seconds since the current last changed direction, per sample; NaN before the first load.

    ``rest`` (bool, shape (N,)) marks rest samples; they keep the direction
    of the last non-rest sample (a rest after discharge belongs to the
    discharge).  The time counts from the first sample of the present
    direction, so that sample has 0 s.  The first load of a record counts
    from its own first sample (the history before the record is unknown);
    samples before any load are NaN.
    """
    t = np.asarray(time_s, np.float64)
    i = np.asarray(current_a, np.float64)
    idx = np.arange(t.size)
    direction = np.where(np.asarray(rest, bool), 0, np.sign(i)).astype(np.int64)
    last = np.maximum.accumulate(np.where(direction != 0, idx, -1))
    eff = np.where(last >= 0, direction[np.maximum(last, 0)], 0)
    change = np.concatenate([[eff[0] != 0], eff[1:] != eff[:-1]])
    start = np.maximum.accumulate(np.where(change, idx, -1))
    return np.where(eff != 0, t - t[np.maximum(start, 0)], np.nan)


def _zoh_resample(t: np.ndarray, x: np.ndarray, period: float) -> np.ndarray:
    """Window means of the zero-order-hold signal (t, x) over ``[t0 + j T, t0 + (j+1) T)``."""
    n_win = max(1, math.floor((t[-1] - t[0]) / period + 1e-9))
    edges = t[0] + period * np.arange(n_win + 1)
    edges[-1] = min(edges[-1], t[-1])
    cum = np.concatenate([[0.0], np.cumsum(x[:-1] * np.diff(t))])
    k = np.clip(np.searchsorted(t, edges, side="right") - 1, 0, t.size - 1)
    integral = cum[k] + x[k] * (edges - t[k])
    return np.diff(integral) / np.diff(edges)


def _frequency_table(records, edges_hz, nonuniform, tol) -> tuple[tuple[Row, ...], list[str]]:
    n_bands = edges_hz.size + 1
    energy = np.zeros(n_bands)  # V^2 summed over samples
    bins = np.zeros(n_bands, dtype=np.int64)
    dc_energy, dc_sum, n_total = 0.0, 0.0, 0
    resampled, f_lo, f_hi = [], math.inf, 0.0
    for j, rec in enumerate(records):
        t, r = rec.time_s, rec.residual_v
        dt = np.diff(t)
        period = float(np.median(dt))
        off = np.flatnonzero(np.abs(dt - period) > tol * period)
        if off.size:
            if nonuniform == "error":
                k = int(off[0]) + 1
                raise DataError(
                    f"ResidualRecord {rec.source!r} (record {j}): sample {k} is {dt[k - 1]:g} s after the previous "
                    f"one, not the median period {period:g} s ({off.size} such steps); the periodogram needs uniform "
                    "time stamps. Resample the test (lpvjax.data.resample) or pass nonuniform='resample'."
                )
            r = _zoh_resample(t, r, period)
            resampled.append(rec.source)
        n = r.size
        mean = float(np.mean(r))
        dc_energy += n * mean * mean
        dc_sum += n * mean
        n_total += n
        if n < 2:
            continue
        spec = np.abs(np.fft.rfft(r - mean)) ** 2 / n
        weight = np.full(spec.size, 2.0)
        weight[0] = 1.0
        if n % 2 == 0:
            weight[-1] = 1.0
        freq = np.fft.rfftfreq(n, period)[1:]
        code = np.searchsorted(edges_hz, freq, side="right")
        energy += np.bincount(code, weights=(weight * spec)[1:], minlength=n_bands)
        bins += np.bincount(code, minlength=n_bands)
        f_lo, f_hi = min(f_lo, float(freq[0])), max(f_hi, float(freq[-1]))
    total = dc_energy + float(energy.sum())
    labels = _bin_labels(edges_hz, "Hz")
    rows = [Row("mean (DC)", len(records), 1e3 * math.sqrt(dc_energy / n_total), 1e3 * dc_sum / n_total,
                dc_energy / total if total > 0 else math.nan)]
    for b in range(n_bands):
        rows.append(Row(labels[b], int(bins[b]), 1e3 * math.sqrt(energy[b] / n_total) if bins[b] else math.nan,
                        0.0 if bins[b] else math.nan, float(energy[b] / total) if total > 0 else math.nan))
    notes = [
        ("frequency: one-sided periodogram of each test's residual with its mean removed (the mean is the "
         "'mean (DC)' row); band energies are summed over tests, a band's RMS is sqrt(band energy / all samples) "
         f"and its share is of the summed energy; the tests resolve {f_lo:.3g} to {f_hi:.3g} Hz "
         "(1 / duration to the Nyquist frequency), so bands outside that have no bins.")
    ]
    if resampled:
        notes.append(
            f"frequency: {len(resampled)} test(s) with non-uniform time stamps ({', '.join(resampled)}) were "
            "resampled to their median period (window means, zero-order hold) for the periodogram only; their "
            "frequency shares are of the resampled residual's energy."
        )
    else:
        notes.append("frequency: all tests are uniformly sampled (within "
                     f"{100 * tol:g} % of their median period), so the energies equal the squared errors (Parseval).")
    return tuple(rows), notes


def localise(
    records: Sequence[ResidualRecord] | ResidualRecord,
    *,
    soc_bands: float | Sequence[float] = 0.1,
    c_rate_edges: Sequence[float] = (0.5, 1.0, 2.0),
    rest_c_rate: float = REST_C_RATE,
    rest_current_a: float = 1e-3,
    since_edges_s: Sequence[float] = (10.0, 100.0, 1000.0),
    frequency_edges_hz: Sequence[float] = (1e-3, 1e-2, 1e-1),
    nonuniform: Literal["resample", "error"] = "resample",
    uniform_tolerance: float = 0.01,
    crosses: Sequence[tuple[str, str]] = (("current", "temperature"),),
) -> Localisation:
    """Break the pooled residual (measured - simulated voltage) of ``records`` down; see the module doc.

    Breakdowns (each row: samples, RMS (mV), mean (mV), share of the total
    squared error; the pooled samples weigh one each):

    - ``test``: one row per record, labelled by its source.
    - ``temperature``: one row per soak temperature, ``"25 degC"``.
    - ``soc``: SoC bands, ``soc_bands`` a width (fraction, default 0.1:
      0-10 %, ..., 90-100 %) or the band edges (fractions).  A band is
      ``[lo, hi)``, the last ``[lo, hi]``; rows ``"SoC < ..."`` / ``"SoC > ..."``
      appear only if samples fall outside the edges.
    - ``current``: ``rest`` (``|i| < rest_c_rate * capacity``, default C/100, the rest level
      of :mod:`lpvjax.coverage` too: a cycler's current noise at rest, e.g. 5 mA on a 2.3 Ah
      cell, stays below it),
      then ``charge`` (i < 0) and ``discharge`` (i > 0) each in the C-rate
      bins ``< e0, e0-e1, ..., > e_last`` of ``c_rate_edges`` (C-rate =
      ``|i| / capacity_ah``; a bin is ``[lo, hi)``).  Records without a
      capacity use ``|i| < rest_current_a`` (A) for rest and land in
      ``"charge (no capacity)"`` / ``"discharge (no capacity)"``.
    - ``rest_load``: ``rest`` and ``load``, as above.
    - ``since_direction_change``: seconds since the current last changed
      direction (:func:`time_since_direction_change`: rest samples keep
      the direction of the last load), in the bins of ``since_edges_s``
      (default ``< 10 s, 10-100 s, 100-1000 s, > 1000 s``), plus
      ``"before first load"`` when a record starts at rest.
    - ``frequency``: the ``"mean (DC)"`` row (the mean of each test,
      ``N * mean**2`` summed) and the bands of ``frequency_edges_hz``
      (default ``< 0.001, 0.001-0.01, 0.01-0.1, > 0.1 Hz``): one-sided
      periodogram energy of each test's mean-removed residual, summed over
      tests.  Its ``n`` counts periodogram bins (one DC bin per test).
      The periodogram needs uniform time stamps: a test whose steps differ
      from its median period by more than ``uniform_tolerance`` (relative)
      is resampled to the median period by zero-order-hold window means
      (``nonuniform="resample"``, noted in ``notes``), or is an error
      (``nonuniform="error"``).
    - ``crosses``: pairs of sample breakdowns shown jointly, e.g.
      ``("current", "temperature")`` gives the table
      ``"current x temperature"`` with rows ``"charge > 2C at -5 degC"``
      (non-empty combinations only).

    Raises :class:`~lpvjax.errors.DataError` naming the record and sample for
    bad records (empty, mismatched lengths, non-finite values, time not
    increasing) and :class:`~lpvjax.errors.LpvjaxError` for bad settings.
    """
    if isinstance(records, ResidualRecord):
        records = [records]
    records = list(records)
    if not records:
        raise LpvjaxError("localise: no records; pass one ResidualRecord per test (see residual_record).")
    for j, rec in enumerate(records):
        if not isinstance(rec, ResidualRecord):
            raise LpvjaxError(
                f"localise: record {j} is a {type(rec).__name__}, not a ResidualRecord; build it with "
                "lpvjax.localise.residual_record(test, simulated_voltage_v)."
            )
        _check_record(rec, j)
    if nonuniform not in ("resample", "error"):
        raise LpvjaxError(f"localise: nonuniform = {nonuniform!r}; use 'resample' or 'error'.")
    for name, val in (("rest_c_rate", rest_c_rate), ("rest_current_a", rest_current_a),
                      ("uniform_tolerance", uniform_tolerance)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
            raise LpvjaxError(f"localise: {name} = {val!r} must be a non-negative number.")
    soc_e = _soc_edges(soc_bands)
    c_e = _edges(c_rate_edges, "c_rate_edges")
    s_e = _edges(since_edges_s, "since_edges_s")
    f_e = _edges(frequency_edges_hz, "frequency_edges_hz")
    crosses = [tuple(c) for c in crosses]
    for c in crosses:
        if len(c) != 2 or c[0] == c[1] or not set(c) <= set(_SAMPLE_BREAKDOWNS):
            raise LpvjaxError(
                f"localise: cross {c!r} must name two different breakdowns of {', '.join(_SAMPLE_BREAKDOWNS)}."
            )

    r = np.concatenate([rec.residual_v for rec in records])
    total_sse = float(np.sum(r * r))
    n_total = r.size
    cat = np.concatenate

    # test
    names, seen = [], {}
    for rec in records:
        seen[rec.source] = seen.get(rec.source, 0) + 1
        names.append(rec.source if seen[rec.source] == 1 else f"{rec.source} #{seen[rec.source]}")
    groups: dict[str, _Groups] = {
        "test": _Groups(cat([np.full(rec.n_samples, j) for j, rec in enumerate(records)]), names)
    }

    # temperature
    temps = sorted({round(rec.temperature_c, 6) for rec in records})
    groups["temperature"] = _Groups(
        cat([np.full(rec.n_samples, temps.index(round(rec.temperature_c, 6))) for rec in records]),
        [f"{t:g} degC" for t in temps],
    )

    # SoC bands: [lo, hi), last [lo, hi]; outside rows only when used
    z = cat([rec.soc for rec in records])
    code = np.searchsorted(soc_e, z, side="right")  # 0: below, 1..m: band, m+1: above
    code[z == soc_e[-1]] = soc_e.size - 1
    pct = [_g(100 * e) for e in soc_e]
    soc_labels = ([f"SoC < {pct[0]} %"] + [f"SoC {a}-{b} %" for a, b in itertools.pairwise(pct)]
                  + [f"SoC > {pct[-1]} %"])
    groups["soc"] = _Groups(code, soc_labels, frozenset({0, soc_e.size}))

    # current: rest, charge bins, discharge bins, (no capacity) rows
    n_bins = c_e.size + 1
    rest_l, since_l, cur_l = [], [], []
    for rec in records:
        rest = _rest_mask(rec, rest_c_rate, rest_current_a)
        rest_l.append(rest)
        since_l.append(time_since_direction_change(rec.time_s, rec.current_a, rest))
        charge = rec.current_a < 0
        if rec.capacity_ah is not None:
            b = np.searchsorted(c_e, np.abs(rec.current_a) / rec.capacity_ah, side="right")
            c = np.where(charge, 1 + b, 1 + n_bins + b)
        else:
            c = np.where(charge, 1 + 2 * n_bins, 2 + 2 * n_bins)
        cur_l.append(np.where(rest, 0, c))
    rest = cat(rest_l)
    c_labels = _bin_labels(c_e, "C", sep="")
    cur_labels = (["rest"] + [f"charge {x}" for x in c_labels] + [f"discharge {x}" for x in c_labels]
                  + ["charge (no capacity)", "discharge (no capacity)"])
    groups["current"] = _Groups(cat(cur_l), cur_labels, frozenset({2 * n_bins + 1, 2 * n_bins + 2}))
    groups["rest_load"] = _Groups(np.where(rest, 0, 1), ["rest", "load"])

    since = cat(since_l)
    s_code = np.where(np.isnan(since), s_e.size + 1, np.searchsorted(s_e, np.nan_to_num(since), side="right"))
    groups["since_direction_change"] = _Groups(
        s_code, _bin_labels(s_e, "s") + [_BEFORE_LOAD], frozenset({s_e.size + 1})
    )

    tables = {name: _rows(g, r, total_sse) for name, g in groups.items()}
    freq_rows, notes = _frequency_table(records, f_e, nonuniform, float(uniform_tolerance))
    tables["frequency"] = freq_rows
    titles, counts = dict(_TITLES), {name: "samples" for name in tables}
    counts["frequency"] = "bins"
    for a, b in crosses:
        ga, gb = groups[a], groups[b]
        m = len(gb.labels)
        joint = _Groups(ga.codes * m + gb.codes, [f"{x} at {y}" for x in ga.labels for y in gb.labels])
        name = f"{a} x {b}"
        tables[name] = _rows(joint, r, total_sse, keep_empty=False)
        titles[name] = f"by {_KEY_HEADERS[a]} and {_KEY_HEADERS[b]} (non-empty combinations)"
        counts[name] = "samples"

    rest_rule = f"|i| < {rest_c_rate:g} C" + (
        f" (records without capacity: |i| < {rest_current_a:g} A)"
        if any(rec.capacity_ah is None for rec in records) else "")
    notes = [
        "residual = measured - simulated; every sample weighs one; shares are fractions of the total squared error.",
        f"rest: {rest_rule}; charge is i < 0, discharge i > 0 (current positive on discharge).",
        ("time since direction change: rest keeps the direction of the last load; each record's first load "
         "counts from its own start (earlier history unknown)."),
        *notes,
    ]
    overall = Row("all", n_total, 1e3 * math.sqrt(total_sse / n_total), 1e3 * float(np.mean(r)),
                  1.0 if total_sse > 0 else math.nan)
    settings = {
        "soc_edges": soc_e.tolist(),
        "c_rate_edges": c_e.tolist(),
        "rest_c_rate": float(rest_c_rate),
        "rest_current_a": float(rest_current_a),
        "since_edges_s": s_e.tolist(),
        "frequency_edges_hz": f_e.tolist(),
        "nonuniform": nonuniform,
        "uniform_tolerance": float(uniform_tolerance),
        "crosses": [list(c) for c in crosses],
    }
    return Localisation(tables=tables, overall=overall, titles=titles, count_headers=counts, notes=tuple(notes),
                        settings=settings)
