"""SoC knots where the data ask for them: a greedy search over added knots, judged by an information criterion.

The paper schedules the gains on knots every 10 % SoC.  On electrochemical and real cells
the resistances change fastest with SoC near the end of the data (the approach to the
end-of-discharge knee), and a 10 % spline leaves a residual there that no other part of
the model can take up.  With every temperature's time constants fixed (the subspace
step's), the gains are a linear least squares in the knots' spline channels
(:func:`lpvjax.physical.fit_standard_form`, every resistance kept positive at every SoC
node), so a candidate knot costs one such fit per temperature.  :func:`search_knots`
tries the midpoint of every gap between the campaign's knots that is at least
:data:`MIN_GAP` wide and adds the one that lowers the fit tests' squared error most,
provided Akaike's information criterion falls by more than ``margin``:

``N_eff ln(SSE_before / SSE_after) - 2 k > margin``

where ``k`` is the number of gains the knot adds (two directions times the series and
every branch resistance, at each temperature whose data identify it) and ``N_eff`` the
effectively independent residual samples (:func:`lpvjax._stats.effective_samples`: the
residual of a model error is far from white, so ``N_eff`` is a few per cent of the samples);
then it searches again, up to ``max_added`` knots.  Akaike's criterion, not the Bayesian
one of :mod:`lpvjax.diagnose`: a knot does not name a physical effect, it only sets how
finely the gains follow SoC, and the criterion that targets the prediction error is the
fitting one for a smoothing choice (on white noise a knot still has to lower the squared
error by twice its gains' expected share to be added).  A knot is only used at the
temperatures whose data identify it (:func:`lpvjax.coverage.identifiable_knots`).
Nothing here looks at held-out tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._lti import lti_outputs
from ._stats import effective_samples
from .coverage import KNOT_MARGIN, identifiable_knots
from .errors import LpvjaxError
from .physical import (BranchNormals, StandardFit, branch_filter, branch_normals, eliminate_initial_states,
                       standard_form_from_gram)
from .scheduling import scheduling_input

#: Only gaps between knots at least this wide (SoC fraction) get a midpoint candidate: after a knot
#: is added in a 10 % gap, its two 5 % halves may take one more (where the resistances bend fastest).
MIN_GAP = 0.05 - 1e-9
#: At most this many knots are added.
MAX_ADDED = 3
#: The margin by which a knot must lower the information criterion (as :mod:`lpvjax.diagnose`'s default).
MARGIN = 10.0


@dataclass(frozen=True)
class Record:
    """One fit test as the identification saw it: resampled current (A, discharge > 0), SoC and
    over-voltage (V), all of one length."""

    current_a: np.ndarray
    z: np.ndarray
    y: np.ndarray


@dataclass(frozen=True)
class KnotSearch:
    """What :func:`search_knots` found.

    Attributes:
        knots: the campaign's knots after the search (the given ones plus ``added``).
        added: the knots added, in the order they were chosen.
        used: per temperature, the knots of ``knots`` that its data identify.
        fits: per temperature whose knots changed, the standard-form fit on ``used`` (same
            time constants).
        normals: per temperature, each record's branch normal-equation blocks on ``used``
            (:func:`lpvjax.physical.branch_normals`), for a caller that refits the feed-through
            (:func:`lpvjax.kinetics.identify_kinetics`).
        lines: one line per round for the fit's report: the best candidate, its gain and
            whether it was kept.
    """

    knots: np.ndarray
    added: tuple[float, ...]
    used: dict[float, np.ndarray]
    fits: dict[float, StandardFit]
    lines: tuple[str, ...]
    normals: dict[float, tuple[BranchNormals, ...]]


def _grown_normals(prev: BranchNormals, filt: np.ndarray, y: np.ndarray, old_of: np.ndarray) -> BranchNormals:
    """:func:`lpvjax.physical.branch_normals` of the regressors ``filt`` that grew from ``prev``'s:
    the blocks among the kept columns (column ``c`` was ``old_of[c]`` in ``prev``; ``-1``: new)
    are copied, those of the new columns formed; the initial-state blocks do not depend on the
    channels."""
    fresh, same = np.flatnonzero(old_of < 0), np.flatnonzero(old_of >= 0)
    phi_b = -filt.reshape(-1, y.size).T
    cols = phi_b.shape[1]
    new = phi_b[:, fresh]
    cross = new.T @ phi_b  # (fresh, all)
    g_bb = np.empty((cols, cols))
    g_bb[np.ix_(same, same)] = prev.g_bb[np.ix_(old_of[same], old_of[same])]
    g_bb[fresh, :] = cross
    g_bb[:, fresh] = cross.T
    h_b = np.empty(cols)
    h_b[same], h_b[fresh] = prev.h_b[old_of[same]], new.T @ y
    g_bx = np.empty((cols, prev.xcol.shape[1]))
    g_bx[same], g_bx[fresh] = prev.g_bx[old_of[same]], new.T @ prev.xcol
    return BranchNormals(phi_b, prev.xcol, g_bb, h_b, g_bx, prev.gi, prev.h_x, prev.y_rest)


class _Temperature:
    """One temperature's normal equations over every channel a knot set may use, formed once.

    The regressors of :func:`lpvjax.physical.fit_standard_form` are, per branch and for the
    feed-through, one column per channel (a direction's base current or its hinge at one
    knot), and a knot set uses a subset of the channels: its normal equations (each test's
    initial state eliminated) are a principal submatrix of those over all channels.  So the
    Gram over every channel of the campaign's knots and candidates costs one pass over the
    data, and each trial knot set a small solve (:func:`lpvjax.physical.standard_form_from_gram`).
    """

    def __init__(self, records: Sequence[Record], lam: np.ndarray, keys: Sequence[float]):
        self.records, self.lam = list(records), np.asarray(lam, np.float64)
        self.keys: list[float] = []
        self.normals: list[BranchNormals] = []
        self._build(sorted({float(k) for k in keys}))

    def _build(self, keys: list[float]) -> None:
        # a channel's branch filters do not depend on the other channels: on a rebuild (a later
        # round's knots) the channels formed before are taken from the previous regressors and
        # only the new ones are filtered
        names: list[float | None] = [None, *keys]  # None: the base current, then one hinge per key
        old_names: list[float | None] = [None, *self.keys] if self.normals else []
        previous, g1, g1_old = self.normals, len(names), len(old_names)
        n = self.lam.size
        self.keys, self.normals = keys, []
        hinge = np.asarray(keys, np.float64)

        new_cols = [d * g1 + c for d in range(2) for c, k in enumerate(names) if k not in old_names]
        # (channel, its branch columns in the previous phi_b): phi_b's column (k, j) = -filter_k(mu_j)
        kept = [(d * g1 + c, np.arange(n) * 2 * g1_old + d * g1_old + old_names.index(k))
                for d in range(2) for c, k in enumerate(names) if k in old_names]

        # on a rebuild, the Gram blocks among kept columns are taken from the previous ones too
        # (they are the same products); only the rows of the new columns are formed
        m_all = 2 * g1
        old_of = np.full(n * m_all, -1)  # phi_b column -> its column in the previous phi_b (-1: new)
        for col, src in kept:
            old_of[np.arange(n) * m_all + col] = src

        def blocks(e: int, rec: Record):
            mu = scheduling_input(rec.current_a, rec.z, hinge)  # (N, 2 (len(keys) + 1)), direction-major
            filt = np.empty((n, 2 * g1, rec.y.size))
            if new_cols:
                filt[:, new_cols] = branch_filter(mu[:, new_cols], self.lam)
            for col, src in kept:
                filt[:, col] = -previous[e].phi_b[:, src].T
            if previous:
                self.normals.append(_grown_normals(previous[e], filt, rec.y, old_of))
            else:
                self.normals.append(branch_normals(mu, rec.y, self.lam, filt))
            return self.normals[-1].with_feedthrough(mu, rec.y)

        self.S, self.r, self.yy, self.schur = eliminate_initial_states(
            blocks(e, rec) for e, rec in enumerate(self.records))

    def _channels(self, knots: np.ndarray) -> list[int]:
        """Indices of the knot set's scheduling channels among the all-channel ones (direction-major:
        per direction the base current, then the knots' hinges)."""
        if any(float(k) not in self.keys for k in knots):
            self._build(sorted(set(self.keys) | {float(k) for k in knots}))
        g1 = len(self.keys) + 1
        local = [0] + [1 + self.keys.index(float(k)) for k in knots]
        return [d * g1 + c for d in range(2) for c in local]

    def _columns(self, knots: np.ndarray) -> np.ndarray:
        """Indices into the all-channel regressors of the knot set's columns, in
        :func:`lpvjax.physical.fit_standard_form`'s order (gain-major, then direction, base, knots)."""
        chans = self._channels(knots)
        g1 = len(self.keys) + 1
        return np.array([g * 2 * g1 + c for g in range(self.lam.size + 1) for c in chans])

    def normals_on(self, knots: np.ndarray) -> tuple[BranchNormals, ...]:
        """Each record's :func:`lpvjax.physical.branch_normals` on ``knots`` (principal sub-blocks of the
        all-channel ones; the same to rounding as forming them on those knots' channels)."""
        chans = self._channels(np.asarray(knots, np.float64))
        m_all = 2 * (len(self.keys) + 1)
        cols = np.array([k * m_all + c for k in range(self.lam.size) for c in chans])
        return tuple(BranchNormals(b.phi_b[:, cols], b.xcol, b.g_bb[np.ix_(cols, cols)], b.h_b[cols], b.g_bx[cols],
                                   b.gi, b.h_x, b.y_rest) for b in self.normals)

    def fit(self, knots: np.ndarray) -> StandardFit:
        """The standard-form fit on ``knots`` (the same as :func:`lpvjax.physical.fit_standard_form`)."""
        knots = np.asarray(knots, np.float64)
        idx = self._columns(knots)
        schur = [(g_px[idx], gi, h_x) for g_px, gi, h_x in self.schur]
        return standard_form_from_gram(self.S[np.ix_(idx, idx)], self.r[idx], self.yy, schur, self.lam, knots)

    def residuals(self, fit: StandardFit, knots: np.ndarray) -> list[np.ndarray]:
        """Open-loop residuals (V) from rest of the fit's model on every record."""
        n = self.lam.size
        mus = [scheduling_input(r.current_a, r.z, knots) for r in self.records]
        ys = lti_outputs(np.diag(self.lam), fit.B, -np.ones((1, n)), fit.D, mus)
        return [r.y - y[:, 0] for r, y in zip(self.records, ys)]


