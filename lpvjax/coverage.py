"""SoC coverage per temperature: which knots each temperature's data can identify.

Cold cells reach their cut-off voltage early, so the SoC range that the fit
tests cover shrinks with temperature (Plett's A123 at -25 degC stops near
50 % SoC).  One knot set shared by all temperatures cannot serve all of them:
a knot above a temperature's highest SoC is never excited, and two knots
below its lowest SoC give splines that differ by a constant on every sample.
Instead of refusing the whole campaign, :func:`fit_campaign
<lpvjax.pipeline.fit_campaign>` identifies each temperature on the subset of
the campaign's knots that its data excite (:func:`identifiable_knots`), puts
the result back on the campaign's knots with the same function
(:func:`expand_knots`: zero coefficients on the knots it did not use), and
below a temperature's data borrows the SoC shape of each resistance from the
nearest temperature that has data there (:func:`tie_uncovered`).  Every such
step is a :class:`Coverage` line in the fit's report.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._constants import REST_C_RATE as REST_C_RATE
from .data import Test, soc
from .errors import DataError, LpvjaxError
from .isothermal import DIRECTIONS, IsothermalModel
from .scheduling import node_matrix

#: A knot must lie this far (SoC fraction) below the highest SoC reached in each direction.
KNOT_MARGIN = 0.02


def excited_range(tests: Sequence[Test]) -> tuple[float, float]:
    """SoC range ``(lo, hi)`` in which *both* current directions were exercised by ``tests``.

    A direction counts where ``|i|`` exceeds :data:`REST_C_RATE` times the
    capacity.  ``lo`` is the highest of the two directions' lowest SoC, ``hi``
    the lowest of their highest SoC.  Raises naming the temperature and the
    direction if one direction is never exercised.
    """
    ranges = []
    for sign, name in ((1.0, "discharge"), (-1.0, "charge")):
        zs = []
        for t in tests:
            live = np.abs(t.current_a) > REST_C_RATE * t.capacity_ah
            zs.append(soc(t)[live & (np.sign(t.current_a) == sign)])
        z = np.concatenate(zs) if zs else np.empty(0)
        if z.size == 0:
            temps = sorted({t.temperature_c for t in tests})
            raise DataError(
                f"the fit tests at {', '.join(f'{x:g}' for x in temps)} degC never {name}; the "
                "direction-split model needs both directions at every temperature. Add a test that "
                f"{'discharges' if sign > 0 else 'charges'}, or leave that temperature out."
            )
        ranges.append((float(z.min()), float(z.max())))
    return max(r[0] for r in ranges), min(r[1] for r in ranges)


def identifiable_knots(knots: np.ndarray, soc_range: tuple[float, float], margin: float = KNOT_MARGIN) -> np.ndarray:
    """The knots of ``knots`` that data covering ``soc_range`` can identify.

    Knots at or above ``hi - margin`` are dropped (never, or hardly, excited);
    of the knots at or below ``lo`` only the highest is kept (the others are
    collinear with it on every sample).  May be empty.
    """
    lo, hi = soc_range
    knots = np.asarray(knots, np.float64)
    kept = knots[knots < hi - margin]
    under = kept[kept <= lo + 1e-9]
    if under.size:
        kept = kept[kept >= under.max()]
    return kept


def expand_knots(model: IsothermalModel, knots: np.ndarray) -> IsothermalModel:
    """``model`` (identified on a subset of ``knots``) written on ``knots``: the same function.

    Every spline ``c_0 + sum_j c_j max(z - rho_j, 0)`` is unchanged when knots
    with ``c_j = 0`` are added, so the coefficients of the knots that
    ``model`` did not use are zero in ``B`` and ``D``.  Raises if a knot of
    ``model`` is not in ``knots``.
    """
    knots = np.asarray(knots, np.float64)
    own = np.asarray(model.knots, np.float64)
    pos = np.searchsorted(knots, own)
    if own.size and (np.any(pos >= knots.size) or not np.allclose(knots[np.minimum(pos, knots.size - 1)], own)):
        raise LpvjaxError(f"expand_knots: knots {own.tolist()} are not a subset of {knots.tolist()}.")
    s1, s1_own = knots.size + 1, own.size + 1
    cols = np.concatenate([[0], 1 + pos])

    def widen(mat: np.ndarray) -> np.ndarray:
        out = np.zeros((mat.shape[0], 2 * s1))
        for d in range(len(DIRECTIONS)):
            out[:, d * s1 + cols] = mat[:, d * s1_own : (d + 1) * s1_own]
        return out

    return IsothermalModel(model.temperature_c, model.dt_s, knots, model.A, widen(model.B), model.C, widen(model.D),
                           model.form, model.singular_values, model.notes, model.soc_range)


@dataclass(frozen=True)
class Coverage:
    """How one temperature's SoC coverage was handled.

    Attributes:
        temperature_c: the temperature (degC).
        soc_range: SoC range in which both directions were exercised.
        knots: the campaign knots identified at this temperature.
        dropped: the campaign knots that this temperature's data cannot identify.
        tied_to_c: temperature (degC) whose resistance shape was borrowed below the data, or ``None``.
        tied_nodes: SoC nodes whose resistances were borrowed from ``tied_to_c``.
        collinear: the knots of ``dropped`` that lie inside the data but with too few samples
            around them to tell their spline channels apart (the model is linear across them).
        tie_rejected: why the borrowed shape was not kept (it fitted this temperature's own
            tests worse than the constant extension, with the two RMS figures), or empty.
    """

    temperature_c: float
    soc_range: tuple[float, float]
    knots: tuple[float, ...]
    dropped: tuple[float, ...]
    tied_to_c: float | None = None
    tied_nodes: tuple[float, ...] = ()
    collinear: tuple[float, ...] = ()
    tie_rejected: str = ""

    def describe(self) -> str:
        """One line for the fit's report."""
        lo, hi = self.soc_range
        if not self.dropped:
            return f"{self.temperature_c:g} degC: the fit tests cover SoC {lo:.2f}-{hi:.2f}; every knot identified"
        first = min(self.knots) if self.knots else 1.0
        thin = [k for k in self.dropped if np.any(np.isclose(self.collinear, k))]
        out = [k for k in self.dropped if k not in thin]
        below = [k for k in out if k < first]
        above = [k for k in out if k >= first]
        lines = []
        if thin:
            many = len(thin) > 1
            lines.append(f"{self.temperature_c:g} degC: too few samples near knot{'s' if many else ''} "
                         f"{', '.join(f'{k:g}' for k in thin)} to identify {'their' if many else 'its'} spline "
                         f"channels (the data cover SoC {lo:.2f}-{hi:.2f}), so the resistances are linear across "
                         f"{'them' if many else 'it'} at this temperature")
        if not out:
            return "; ".join(lines) + "."
        many = len(out) > 1
        text = (f"{self.temperature_c:g} degC: the fit tests cover SoC only {lo:.2f}-{hi:.2f}, so knot{'s' if many else ''} "
                f"{', '.join(f'{k:g}' for k in out)} {'are' if many else 'is'} not identified there (")
        parts = []
        if above:
            parts.append("the spline extends linearly above the data")
        if below and self.tied_to_c is not None:
            parts.append(f"below SoC {first:g} the resistances take the SoC shape of {self.tied_to_c:g} degC "
                         f"at nodes {', '.join(f'{k:g}' for k in self.tied_nodes)}")
        elif below:
            parts.append(f"the resistances are constant below SoC {first:g}"
                         + (f", since {self.tie_rejected}" if self.tie_rejected else ""))
        text += "; ".join(parts)
        return "; ".join(lines + [text + "). Simulating there is extrapolation."])


