"""Physical standard-form fit: bounded time constants, positive resistances at every SoC node.

Subspace identification gives ``A`` and ``C`` with no physics in them: on
electrochemical or real data the slowest mode often comes out at or above 1
(slow diffusion, OCV-table error and SoC drift look like an integrator), and
the least-squares ``B`` and ``D`` may make a resistance negative at some SoC
node, which breaks interpolation over temperature and can make simulation
diverge.  This module takes the real eigenvalues of ``A`` and

1. bounds them to time constants in ``[tau_min_s, tau_max_s]``
   (:func:`bound_eigenvalues`): a near-integrating mode becomes a *bounded
   slow branch* whose time constant the data can still see;
2. refits the input gains and feed-through in the RC standard form
   (``A = diag(lambda)``, ``C = -1``) by least squares on the open-loop
   simulation, with each test's initial state free, and with every branch
   resistance ``R_k(z, dir) = b_k / (1 - lambda_k)`` and the series
   resistance ``R0(z, dir) = -D`` at every SoC node kept at or above a small
   floor (:func:`fit_standard_form`; a non-negative least squares on the
   normal equations).

Both steps report what they moved, so nothing is clipped silently.  SoC
nodes are the spline knots and SoC 1 (:func:`lpvjax.scheduling.node_matrix`); a
gain is piecewise linear between them, so positive node values make it
positive at every SoC.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._recurrence import linear_recurrence
from .scheduling import node_matrix

#: Node values are kept at or above this fraction of the median |value| of their gain.
FLOOR_FRACTION = 1e-2
#: Weight of the SoC-smoothness penalty, relative to a gain's mean node information.
SMOOTH = 1e-3


@dataclass(frozen=True)
class StandardFit:
    """Result of :func:`fit_standard_form`.

    Attributes:
        B: input gains in standard form, shape (n, 2(s+1)) (spline coefficients per direction).
        D: feed-through, shape (1, 2(s+1)).
        x0: initial branch voltages of each test (V), shape (n_tests, n).
        moved: one line per node value that the positivity bound held (name, node, value).
        sse: sum of squared residuals (V^2) over all tests.
    """

    B: np.ndarray
    D: np.ndarray
    x0: np.ndarray
    moved: tuple[str, ...]
    sse: float


def bound_eigenvalues(
    lam: np.ndarray, dt_s: float, tau_min_s: float, tau_max_s: float
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Real eigenvalues ``lam`` moved into ``[exp(-dt/tau_min), exp(-dt/tau_max)]``; lines saying what moved."""
    lo, hi = np.exp(-dt_s / tau_min_s), np.exp(-dt_s / tau_max_s)
    new = np.clip(np.asarray(lam, np.float64), lo, hi)
    notes = []
    for a, b in zip(lam, new):
        if a != b:
            tau = (-dt_s / np.log(a)) if 0 < a < 1 else np.inf
            what = (f"time constant {tau:.4g} s" if np.isfinite(tau)
                    else ("an integrator or unstable mode" if a >= 1 else "a non-positive eigenvalue"))
            notes.append(
                f"eigenvalue {a:.6g} ({what}) bounded to {b:.6g} (time constant "
                f"{-dt_s / np.log(b):.4g} s, the bound {tau_max_s if b == hi else tau_min_s:.4g} s)"
            )
    return new, tuple(notes)


