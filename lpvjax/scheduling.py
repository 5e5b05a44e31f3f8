"""Scheduling input of the LPV model (Hu & Yurkovich 2011, section 4.1).

The current ``i`` (A, positive on discharge) is split by direction,
``u_d = max(i, 0)`` and ``u_c = min(i, 0)``, and scheduled on SoC ``z``
through the linear-spline basis ``L_rho(z) = max(z - rho, 0)`` on knots
``rho_1 < ... < rho_s``.  With ``p(z) = [L_rho_1(z), ..., L_rho_s(z)]`` the
augmented input is

    mu = [u_c; p(z) u_c; u_d; p(z) u_d]          (2 (s + 1) channels),

so that an input gain ``b(z, dir) = c_0 + sum_j c_j L_rho_j(z)`` is piecewise
linear in SoC with breakpoints at the knots and constant below the first.

:func:`check_excitation` tests persistence of excitation: rank and
condition number of the Gram of the block-Hankel matrix of ``mu`` (channels
scaled to unit RMS), and on failure names the channels that cannot be told
apart and why, in battery terms.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .errors import DataError, ExcitationError

#: A channel is unexcited when its own block-Hankel Gram has fewer than this many
#: independent lags (or ``block_rows``, if smaller): it is constant over the horizon.
MIN_CHANNEL_LAGS = 8


def _namespace(*arrays):
    """``jax.numpy`` if any argument is a JAX array (or a tracer), else ``numpy``: the spline
    functions below run on the host for host data (no device program per record length) and
    inside jitted code for traced data."""
    return jnp if any(isinstance(x, jax.Array) for x in arrays) else np


def spline_basis(z: ArrayLike, knots: ArrayLike) -> Float[Array, "... s"]:
    """Linear-spline basis ``L_rho(z) = max(z - rho, 0)``, one column per knot (numpy for numpy input)."""
    xp = _namespace(z, knots)
    z = xp.asarray(z, xp.float64)
    knots = xp.asarray(knots, xp.float64)
    return xp.maximum(z[..., None] - knots, 0.0)


def spline_design(z: ArrayLike, knots: ArrayLike) -> Float[Array, "... s1"]:
    """``[1, L_rho_1(z), ..., L_rho_s(z)]``: the row that multiplies a gain's spline coefficients."""
    xp = _namespace(z, knots)
    z = xp.asarray(z, xp.float64)
    return xp.concatenate([xp.ones_like(z)[..., None], spline_basis(z, knots)], -1)


def node_matrix(knots: np.ndarray) -> np.ndarray:
    """``M`` with ``values_at_nodes = M @ spline_coefficients``; nodes are the knots and SoC 1.

    A gain ``c_0 + sum_j c_j L_rho_j(z)`` (coefficients ``c``, shape (s+1,)) takes
    the values ``M @ c`` at ``z = rho_1, ..., rho_s, 1``; ``M`` is (s+1, s+1), host-side numpy.
    """
    nodes = np.concatenate([knots, [1.0]])
    return np.concatenate([np.ones((nodes.size, 1)), np.maximum(nodes[:, None] - knots[None, :], 0.0)], axis=1)


def scheduling_input(current_a: ArrayLike, z: ArrayLike, knots: ArrayLike) -> Float[Array, "... m"]:
    """Augmented input ``mu = [u_c, p(z) u_c, u_d, p(z) u_d]`` (A and A x SoC), shape (..., 2(s+1)).

    numpy arrays in, a numpy array out (host); JAX arrays or tracers in, a JAX array out.
    """
    xp = _namespace(current_a, z, knots)
    i = xp.asarray(current_a, xp.float64)
    p = spline_basis(z, knots)
    u_c, u_d = xp.minimum(i, 0.0)[..., None], xp.maximum(i, 0.0)[..., None]
    return xp.concatenate([u_c, p * u_c, u_d, p * u_d], axis=-1)


def channel_names(knots: Sequence[float]) -> list[str]:
    """Names of the channels of :func:`scheduling_input` for ``knots``."""
    names = []
    for d in ("u_c", "u_d"):
        names += [d] + [f"L({k:g})*{d}" for k in knots]
    return names