def _node_values(model: IsothermalModel) -> tuple[np.ndarray, np.ndarray]:
    """Resistances at the nodes (knots and SoC 1): R0 (2, s+1) and R_k (n, 2, s+1), ohm."""
    M = node_matrix(np.asarray(model.knots, np.float64))
    r0, rk = model.resistance_coefficients()
    return r0 @ M.T, rk @ M.T


def _with_node_values(model: IsothermalModel, r0: np.ndarray, rk: np.ndarray) -> IsothermalModel:
    """``model`` with its B, D set from node resistances (inverse of :func:`_node_values`)."""
    Minv = np.linalg.inv(node_matrix(np.asarray(model.knots, np.float64)))
    return model.with_resistance_coefficients(r0 @ Minv.T, rk @ Minv.T)


def tie_uncovered(models: Sequence[IsothermalModel], used: Sequence[np.ndarray]) -> tuple[list[IsothermalModel], list[tuple[float | None, tuple[float, ...]]]]:
    """Below each temperature's data, borrow the resistances' SoC shape from the nearest temperature.

    ``models`` are on the campaign knots (:func:`expand_knots`), ``used[a]``
    the knots model ``a`` identified.  At a node below the lowest used knot
    ``rho_a`` of model ``a``, ``R_a(node) = R_a(rho_a) * R_b(node) / R_b(rho_a)``
    for R0 and, with ``R_b`` the sum of ``b``'s branch resistances, for each R_k (each
    direction), where ``b`` is the
    nearest temperature (in 1/T) that identified that node, provided both
    ratios' values are positive; otherwise the constant extension stays.
    Time constants do not depend on SoC and are left alone.  Returns the
    models and, per model, ``(temperature borrowed from, nodes tied)``.
    """
    out, info = list(models), []
    inv_t = np.array([1.0 / (m.temperature_c + 273.15) for m in models])
    for a, m in enumerate(models):
        knots = np.asarray(m.knots, np.float64)
        own = np.asarray(used[a], np.float64)
        if own.size == 0 or np.isclose(own.min(), knots.min()):
            info.append((None, ()))
            continue
        edge = int(np.argmin(np.abs(knots - own.min())))
        nodes = np.arange(edge)  # node j is knot j; these lie below the data
        donors = [b for b in np.argsort(np.abs(inv_t - inv_t[a]), kind="stable")
                  if b != a and np.asarray(used[b]).size and np.asarray(used[b]).min() <= knots[0] + 1e-9]
        if not donors:
            info.append((None, ()))
            continue
        b = int(donors[0])
        r0a, rka = _node_values(m)
        r0b, rkb = _node_values(models[b])
        if models[b].order != m.order or np.any(r0b[:, : edge + 1] <= 0) or np.any(rkb[:, :, : edge + 1] <= 0):
            info.append((None, ()))
            continue
        r0a, rka = r0a.copy(), rka.copy()
        r0a[:, nodes] = r0a[:, [edge]] * r0b[:, nodes] / r0b[:, [edge]]
        # the branches take the shape of the donor's *sum* of branch resistances: how the sum splits
        # between branches at one node is far less certain than the sum, and one branch held near
        # its floor at the edge would multiply the borrowed values a hundredfold
        total = rkb.sum(axis=0)  # (2, s+1)
        rka[:, :, nodes] = rka[:, :, [edge]] * (total[:, nodes] / total[:, [edge]])[None]
        out[a] = _with_node_values(m, r0a, rka)
        info.append((float(models[b].temperature_c), tuple(float(k) for k in knots[nodes])))
    return out, info