def nnls_gram(S: np.ndarray, r: np.ndarray, max_iter: int | None = None, start: np.ndarray | None = None) -> np.ndarray:
    """Minimise ``0.5 w^T S w - r^T w`` subject to ``w >= 0`` (Lawson-Hanson active set).

    ``S`` symmetric positive (semi)definite (p, p), ``r`` (p,); the normal
    equations of a least-squares problem.  Exact at convergence (the KKT
    conditions hold to rounding).  Started from the unconstrained minimiser's positive
    variables (a few bounds active, as in the standard-form fits: a few solves, not ``p``);
    ``start``, a boolean mask of them, saves that solve for a caller that has it.
    """
    p = r.size
    w = np.zeros(p)
    tol = 1e-12 * max(float(np.abs(r).max()), 1e-300)

    def solve(mask):
        z = np.zeros(p)
        idx = np.flatnonzero(mask)
        z[idx] = np.linalg.lstsq(S[np.ix_(idx, idx)], r[idx], rcond=1e-13)[0]
        return z

    # warm start: the passive set of the unconstrained minimiser, less every variable that is not
    # positive on it (re-solved after each drop), a feasible point optimal on its passive set
    # from which the loop below goes on; usually the solution itself, one or two solves instead
    # of one per positive variable.  The KKT test below still ends the loop, so the minimiser
    # is the same as from a cold start
    passive = (solve(np.ones(p, bool)) > 0) if start is None else np.array(start, bool)
    while passive.any():
        z = solve(passive)
        if np.all(z[passive] > 0):
            w = z
            break
        passive &= z > 0
    for _ in range(max_iter or 3 * p):
        grad = r - S @ w
        cand = ~passive & (grad > tol)
        if not cand.any():
            break
        passive[int(np.argmax(np.where(cand, grad, -np.inf)))] = True
        for _ in range(3 * p):
            z = solve(passive)
            neg = passive & (z <= 0)
            if not neg.any():
                w = z
                break
            alpha = float(np.min(w[neg] / (w[neg] - z[neg])))
            w = w + alpha * (z - w)
            passive &= w > 1e-15 * max(float(np.abs(w).max()), 1e-300)
            w[~passive] = 0.0
    return np.maximum(w, 0.0)


def _node_inverse(knots: np.ndarray) -> np.ndarray:
    """``M^-1`` of :func:`~lpvjax.scheduling.node_matrix`: spline coefficients = ``M^-1 @`` node values."""
    return np.linalg.inv(node_matrix(knots))