def _check_inputs(records, lam, used, covered) -> None:
    """Every temperature in all four mappings, records of equal-length finite arrays, eigenvalues in (0, 1)."""
    temps = set(records)
    for name, other in (("lam", lam), ("used", used), ("covered", covered)):
        if set(other) != temps:
            raise LpvjaxError(f"search_knots: {name} has temperatures {sorted(other)}, records {sorted(temps)}; give "
                              "every temperature in all four.")
    for t, recs in records.items():
        if not recs:
            raise LpvjaxError(f"search_knots: no records at {t:g} degC; give its fit tests.")
        for j, r in enumerate(recs):
            arrays = [np.asarray(x, np.float64) for x in (r.current_a, r.z, r.y)]
            if len({a.shape for a in arrays}) != 1 or arrays[0].ndim != 1 or not all(np.all(np.isfinite(a)) for a in arrays):
                raise LpvjaxError(f"search_knots: record {j} at {t:g} degC needs current_a, z and y as finite 1-D "
                                  "arrays of one length.")
        lt = np.asarray(lam[t], np.float64)
        if lt.ndim != 1 or lt.size == 0 or not np.all((lt > 0) & (lt < 1)):
            raise LpvjaxError(f"search_knots: lam at {t:g} degC must hold eigenvalues in (0, 1) (an RC model), got "
                              f"{np.round(lt, 6).tolist()!s:.80}.")