def validate_knots(knots: ArrayLike) -> np.ndarray:
    """Knots as a strictly increasing float64 array inside (0, 1).

    Args:
        knots: SoC fractions of the spline knots.

    Returns:
        The knots as a 1-D float64 array.

    Raises:
        DataError: the knots are not numbers, not 1-D, not finite, not inside (0, 1) or not
            strictly increasing (the message says how to fix them; CLI exit 2).
    """
    try:
        k = np.atleast_1d(np.asarray(knots, np.float64))
    except (TypeError, ValueError):
        raise DataError(f"soc_knots {knots!r} must be numbers: SoC fractions inside (0, 1), e.g. [0.2, 0.5, 0.8].") from None
    if k.ndim != 1:
        raise DataError(f"soc_knots must be a 1-D sequence, got shape {k.shape}.")
    if not np.all(np.isfinite(k)) or np.any((k <= 0) | (k >= 1)):
        raise DataError(f"soc_knots {k.tolist()} must lie strictly inside (0, 1) (SoC as a fraction).")
    if np.any(np.diff(k) <= 0):
        raise DataError(f"soc_knots {k.tolist()} must be strictly increasing.")
    return k


class ExcitationReport(eqx.Module):
    """Result of :func:`check_excitation`.

    Attributes:
        rank: numerical rank of the scaled block-Hankel Gram.
        size: its dimension, ``block_rows * m``.
        condition_number: ratio of its largest to smallest eigenvalue.
        channel_rms: RMS of each input channel (before scaling).
        problems: human-readable reasons for a failure (empty when ok).
        notes: conditions short of a failure (an ill-conditioned Gram that the subspace step
            regularises), with the figures.
    """

    rank: int
    size: int
    condition_number: float
    channel_rms: np.ndarray
    problems: tuple[str, ...] = eqx.field(static=True)
    notes: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def ok(self) -> bool:
        return not self.problems


def hankel_gram(w: np.ndarray, block_rows: int) -> np.ndarray:
    """Gram ``H H^T`` of the block-Hankel matrix of ``w`` (N, m) with ``block_rows`` rows.

    ``H`` has block row ``p`` equal to ``w[p : p + j].T`` with
    ``j = N - block_rows + 1``; block (p, q) of the Gram is
    ``sum_t w[t+p] w[t+q]^T``.  Computed from the ``block_rows`` lagged
    products of ``w`` with edge corrections, never forming ``H``.
    """
    w = np.asarray(w, np.float64)
    n, m = w.shape
    k = int(block_rows)
    j = n - k + 1
    g = np.empty((k * m, k * m))
    for d in range(k):
        # block (p, p + d) = sum_{t=p}^{p+j-1} w[t] w[t+d]^T: the full lagged product less the
        # terms before p (head) and after p + j - 1 (tail); both are cumulative sums over the
        # first / last k samples, so no loop over p
        full = w[: n - d].T @ w[d:]
        npd = k - d  # block rows p = 0 .. k-d-1
        outer_head = w[: npd, :, None] * w[d : d + npd, None, :]
        head = np.concatenate([np.zeros((1, m, m)), np.cumsum(outer_head, axis=0)[:-1]])  # t < p
        lo = j  # the tail of row p runs t = p + j .. n - 1 - d
        outer_tail = w[lo : n - d, :, None] * w[lo + d : n, None, :]  # t = j .. n-1-d (k-1-d terms)
        rev = np.cumsum(outer_tail[::-1], axis=0)[::-1]  # rev[q] = sum_{t >= j + q}
        tail = np.concatenate([rev, np.zeros((1, m, m))])[:npd]  # row p starts at q = p
        blocks = full[None] - head - tail  # (npd, m, m)
        for p in range(npd):
            g[p * m : (p + 1) * m, (p + d) * m : (p + d + 1) * m] = blocks[p]
            g[(p + d) * m : (p + d + 1) * m, p * m : (p + 1) * m] = blocks[p].T
    return g