def branch_filter(mu: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Every input channel filtered by every branch, ``f_k[t] = sum_{j<t} lam_k^(t-1-j) mu[j]``: (n, m, N)."""
    mu = np.asarray(mu, np.float64)
    lam = np.asarray(lam, np.float64)
    return linear_recurrence(lam[:, None, None], mu.T[None], 0.0)[..., :-1]  # one pole per branch


def fit_standard_form(
    data: Sequence[tuple[np.ndarray, np.ndarray]],
    lam: np.ndarray,
    knots: np.ndarray,
    *,
    feedthrough: Sequence[np.ndarray] | None = None,
    filters: Sequence[np.ndarray] | None = None,
    normals: Sequence[BranchNormals] | None = None,
    floor_fraction: float | None = FLOOR_FRACTION,
    smooth: float | None = SMOOTH,
    node_names: Sequence[str] | None = None,
) -> StandardFit:
    """``B``, ``D``, ``x0`` of ``x+ = diag(lam) x + B mu``, ``y = -sum(x) + D mu`` with positive resistances.

    ``data`` is one ``(mu (N, 2(s+1)), y (N,))`` pair per test (scheduling
    input and over-voltage in V).  ``feedthrough``, one per test, is the scheduling input
    of the feed-through alone (default each test's ``mu``; the series resistance then
    multiplies an effective current, e.g. :func:`lpvjax.kinetics.effective_current`);
    ``filters``, one per test, are ``branch_filter(mu, lam)`` computed once by a caller that
    refits the same tests many times; ``normals``, one per test, go further
    (:func:`branch_normals`: every normal-equation block that does not involve the
    feed-through, for a caller that changes only ``feedthrough``).  Minimises the open-loop squared error of
    all tests (one free initial state each) subject to ``R_k(node) =
    b_k(node) / (1 - lam_k) >= floor`` and ``R0(node) = -D(node) >= floor``
    at every SoC node and direction, with ``floor = floor_fraction`` times the
    median |node value| of that gain in the unconstrained fit (``None``: no bound, the plain
    least squares).  ``smooth`` weighs a penalty on the differences between neighbouring
    SoC nodes of each gain, relative to the mean information (Gram diagonal) of that
    gain's nodes: a well-excited node hardly feels it, a node the data barely see
    (few samples near it, e.g. charging at low SoC) follows its neighbours (``None`` or
    0: no penalty).
    """
    lam = np.asarray(lam, np.float64)
    S, r, yy, schur = eliminate_initial_states(
        (normals[e] if normals is not None else branch_normals(mu, y, lam, None if filters is None else filters[e]))
        .with_feedthrough(mu if feedthrough is None else feedthrough[e], y)
        for e, (mu, y) in enumerate(data))
    return standard_form_from_gram(S, r, yy, schur, lam, knots, floor_fraction=floor_fraction, smooth=smooth,
                                   node_names=node_names)


def eliminate_initial_states(blocks) -> tuple[np.ndarray, np.ndarray, float, list]:
    """``(S, r, yy, schur)``: the tests' normal equations summed with each test's free initial state
    eliminated (Schur complement), from per-test blocks ``(G_pp, h_p, G_px, G_xx^+, h_x, y_rest)``
    (:meth:`BranchNormals.with_feedthrough`); ``schur`` keeps per test ``(G_px, G_xx^+, h_x)``, from
    which :func:`standard_form_from_gram` recovers its initial state."""
    S, r, yy, schur = 0.0, 0.0, 0.0, []
    for g_pp, h_p, g_px, gi, h_x, y_rest in blocks:
        S = S + g_pp - g_px @ gi @ g_px.T
        r = r + h_p - g_px @ (gi @ h_x)
        yy += y_rest
        schur.append((g_px, gi, h_x))
    return S, r, yy, schur


def _node_transform(knots: np.ndarray, n: int) -> np.ndarray:
    """Node values of every (gain, direction) -> spline coefficients, for ``n`` branches and R0."""
    return np.kron(np.eye(2 * (n + 1)), _node_inverse(knots))


@dataclass(frozen=True)
class BranchNormals:
    """One test's normal-equation blocks of the branch regressors and its initial state
    (:func:`branch_normals`): what every refit with another feed-through input reuses."""

    phi_b: np.ndarray  # (N, n m): column (k, j) = -filter_lam_k(mu_j)
    xcol: np.ndarray  # (N, n): the initial state's response
    g_bb: np.ndarray
    h_b: np.ndarray
    g_bx: np.ndarray
    gi: np.ndarray
    h_x: np.ndarray
    y_rest: float

    def with_feedthrough(self, mu_d: np.ndarray, y: np.ndarray):
        """``(G_pp, h_p, G_px, G_xx^+, h_x, y.y - h_x G_xx^+ h_x)`` of the regressors ``[phi_b, mu_d]``
        (column (k, j) = -filter_lam_k(mu_j), then the feed-through columns ``mu_d``)."""
        g_bd = self.phi_b.T @ mu_d
        g_pp = np.block([[self.g_bb, g_bd], [g_bd.T, mu_d.T @ mu_d]])
        h_p = np.concatenate([self.h_b, mu_d.T @ y])
        g_px = np.concatenate([self.g_bx, mu_d.T @ self.xcol], axis=0)
        return g_pp, h_p, g_px, self.gi, self.h_x, self.y_rest


def branch_normals(mu: np.ndarray, y: np.ndarray, lam: np.ndarray, filt: np.ndarray | None = None) -> BranchNormals:
    """The feed-through-free blocks of one test's normal equations (``filt``: its
    ``branch_filter(mu, lam)``, computed here when ``None``)."""
    lam = np.asarray(lam, np.float64)
    filt = branch_filter(mu, lam) if filt is None else filt
    phi_b = -filt.reshape(-1, y.size).T
    xcol = -(lam[None, :] ** np.arange(y.size)[:, None])
    gi = np.linalg.pinv(xcol.T @ xcol, rcond=1e-13, hermitian=True)
    h_x = xcol.T @ y
    return BranchNormals(phi_b, xcol, phi_b.T @ phi_b, phi_b.T @ y, phi_b.T @ xcol, gi, h_x,
                         float(y @ y - h_x @ gi @ h_x))


def standard_form_from_gram(
    S: np.ndarray, r: np.ndarray, yy: float, schur: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    lam: np.ndarray, knots: np.ndarray, *, floor_fraction: float | None = FLOOR_FRACTION,
    smooth: float | None = SMOOTH, node_names: Sequence[str] | None = None,
) -> StandardFit:
    """:func:`fit_standard_form` from its normal equations in the spline basis.

    ``S`` (p, p) and ``r`` (p,) are the regressors' Gram and right-hand side with every
    test's initial state eliminated (Schur complement), ``yy`` the matching ``y.y``, and
    ``schur`` per test ``(G_px, G_xx^+, h_x)`` to recover its initial state; ``p = (n + 1) m``
    in the column order of :func:`fit_standard_form`.  A caller that fits one data set on many
    knot sets (:mod:`lpvjax.knot_search`) forms these once for every channel it may use and
    takes principal submatrices.
    """
    lam = np.asarray(lam, np.float64)
    n, s1 = lam.size, knots.size + 1
    m = 2 * s1
    tmat = _node_transform(knots, n)
    S, r = tmat.T @ S @ tmat, tmat.T @ r  # node-value basis
    # sign so that every bounded variable is a resistance-like positive quantity
    sign = np.concatenate([np.repeat(1.0 / (1.0 - lam), m), -np.ones(m)])
    # node value v = w / sign: b = R (1 - lam) for branches, D = -R0; w are resistances (ohm)
    Sw = S / np.outer(sign, sign)
    rw = r / sign
    # smoothness across SoC nodes: a node the data barely see follows its neighbours instead
    # of taking an arbitrary value (it would be extrapolated, e.g. below the lowest knot)
    if smooth is not None and smooth > 0 and s1 > 1:
        d1 = np.diff(np.eye(s1), axis=0)
        info = np.diag(Sw).reshape(2 * (n + 1), s1).mean(axis=1)  # per (gain, direction)
        Sw = Sw + np.kron(np.diag(smooth * info), d1.T @ d1)
    sc = np.sqrt(np.maximum(np.diag(Sw), 1e-300))
    w_free = np.linalg.lstsq(Sw / np.outer(sc, sc), rw / sc, rcond=1e-13)[0] / sc
    groups = w_free.reshape(n + 1, 2, s1)
    floor = (-np.inf if floor_fraction is None else floor_fraction) * np.median(np.abs(groups), axis=-1, keepdims=True) * np.ones_like(groups)
    floor = (floor if floor_fraction is None else np.maximum(floor, 1e-12)).ravel()
    if np.all(w_free >= floor):
        w = w_free
        moved: tuple[str, ...] = ()
    else:
        # w = floor + u, u >= 0
        # the shifted problem's unconstrained minimiser is w_free - floor: its positive variables start the NNLS
        u = nnls_gram(Sw / np.outer(sc, sc), (rw - Sw @ floor) / sc, start=w_free > floor) / sc
        w = floor + u
        names = node_names or [f"{x:g}" for x in np.concatenate([knots, [1.0]])]
        lines = []
        for idx in np.flatnonzero(w_free < floor):
            g, d, j = np.unravel_index(idx, (n + 1, 2, s1))
            what = "R0" if g == n else f"R_{g + 1}"
            lines.append(
                f"{what} ({'charge' if d == 0 else 'discharge'}) at SoC node {names[j]}: unconstrained "
                f"{w_free[idx]:.4g} ohm, kept at {w[idx]:.3g} ohm (>= {floor[idx]:.3g})"
            )
        moved = tuple(lines)
    v = w / sign
    sse = float(yy - 2 * r @ v + v @ S @ v)
    coef = tmat @ v
    B = coef[: n * m].reshape(n, m)
    D = coef[n * m :].reshape(1, m)
    # initial states of each test for the chosen gains: x0 = G_xx^+ (h_x - G_px^T coef)
    x0s = [gi @ (h_x - g_px.T @ coef) for g_px, gi, h_x in schur]
    return StandardFit(B, D, np.stack(x0s) if x0s else np.zeros((0, n)), moved, sse)