def _candidates(knots: np.ndarray, covered: dict[float, tuple[float, float]], margin: float) -> list[float]:
    """Midpoints of the gaps of at least :data:`MIN_GAP` that some temperature's data identify."""
    out = []
    for a, b in zip(knots[:-1], knots[1:]):
        if b - a >= MIN_GAP:
            c = round(0.5 * (a + b), 10)
            trial = np.sort(np.append(knots, c))
            if any(np.any(np.isclose(identifiable_knots(trial, rng, margin), c)) for rng in covered.values()):
                out.append(c)
    return out


def search_knots(
    records: dict[float, Sequence[Record]],
    lam: dict[float, np.ndarray],
    knots: np.ndarray,
    used: dict[float, np.ndarray],
    covered: dict[float, tuple[float, float]],
    *,
    max_added: int = MAX_ADDED,
    criterion_margin: float = MARGIN,
    margin: float = KNOT_MARGIN,
) -> KnotSearch:
    """Add, greedily, the SoC knots whose spline channels lower the fit tests' error enough (module docstring).

    Args:
        records: per temperature, its fit tests as identified (:class:`Record`).
        lam: per temperature, the eigenvalues (``exp(-period / tau_k)``) of its model, kept fixed.
        knots: the campaign's knots; ``used``: the knots each temperature identified.
        covered: per temperature, the SoC range in which both directions were exercised.
        max_added, criterion_margin: at most this many knots, each lowering the criterion by more than
            this.
        margin: the distance below the highest SoC reached within which a knot is not identified.
    """
    knots = np.asarray(knots, np.float64)
    temps = sorted(records)
    _check_inputs(records, lam, used, covered)
    if max_added < 0 or not np.isfinite(criterion_margin):
        raise LpvjaxError(f"search_knots: max_added={max_added!r} must be >= 0 and criterion_margin="
                         f"{criterion_margin!r} finite.")
    keys = set(knots.tolist()) | set(_candidates(knots, covered, margin))
    state = {t: _Temperature(records[t], lam[t], sorted(keys)) for t in temps}
    used = {t: np.asarray(used[t], np.float64) for t in temps}
    fits = {t: state[t].fit(used[t]) for t in temps}
    res = [r for t in temps for r in state[t].residuals(fits[t], used[t])]
    n_eff = effective_samples(res)
    changed: dict[float, StandardFit] = {}
    added: list[float] = []
    lines: list[str] = []
    while len(added) < max_added:
        sse0 = sum(f.sse for f in fits.values())
        best = None
        for c in _candidates(knots, covered, margin):
            trial = np.sort(np.append(knots, c))
            new_used, new_fits, k = {}, {}, 0
            for t in temps:
                u = identifiable_knots(trial, covered[t], margin)
                u = u[np.isin(np.round(u, 10), np.round(np.append(used[t], c), 10))]  # keep earlier drops
                if np.any(np.isclose(u, c)):
                    new_used[t], new_fits[t] = u, state[t].fit(u)
                    k += 2 * (lam[t].size + 1)
            if not new_fits:
                continue
            sse1 = sse0 - sum(fits[t].sse - f.sse for t, f in new_fits.items())
            gain = n_eff * float(np.log(sse0 / max(sse1, 1e-300))) - 2.0 * k
            if best is None or gain > best[0]:
                best = (gain, c, trial, new_used, new_fits, sse0, sse1)
        if best is None:
            break
        gain, c, trial, new_used, new_fits, sse0, sse1 = best
        where = ", ".join(f"{t:g}" for t in new_used)
        verdict = "added" if gain > criterion_margin else "not added"
        lines.append(f"knot {c:g}: fit SSE {sse0:.4g} -> {sse1:.4g} V^2 at {where} degC (Akaike criterion "
                     f"gain {gain:+.4g} for {2 * sum(lam[t].size + 1 for t in new_used)} gains, N_eff {n_eff:.4g}, "
                     f"margin {criterion_margin:g}): {verdict}")
        if gain <= criterion_margin:
            break
        knots = trial
        added.append(float(c))
        for t in temps:
            if t in new_used:
                used[t], fits[t] = new_used[t], new_fits[t]
                changed[t] = new_fits[t]
    return KnotSearch(knots, tuple(added), used, changed, tuple(lines), {t: state[t].normals_on(used[t]) for t in temps})