def _rank_and_condition(g: np.ndarray, max_condition: float) -> tuple[int, float]:
    """Numerical rank and condition number of the symmetric PSD ``g``.

    A Cholesky factorisation first (a third of an eigendecomposition's cost): when it
    succeeds with every pivot ``L_kk^2`` above ``lambda_max / max_condition`` (``lambda_max``
    by power iteration), ``g`` has full rank and its condition number is reported as
    ``lambda_max / min L_kk^2``, a lower bound of the true one (``lambda_min <= min
    L_kk^2``).  Otherwise the eigenvalues give both exactly.
    """
    v = np.ones(g.shape[0]) / np.sqrt(g.shape[0])
    for _ in range(30):
        w = g @ v
        v = w / max(np.linalg.norm(w), 1e-300)
    top = max(float(v @ g @ v), 1e-300)
    try:
        piv = np.diagonal(np.linalg.cholesky(g)) ** 2
    except np.linalg.LinAlgError:
        piv = None
    if piv is not None and piv.min() > top / max_condition:
        return int(g.shape[0]), float(top / piv.min())
    ev = np.linalg.eigvalsh(g)
    top = max(ev[-1], 1e-300)
    rank = int(np.count_nonzero(ev > top * 1e-12))
    return rank, (float(top / ev[0]) if ev[0] > 0 else float("inf"))


def _battery_hints(current_a: np.ndarray, z: np.ndarray, knots: np.ndarray) -> list[str]:
    """Reasons, in battery terms, why spline channels cannot be identified."""
    hints = []
    for name, mask in (("charging", current_a < 0), ("discharging", current_a > 0)):
        chan = "charge" if name == "charging" else "discharge"
        if not mask.any():
            hints.append(f"no {name} at all: the {chan} channels u_{chan[0]} and L(.)*u_{chan[0]} are zero")
            continue
        zmin, zmax = float(z[mask].min()), float(z[mask].max())
        above = knots[knots >= zmax]
        if above.size:
            hints.append(
                f"no {name} above SoC {above[0]:g} (the highest SoC with {name} is {zmax:.3f}): "
                f"the knot{'s' if above.size > 1 else ''} at {', '.join(f'{k:g}' for k in above)} "
                f"{'are' if above.size > 1 else 'is'} not excited in the {chan} channel"
            )
        below = knots[knots <= zmin]
        if below.size >= 2:  # L_a - L_b = (b - a) on every such sample: collinear with u
            hints.append(
                f"no {name} below SoC {zmin:.3f}: for every {name} sample the knots at "
                f"{', '.join(f'{k:g}' for k in below)} give splines that differ by a constant, so "
                f"they cannot be told apart from each other and the base {chan} channel"
            )
    return hints


def check_excitation(
    mu: ArrayLike,
    block_rows: int,
    *,
    names: Sequence[str] | None = None,
    current_a: ArrayLike | None = None,
    z: ArrayLike | None = None,
    knots: ArrayLike | None = None,
    max_condition: float = 1e10,
    raise_on_failure: bool = True,
) -> ExcitationReport:
    """Persistence-of-excitation check of ``mu`` (N, m) for ``block_rows`` block rows.

    Each channel is scaled to unit RMS; the Gram of the block-Hankel matrix
    with ``block_rows`` block rows must have full rank and a condition number
    below ``max_condition``.  On failure the error names the channels that are
    zero or nearly collinear (from the smallest eigenvector of the channel
    Gram) and, when ``current_a``, ``z`` and ``knots`` are given, says why in
    battery terms.  A Gram that is only ill-conditioned, while every channel varies over
    the horizon on its own and no two are collinear, is not a failure: the report's
    ``notes`` say so and the subspace step regularises it.  Reasons in battery terms (e.g. "no charging above SoC 0.8: the knot at 0.8 is not
    excited in the charge channel").  Raises :class:`ExcitationError` unless
    ``raise_on_failure=False``.
    """
    mu = np.asarray(mu, np.float64)
    if mu.ndim != 2:
        raise ValueError(f"mu must have shape (N, m), got {mu.shape}.")
    n, m = mu.shape
    names = list(names) if names is not None else (
        channel_names(np.asarray(knots)) if knots is not None and 2 * (len(np.atleast_1d(knots)) + 1) == m
        else [f"channel {c}" for c in range(m)]
    )
    if n < 2 * block_rows * m:
        raise ExcitationError(
            f"{n} samples are too few to check excitation of {m} channels with {block_rows} block rows "
            f"(need at least {2 * block_rows * m}); use more data or fewer block rows / knots."
        )
    rms = np.sqrt(np.mean(mu**2, axis=0))
    problems: list[str] = []
    notes: list[str] = []
    blamed: list[int] = []  # the channels named in the problems
    dead_idx = np.flatnonzero(rms <= 1e-12 * max(rms.max(), 1e-300))
    blamed += dead_idx.tolist()
    dead = [names[c] for c in dead_idx]
    if dead:
        problems.append(f"channel(s) {', '.join(dead)} are identically zero")
    scaled = mu / np.where(rms > 0, rms, 1.0)
    g = hankel_gram(scaled, block_rows) / (n - block_rows + 1)
    rank, cond = _rank_and_condition(g, max_condition)
    if not dead and (rank < g.shape[0] or cond > max_condition):
        cg = scaled.T @ scaled / n
        cev, cvec = np.linalg.eigh(cg)
        if cev[0] * max_condition < cev[-1]:
            v = cvec[:, 0]
            idx = [int(c) for c in np.argsort(-np.abs(v)) if abs(v[c]) > 0.2 * np.abs(v).max()]
            blamed += idx
            involved = [names[c] for c in idx]
            problems.append(
                "channels " + ", ".join(involved) + f" are nearly collinear (channel Gram condition "
                f"{cev[-1] / max(cev[0], 1e-300):.3g})"
            )
        else:
            # each channel on its own must vary over the horizon; a joint Gram that is only
            # ill-conditioned (piecewise-constant current, slowly changing spline channels) is
            # regularised by the subspace step instead of refused
            need = min(block_rows, MIN_CHANNEL_LAGS)
            flat = []
            for c in range(m):
                gc = hankel_gram(scaled[:, c : c + 1], block_rows)
                evc = np.linalg.eigvalsh(gc)
                if int(np.count_nonzero(evc > max(evc[-1], 1e-300) * 1e-10)) < need:
                    flat.append(names[c])
                    blamed.append(c)
            if flat:
                problems.append(
                    f"the input varies too little in time for {block_rows} block rows: channel(s) "
                    f"{', '.join(flat)} stay nearly constant over {block_rows} samples (block-Hankel "
                    f"Gram rank {rank} of {g.shape[0]}, condition {cond:.3g}); use a richer current "
                    "profile (steps of varying length and amplitude) or fewer block rows"
                )
            else:
                notes.append(
                    f"the block-Hankel Gram of the scheduling input is ill-conditioned (rank {rank} of "
                    f"{g.shape[0]}, condition {cond:.3g}, limit {max_condition:.0e}) although every channel "
                    "varies in time and no two are collinear: the subspace step regularises it"
                )
    if problems and current_a is not None and z is not None and knots is not None:
        problems += _battery_hints(np.asarray(current_a), np.asarray(z), np.atleast_1d(np.asarray(knots)))
    report = ExcitationReport(rank, int(g.shape[0]), cond, rms, tuple(problems), tuple(notes))
    if problems and raise_on_failure:
        raise ExcitationError(
            "input is not persistently exciting: " + "; ".join(problems) + ". Move or remove the knots "
            "named, add charge/discharge steps in the SoC ranges named, or reduce block_rows.",
            knots=_channel_knots(blamed, knots, m),
        )
    return report


def _channel_knots(channels: Sequence[int], knots: ArrayLike | None, m: int) -> tuple[float, ...]:
    """The knots of the spline channels among ``channels`` (indices into :func:`scheduling_input`'s
    ``2 (s + 1)`` channels: per direction the base channel, then one per knot), in order."""
    if knots is None:
        return ()
    k = np.atleast_1d(np.asarray(knots, np.float64))
    if 2 * (k.size + 1) != m:
        return ()
    return tuple(sorted({float(k[c % (k.size + 1) - 1]) for c in channels if c % (k.size + 1)}))
