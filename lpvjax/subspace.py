"""Jitted LTI subspace identification (N4SID / PO-MOESP) from the Gram of the block-Hankel data.

Identifies ``x[k+1] = A x[k] + B u[k] + w[k]``, ``y[k] = C x[k] + D u[k] + v[k]`` from one or
several input/output records (pipeline step 4 of ``DESIGN.md``).  Units: ``A`` is
dimensionless (per sample), ``B`` is state units per input unit, ``C`` output units per state
unit, ``D`` output units per input unit; the state basis is whatever the SVD gives (bring it to
the toolkit's standard form with ``lpvjax.standard_form``).

Algorithm
---------
1. Every channel is divided by its RMS over all experiments (no mean removal: the model has no
   offset).  The Gram ``H H^T`` of the stacked block-Hankel matrix
   ``H = [U_{0|2i-1}; Y_{0|2i-1}]`` (``2i`` block rows, ``i = block_rows``) is accumulated from
   lagged products of the data (see :mod:`lpvjax._gram`), never forming ``H``; the Grams of
   several experiments are added (like SLICOT IB01AD with sequential data batches).
2. ``L`` = Cholesky factor of ``H H^T / j`` (``j`` = total number of Hankel columns), rows
   ordered ``[U_f; U_p; Y_p; Y_f]``; this is the ``L`` of the LQ factorisation ``H / sqrt(j) =
   L Q``.  If the Cholesky factorisation fails (Gram not numerically positive definite, e.g.
   noise-free data), ``L`` comes from a chunked QR of the Hankel matrix instead (built chunk by
   chunk, never whole) and a :class:`SubspaceWarning` says so.
3. ``O = L32`` (projected onto the row space of ``L22`` when that is rank deficient) equals the
   weighted oblique projection ``O_i Pi_{U_f^perp}`` of Van Overschee & De Moor (1996); its
   singular values choose the order (on the host) and ``Gamma_i = U_1 S_1^(1/2)`` is the
   extended observability matrix.
4. ``A, C``: ``method="moesp"`` (PO-MOESP, Verhaegen 1994): shift invariance of ``Gamma_i``.
   ``method="n4sid"`` (robust combined algorithm of Van Overschee & De Moor 1996, Fig. 4.8,
   step 4): least squares ``[Gamma_{i-1}^+ Z_{i+1}; Y_{i|i}] = [A; C] Gamma_i^+ Z_i + K U_f``.
   With this weighting (``W_2 = Pi_{U_f^perp}``) the two give the same ``A`` and ``C`` up to
   rounding (measured ~1e-15 on random MIMO data; SLICOT IB01BD with METH='N' and 'M' agree in
   the same way), so the choice documents the algorithm rather than changing the model.
5. ``B, D`` and one ``x0`` per experiment for *both* methods: linear least squares on the open-
   loop simulation regressors (the output is linear in ``(vec B, vec D, x0)`` once ``A, C`` are
   fixed), accumulated as normal equations in chunks; this makes the model good in open-loop
   simulation.  (This replaces VODM's step 5 and SLICOT IB01BD's ``B, D`` step.)

All sizes (block rows, channel counts, order, chunk lengths) are static under ``jit``; data are
fed in fixed-size segments of fixed-size chunks whose lengths never depend on the number of
samples (the last segment is zero padded; the count of valid samples is a traced value), so the
kernels compile once per ``(m, l, block_rows, order)`` and experiments of other lengths reuse
them (a campaign of records of different lengths compiles only for the first).
"""

from __future__ import annotations

import math
import warnings
from functools import partial
from typing import Literal, Sequence, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float

from . import _gram
from ._lapack_threads import single_thread_lapack
from .errors import SubspaceError as SubspaceError
from .errors import SubspaceWarning as SubspaceWarning
from .errors import UnstableModelError as UnstableModelError
from . import _x64 as _x64  # noqa: F401

__all__ = [
    "SubspaceError",
    "UnstableModelError",
    "SubspaceWarning",
    "SubspaceResult",
    "identify",
    "choose_order",
    "block_hankel_gram",
]

ArrayLike2D = Union[np.ndarray, jax.Array]
Data = Union[ArrayLike2D, Sequence[ArrayLike2D]]

#: Largest accepted condition number of the (scaled) input part of the Gram matrix.
PE_COND_LIMIT = 1e12
#: Ridge (relative to the largest eigenvalue) added to the input rows of a Gram that is not
#: persistently exciting of order ``2 i`` although no two inputs are collinear at lag 0.
PE_RIDGE = 1e-10
#: Relative singular-value cutoff for the row space of ``L22`` (QR fallback path).
_RCOND_WP = 1e-10


class SubspaceResult(eqx.Module):
    """Identified LTI model ``x[k+1] = A x[k] + B u[k]``, ``y[k] = C x[k] + D u[k]``.

    ``x0[e]`` is the initial state of experiment ``e`` (in the basis of ``A, B, C``).
    ``singular_values`` are those of the weighted projection (``block_rows * l`` of them, in
    scaled units, descending) used to choose ``order``.
    """

    A: Float[Array, "n n"]
    B: Float[Array, "n m"]
    C: Float[Array, "l n"]
    D: Float[Array, "l m"]
    x0: Float[Array, "n_exp n"]
    singular_values: Float[Array, " sv"]
    order: int = eqx.field(static=True)
    block_rows: int = eqx.field(static=True)
    method: str = eqx.field(static=True)


# --------------------------------------------------------------------------------------------
# orderings
# --------------------------------------------------------------------------------------------


def _perm_core(i: int, m: int, l: int) -> np.ndarray:
    """Interleaved index ``p*d + a`` -> rows ``[U_f; U_p; Y_p; Y_f]``."""
    d = m + l
    uf = [p * d + a for p in range(i, 2 * i) for a in range(m)]
    up = [p * d + a for p in range(i) for a in range(m)]
    yp = [p * d + m + r for p in range(i) for r in range(l)]
    yf = [p * d + m + r for p in range(i, 2 * i) for r in range(l)]
    return np.array(uf + up + yp + yf, dtype=np.int64)


def _perm_slicot(b: int, m: int, l: int) -> np.ndarray:
    """Interleaved index -> rows ``[u_0..u_{b-1}; y_0..y_{b-1}]`` (SLICOT / VODM order)."""
    d = m + l
    return np.array(
        [p * d + a for p in range(b) for a in range(m)]
        + [p * d + m + r for p in range(b) for r in range(l)],
        dtype=np.int64,
    )


def _to_core_order(x, axis: int, *, b: int, m: int, l: int):
    """``jnp.take(x, _perm_core(b // 2, m, l), axis)`` by four slices and one concatenation.

    The interleaved axis is ``(b, m + l)`` (time lag major); ``U_f``, ``U_p``, ``Y_p``,
    ``Y_f`` are contiguous slices of it, so the reordering is copies, not an XLA gather (on
    the CPU a gather of a ``1520 x 1520`` Gram costs more than the copies by about 3x).
    """
    i = b // 2
    shape = x.shape
    x = x.reshape(shape[:axis] + (b, m + l) + shape[axis + 1:])

    def part(lags: slice, chans: slice):
        idx = [slice(None)] * x.ndim
        idx[axis], idx[axis + 1] = lags, chans
        return x[tuple(idx)].reshape(shape[:axis] + (-1,) + shape[axis + 1:])

    future, past, inputs, outputs = slice(i, b), slice(0, i), slice(0, m), slice(m, m + l)
    return jnp.concatenate([part(future, inputs), part(past, inputs), part(past, outputs),
                            part(future, outputs)], axis=axis)


# --------------------------------------------------------------------------------------------
# jitted stages
# --------------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("b", "m", "l"))
def _factor(g, sumsq, n_total, j_total, *, b: int, m: int, l: int):
    """Scale the summed Gram by channel RMS, divide by ``j``, reorder, factor.

    Returns ``(gp, lfac, pe, rms)``: the scaled Gram in ``[U_f; U_p; Y_p; Y_f]`` order, its
    Cholesky factor (NaN if not positive definite), ``pe = (lambda bound, min pivot, gp finite)``:
    the first two of the input part ``G_UU`` (Gershgorin's upper bound of ``lambda_max``, the
    largest absolute row sum; smallest Cholesky pivot ``L_kk^2`` of the leading ``G_UU`` block,
    an upper bound of ``lambda_min``), the last 1.0
    where every entry of ``gp`` is finite (the host reads ``gp`` only when something is
    wrong), and the channel RMS values (data units).

    Only one LAPACK call per jitted program: jaxlib's CPU LAPACK is OpenBLAS, and two
    independent LAPACK calls that XLA runs concurrently contend badly for OpenBLAS threads.
    """
    i = b // 2
    rms = jnp.sqrt(sumsq / n_total)
    safe = jnp.where(rms > 0, rms, 1.0)
    sc = jnp.tile(safe, b)
    gs = g / jnp.outer(sc, sc) / j_total
    gp = _to_core_order(_to_core_order(gs, 0, b=b, m=m, l=l), 1, b=b, m=m, l=l)
    gp = 0.5 * (gp + gp.T)
    mu = 2 * m * i
    # Gershgorin's bound of lambda_max(G_UU) (the largest absolute row sum): one pass over the
    # block, where power iteration took ten.  It only gates a 1e10-1e12 condition test, and on
    # the demo, Plett and DFN campaigns it lies within 1.1-1.3x of lambda_max.
    lam_max = jnp.max(jnp.sum(jnp.abs(gp[:mu, :mu]), axis=1))
    lfac = lax.linalg.cholesky(gp, symmetrize_input=False)  # gp is symmetric already
    min_pivot = jnp.min(jnp.diagonal(lfac)[:mu] ** 2)
    return gp, lfac, jnp.stack([lam_max, min_pivot, jnp.isfinite(gp).all().astype(gp.dtype)]), rms


@partial(jax.jit, static_argnames=("i", "m", "l", "project"))
def _project_svd(lfac, *, i: int, m: int, l: int, project: bool):
    """Singular values and left singular vectors of ``O = L32`` (``O_i Pi_{U_f^perp}``)."""
    w0, w1 = m * i, (2 * m + l) * i
    l32 = lfac[w1:, w0:w1]
    if project:
        l22 = lfac[w0:w1, w0:w1]
        _, s22, vt22 = jnp.linalg.svd(l22)
        keep = s22 > _RCOND_WP * s22[0]
        vk = jnp.where(keep[:, None], vt22, 0.0)
        l32 = (l32 @ vk.T) @ vk
    u, s, _ = jnp.linalg.svd(l32, full_matrices=False)
    return s, u


@partial(jax.jit, static_argnames=("n", "i", "m", "l", "method", "triangular_uf"))
def _ac(lfac, u, s, *, n: int, i: int, m: int, l: int, method: str, triangular_uf: bool = True):
    """``A`` and ``C`` (scaled output units) from the observability matrix / the R factor.

    N4SID regresses ``[X_{i+1}; Y_i]`` on ``[X_i; U_f]`` over the columns of the factor.  The
    ``U_f`` rows of a Cholesky factor are ``[L11, 0]`` with ``L11`` nonsingular, so for any
    ``A, C`` the ``U_f`` coefficients zero the residual on the first ``m i`` columns and the
    least-squares ``A, C`` are those of the other columns alone (``triangular_uf``): an
    ``n``-regressor problem instead of ``n + m i``.  The QR fallback's factor may have a
    singular ``L11`` and takes the full problem.
    """
    gam = u[:, :n] * jnp.sqrt(s[:n])
    if method == "moesp":
        a = jnp.linalg.lstsq(gam[:-l], gam[l:])[0]
        c = gam[:l]
        return a, c
    mi = m * i
    yf = (2 * m + l) * i
    kk = yf + l
    gam_inv = (u[:, :n] / jnp.sqrt(s[:n])).T  # exact pseudo-inverse (orthonormal U_1)
    gamm_inv = jnp.linalg.pinv(gam[:-l])
    c0 = mi if triangular_uf else 0  # the first column of the regression
    z_i = lfac[yf:, c0:kk].at[:, yf - c0:].set(0.0)  # Y_f / [W_p; U_f]
    x_i = gam_inv @ z_i
    # X_i on the columns past U_f's triangle, or [X_i; U_f] on all
    rhs = x_i if triangular_uf else jnp.concatenate([x_i, lfac[:mi, :kk]], axis=0)
    # serialise the two LAPACK calls (see _factor)
    gamm_inv, rhs = lax.optimization_barrier((gamm_inv, rhs))
    lhs = jnp.concatenate([gamm_inv @ lfac[yf + l:, c0:kk], lfac[yf:yf + l, c0:kk]], axis=0)
    sol = jnp.linalg.lstsq(rhs.T, lhs.T)[0].T
    return sol[:n, :n], sol[n:, :n]


# --------------------------------------------------------------------------------------------
# host-side helpers: validation
# --------------------------------------------------------------------------------------------


def _as_2d(x, what: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SubspaceError(f"{what} could not be converted to a float64 array: {exc}") from None
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise SubspaceError(
            f"{what} must be 2-D (samples, channels) or 1-D (samples,); got shape {a.shape}"
        )
    return np.ascontiguousarray(a)


def _as_experiments(inputs: Data, outputs: Data) -> tuple[list[np.ndarray], list[np.ndarray]]:
    seq_in = isinstance(inputs, (list, tuple))
    seq_out = isinstance(outputs, (list, tuple))
    if seq_in != seq_out:
        raise SubspaceError(
            "inputs and outputs must both be arrays (one experiment) or both be lists of arrays "
            f"(one per experiment); got {type(inputs).__name__} and {type(outputs).__name__}"
        )
    if not seq_in:
        inputs, outputs = [inputs], [outputs]
    if len(inputs) != len(outputs):
        raise SubspaceError(
            f"got {len(inputs)} input arrays but {len(outputs)} output arrays: pass one "
            "inputs array and one outputs array per experiment"
        )
    if len(inputs) == 0:
        raise SubspaceError("no experiments given: inputs and outputs are empty lists")
    us, ys = [], []
    for e, (u, y) in enumerate(zip(inputs, outputs)):
        tag = f"[{e}]" if seq_in else ""
        u = _as_2d(u, f"inputs{tag}")
        y = _as_2d(y, f"outputs{tag}")
        if u.shape[0] != y.shape[0]:
            raise SubspaceError(
                f"inputs{tag} has {u.shape[0]} samples but outputs{tag} has {y.shape[0]}: "
                "inputs and outputs of an experiment must have the same length (rows = samples;"
                " transpose if you passed (channels, samples))"
            )
        if u.shape[1] == 0:
            raise SubspaceError(f"inputs{tag} has no columns: at least one input is needed")
        if y.shape[1] == 0:
            raise SubspaceError(f"outputs{tag} has no columns: at least one output is needed")
        if us and u.shape[1] != us[0].shape[1]:
            raise SubspaceError(
                f"inputs{tag} has {u.shape[1]} columns but inputs[0] has {us[0].shape[1]}: all "
                "experiments must have the same input channels"
            )
        if ys and y.shape[1] != ys[0].shape[1]:
            raise SubspaceError(
                f"outputs{tag} has {y.shape[1]} columns but outputs[0] has {ys[0].shape[1]}: all "
                "experiments must have the same output channels"
            )
        us.append(u)
        ys.append(y)
    return us, ys


def _check_block_rows(block_rows) -> int:
    if isinstance(block_rows, bool) or not isinstance(block_rows, (int, np.integer)):
        raise SubspaceError(f"block_rows must be an integer >= 2, got {block_rows!r}")
    if block_rows < 2:
        raise SubspaceError(
            f"block_rows={block_rows} is too small: block_rows must be >= 2 (and larger than the "
            "expected order for one output); 10 is a good start"
        )
    return int(block_rows)


def _check_method(method) -> str:
    mth = str(method).lower()
    if mth not in ("n4sid", "moesp"):
        raise SubspaceError(f"method={method!r} is not known: use method='n4sid' or 'moesp'")
    return mth


def _max_order(i: int, l: int) -> int:
    return (i - 1) * l


def _check_order(order, i: int, l: int) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        raise SubspaceError(f"order must be a positive integer or None, got {order!r}")
    if order < 1:
        raise SubspaceError(f"order={order} is invalid: order must be >= 1 (or None to choose)")
    nmax = _max_order(i, l)
    if order > nmax:
        need = -(-order // l) + 1
        raise SubspaceError(
            f"order={order} is too large for block_rows={i} with l={l} output(s): shift "
            f"invariance needs order <= (block_rows - 1) * l = {nmax}; increase block_rows to at "
            f"least {need} or lower order"
        )
    return int(order)


def _columns(lengths: Sequence[int], i: int) -> int:
    return sum(max(n_e - 2 * i + 1, 0) for n_e in lengths)


def _check_samples(us: list[np.ndarray], i: int, m: int, l: int) -> None:
    lengths = [u.shape[0] for u in us]
    rows = 2 * i * (m + l)
    multi = len(us) > 1
    for e, n_e in enumerate(lengths):
        if n_e < 2 * i:
            tag = f"experiment {e} has" if multi else "the data have"
            raise SubspaceError(
                f"{tag} only {n_e} samples, fewer than 2 * block_rows = {2 * i}: use fewer "
                "block rows or drop/merge that experiment"
            )
    cols = _columns(lengths, i)
    if cols < rows:
        best = None
        for ii in range(i - 1, 1, -1):
            if _columns(lengths, ii) >= 2 * ii * (m + l) and all(n >= 2 * ii for n in lengths):
                best = ii
                break
        nmin = 2 * i * (m + l + 1) - 1
        hint = (
            f"use block_rows <= {best}" if best is not None else "no block_rows >= 2 fits either"
        )
        raise SubspaceError(
            f"too few samples for block_rows={i} with m={m} inputs and l={l} outputs: the "
            f"block-Hankel matrix has 2 * block_rows * (m + l) = {rows} rows and needs at least "
            f"as many columns, i.e. N >= 2 * block_rows * (m + l + 1) - 1 = {nmin} samples for "
            f"one experiment (got {sum(lengths)} samples giving {cols} columns over "
            f"{len(us)} experiment(s)); {hint}, or supply more data"
        )


def _locate_nonfinite(us, ys, seq: bool) -> str | None:
    for e, (u, y) in enumerate(zip(us, ys)):
        for name, a in (("inputs", u), ("outputs", y)):
            bad = ~np.isfinite(a)
            if bad.any():
                row = int(np.nonzero(bad.any(axis=1))[0][0])
                col = int(np.nonzero(bad[row])[0][0])
                where = f"{name}[{e}] (experiment {e})" if seq else name
                return (
                    f"{where} column {col} has a non-finite value ({a[row, col]}) at sample "
                    f"{row} (first occurrence; {int(bad.sum())} non-finite values in total): "
                    "remove or interpolate the bad samples, or split the record into separate "
                    "experiments at the gap"
                )
    return None


def _collinear_message(gp: np.ndarray, eig: np.ndarray, i: int, m: int) -> str:
    guu = gp[: 2 * m * i, : 2 * m * i]
    w, v = np.linalg.eigh(guu)
    vmin = v[:, 0]
    # rows [U_f; U_p]: index = blockrow * m + channel
    weight = (vmin.reshape(2 * i, m) ** 2).sum(axis=0)
    order = np.argsort(weight)[::-1]
    picked, tot = [], 0.0
    for a in order:
        picked.append(int(a))
        tot += weight[a]
        if tot > 0.9:
            break
    lam_max = float(max(eig[-1], 0.0))
    lam_min = float(eig[0])
    cond = lam_max / lam_min if lam_min > 0 else math.inf
    chans = ", ".join(f"{a} (weight {weight[a]:.2f})" for a in sorted(picked))
    return (
        f"the inputs are not persistently exciting of order 2 * block_rows = {2 * i}: the input "
        f"part of the scaled Gram matrix has condition number {cond:.3g} (limit "
        f"{PE_COND_LIMIT:.0e}); its near-null direction involves input column(s) {chans}, which "
        "look collinear (or constant / too smooth over 2 * block_rows samples). Remove or "
        "combine those columns, add excitation to the experiment, or lower block_rows"
    )


# --------------------------------------------------------------------------------------------
# host-side helpers: stages
# --------------------------------------------------------------------------------------------


def _experiment_gram_host(u: np.ndarray, y: np.ndarray, b: int, g_acc=None):
    """``(g_acc + G, L0)``: raw Gram ``G`` (interleaved order) of one experiment added to
    ``g_acc`` (zero if ``None``) and its lag-0 product ``L0``.  A sum of experiments is added
    on the host, so no compiled program depends on how many there are.

    Every jitted shape here depends on ``(m, l, b)`` and on whether the record is short or long
    (:func:`lpvjax._gram.seg_plan`), never on the exact record length.
    """
    n_e, m = u.shape
    l = y.shape[1]
    blk, shifts, nbk, cs = _gram.gram_plan(b, m + l, n_e)
    r = blk * (m + l)

    def step(acc, bufs, nv):
        n_blocks = -(-nv // blk)  # ceil(nv / blk) blocks hold data
        return _gram.lag_segment(acc, *bufs, -(-n_blocks // cs), blk=blk, shifts=shifts, cs=cs)

    # host zeros, copied by the kernel's dispatch: an eager jnp.zeros is a dispatched XLA program
    acc = _gram.stream(step, np.zeros((shifts + 1, r, r)), [u, y], nbk * blk, shifts * blk, n_e)
    head = np.concatenate([u[: b - 1], y[: b - 1]], axis=1)
    tail = np.concatenate([u[n_e - b + 1:], y[n_e - b + 1:]], axis=1)
    g, lag0 = _gram.experiment_gram(acc, head, tail, b=b)
    return (g if g_acc is None else np.add(g_acc, g)), lag0


def _qr_lfactor(us, ys, i: int, rms: np.ndarray, j_total: int) -> jax.Array:
    """Fallback ``L`` (rows ``[U_f; U_p; Y_p; Y_f]``) from a chunked QR of the scaled Hankel."""
    m, l = us[0].shape[1], ys[0].shape[1]
    b = 2 * i
    r = b * (m + l)
    safe = np.where(rms > 0, rms, 1.0)
    col_scale = jax.device_put(np.tile(1.0 / safe, b))
    perm = jax.device_put(_perm_core(i, m, l))
    rfac = jnp.zeros((r, r))
    for u, y in zip(us, ys):
        j_e = u.shape[0] - b + 1
        cq = max(1, _gram.QR_CHUNK)
        seg = _gram.seg_plan(cq, j_e)  # two fixed shapes: a new record length recompiles at most once
        rfac = _gram.stream(
            lambda rf, bufs, nv: _gram.qr_segment(rf, *bufs, nv, col_scale, perm, b=b, cq=cq),
            rfac, [u, y], seg, b, j_e)
    rf = np.asarray(rfac)
    sgn = np.sign(np.diag(rf))
    sgn[sgn == 0] = 1.0
    return jax.device_put((rf * sgn[:, None]).T / math.sqrt(j_total))


#: The Lyapunov shortcut for the regressor Gram loses ~eps / min|1 - lambda_i lambda_j| relative
#: accuracy (measured: 3e-14 at lambda = 0.9999); below this margin the direct path is used.
_LYAP_MARGIN = 1e-4


def _ls_normal(u, y, lag0, aj, cj, lyap: bool) -> np.ndarray:
    """``[Phi, y]^T [Phi, y]`` of one experiment (parameters ``B^T.ravel(), D.ravel(), x0``)."""
    n_e, m = u.shape
    l = y.shape[1]
    n = aj.shape[0]
    p = n * m + l * m + n
    c2, q = max(1, _gram.LS_SUB), max(1, _gram.LS_SUBS)
    seg = _gram.seg_plan(c2 * q, n_e)  # two fixed shapes: a new record length recompiles at most once
    # the initial carries are host arrays, copied by the kernel's dispatch (no eager XLA programs)
    x = np.concatenate([np.zeros((m * l, n)), np.asarray(cj)], axis=0)
    if lyap:
        carry = (x, np.zeros((l, m * n + n, m + 1)), np.zeros((l, m * n + n)))
        carry = _gram.stream(
            lambda cr, bufs, nv: _gram.ls_lyap_segment(*cr, *bufs, nv, aj, cj, c2=c2, q=q),
            carry, [u, y], seg, 0, n_e)
        return np.asarray(_gram.ls_assemble(carry[1], carry[2], lag0, aj, cj))
    carry = _gram.stream(
        lambda cr, bufs, nv: _gram.ls_segment(*cr, *bufs, nv, aj, cj, c2=c2, q=q),
        (x, np.zeros((p + 1, p + 1))), [u, y], seg, 0, n_e)
    return np.asarray(carry[1])


def _stabilised(a: np.ndarray, n_samples: int) -> np.ndarray:
    """``A`` with its real eigenvalues outside ``(0, 1)`` moved inside (see ``identify(stabilise=)``)."""
    lam, vec = np.linalg.eig(a)
    real = np.abs(lam.imag) <= 1e-12 * np.maximum(np.abs(lam), 1.0)
    hi, lo = 1.0 - 1.0 / max(n_samples, 2), 1e-3
    bad = real & ((lam.real >= hi) | (lam.real <= 0.0))
    if not bad.any():
        return a
    new = lam.copy()
    new[bad] = np.where(lam.real[bad] >= hi, hi, lo)
    warnings.warn(
        f"stabilise: eigenvalue(s) {np.round(lam.real[bad], 6).tolist()} of A moved to "
        f"{np.round(new.real[bad], 6).tolist()}; B, D and x0 refitted for that A",
        SubspaceWarning,
        stacklevel=4,
    )
    return np.real(vec @ np.diag(new) @ np.linalg.inv(vec))


def _fit_bdx0(us, ys, lag0s, a: np.ndarray, c: np.ndarray, lyap: bool | None = None):
    """``B``, ``D`` and per-experiment ``x0`` by least squares on simulated regressors.

    The normal equations of all experiments share ``(B, D)``; each experiment's ``x0`` is
    eliminated by its Schur complement (Jacobi-scaled), so the cost does not grow with the
    square of the number of experiments.
    """
    n = a.shape[0]
    m, l = us[0].shape[1], ys[0].shape[1]
    p0 = n * m + l * m
    p = p0 + n
    if lyap is None:
        lam = np.linalg.eigvals(a)
        lyap = bool(np.min(np.abs(1.0 - np.outer(lam, lam))) > _LYAP_MARGIN)
    # jax.device_put, not jnp.asarray: a plain transfer compiles nothing
    aj, cj = jax.device_put(a), jax.device_put(c)
    accs = [_ls_normal(u, y, l0, aj, cj, lyap) for u, y, l0 in zip(us, ys, lag0s)]
    if not all(np.isfinite(acc).all() for acc in accs):
        raise SubspaceError(
            "non-finite values appeared while simulating the regressors for B, D and x0: the "
            "identified A is probably unstable or the data overflow; try another order or "
            "block_rows, or check the data scaling"
        )
    gtt = sum(acc[:p0, :p0] for acc in accs)
    dt = np.sqrt(np.abs(np.diag(gtt)))
    dt[dt == 0] = 1.0
    s_mat = gtt / np.outer(dt, dt)
    rhs = np.zeros(p0)
    pieces = []
    for acc in accs:
        gtx = acc[:p0, p0:p]
        gxx = acc[p0:p, p0:p]
        ht = acc[:p0, p]
        hx = acc[p0:p, p]
        dx = np.sqrt(np.abs(np.diag(gxx)))
        dx[dx == 0] = 1.0
        gxx_pinv = np.linalg.pinv(gxx / np.outer(dx, dx), rcond=1e-13, hermitian=True)
        gtx_s = gtx / np.outer(dt, dx)
        s_mat -= gtx_s @ gxx_pinv @ gtx_s.T
        rhs += ht / dt - gtx_s @ (gxx_pinv @ (hx / dx))
        pieces.append((gtx_s, gxx_pinv, hx / dx, dx))
    theta_s = np.linalg.lstsq(s_mat, rhs, rcond=None)[0]
    theta = theta_s / dt
    x0 = np.stack([(gp @ (hx_s - gtx_s.T @ theta_s)) / dx for gtx_s, gp, hx_s, dx in pieces])
    b_mat = theta[: n * m].reshape(m, n).T
    d_mat = theta[n * m: p0].reshape(l, m)
    return b_mat, d_mat, x0


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def choose_order(
    singular_values,
    rule: Literal["gap", "threshold", "noise-floor"] = "gap",
    threshold: float = 1e-3,
    max_order: int | None = None,
    floor_factor: float = 2.0,
) -> int:
    """Model order from the singular values of the subspace projection (host-side, numpy).

    ``rule="gap"``: the ``n <= max_order`` with the largest drop ``log(s[n-1] / s[n])``.
    ``rule="threshold"``: the number of normalised values ``s / s[0]`` above ``threshold``
    (clipped to ``[1, max_order]``).  ``max_order`` defaults to ``len(s) - 1``.
    ``rule="noise-floor"``: the number of ``s[:max_order]`` above ``floor_factor`` times the
    noise floor, the median of the values beyond ``max_order`` (which white noise makes
    flat).  Unlike the largest gap it does not stop at the first, dominant value when a
    weaker mode still stands clear of the noise.
    """
    s = np.asarray(singular_values, dtype=np.float64).ravel()
    if s.size < 2:
        raise SubspaceError(
            f"need at least 2 singular values to choose an order, got {s.size}; increase "
            "block_rows"
        )
    if not np.isfinite(s).all() or (s < 0).any():
        raise SubspaceError("singular values must be finite and non-negative")
    if s[0] <= 0:
        raise SubspaceError(
            "all singular values are zero: the outputs carry no signal explained by the inputs "
            "(check that outputs are not constant / identically zero)"
        )
    kmax = s.size - 1 if max_order is None else min(int(max_order), s.size - 1)
    if kmax < 1:
        raise SubspaceError(f"max_order={max_order} is invalid: it must be >= 1")
    if rule == "gap":
        ls = np.log(np.maximum(s[: kmax + 1], s[0] * 1e-300))
        gaps = ls[:-1] - ls[1:]
        return int(np.argmax(gaps)) + 1
    if rule == "threshold":
        if not (threshold > 0):
            raise SubspaceError(f"threshold={threshold} is invalid: it must be > 0 (e.g. 1e-3)")
        k = int(np.sum(s / s[0] > threshold))
        return int(min(max(k, 1), kmax))
    if rule == "noise-floor":
        tail = s[kmax + 1 :] if s.size - (kmax + 1) >= 3 else s[-max(3, s.size // 3) :]
        floor = float(np.median(tail))
        if not floor_factor > 1.0:
            raise SubspaceError(f"floor_factor={floor_factor} is invalid: it must be > 1 (e.g. 2)")
        k = int(np.sum(s[:kmax] > floor_factor * floor))
        return int(min(max(k, 1), kmax))
    raise SubspaceError(f"order_rule/rule={rule!r} is not known: use 'gap', 'threshold' or 'noise-floor'")


def block_hankel_gram(inputs: Data, outputs: Data, block_rows: int) -> np.ndarray:
    """``H H^T`` (raw data units, not scaled, not divided by ``j``), summed over experiments.

    ``H = [U_{0|2i-1}; Y_{0|2i-1}]`` with ``i = block_rows`` and ``j_e = N_e - 2i + 1`` columns
    per experiment; rows ordered ``u[t], u[t+1], ..., u[t+2i-1], y[t], ..., y[t+2i-1]``
    (SLICOT / Van Overschee--De Moor order).  Computed without forming ``H``.
    """
    us, ys = _as_experiments(inputs, outputs)
    i = _check_block_rows(block_rows)
    b = 2 * i
    m, l = us[0].shape[1], ys[0].shape[1]
    for e, u in enumerate(us):
        if u.shape[0] < b:
            raise SubspaceError(
                f"experiment {e} has {u.shape[0]} samples, fewer than 2 * block_rows = {b}"
            )
    with single_thread_lapack():
        g = None
        for u, y in zip(us, ys):
            g = _experiment_gram_host(u, y, b, g)[0]
    perm = _perm_slicot(b, m, l)
    return np.asarray(g)[np.ix_(perm, perm)]


def identify(
    inputs: Data,
    outputs: Data,
    order: int | None = None,
    block_rows: int = 10,
    method: Literal["n4sid", "moesp"] = "n4sid",
    order_rule: Literal["gap", "threshold", "noise-floor"] = "gap",
    threshold: float = 1e-3,
    max_order: int | None = None,
    stabilise: bool = False,
    regularise: bool = True,
) -> SubspaceResult:
    """Identify ``x[k+1] = A x[k] + B u[k]``, ``y[k] = C x[k] + D u[k]`` by subspace methods.

    Parameters
    ----------
    inputs, outputs
        ``(N, m)`` and ``(N, l)`` arrays (numpy or jax; 1-D means one channel), or lists of such
        arrays, one pair per experiment (lengths may differ); experiments are identified
        together (their Gram matrices are added) and each gets its own initial state.
    order
        Model order ``n``; ``None`` chooses it from the singular values with ``order_rule``.
    block_rows
        ``i``: the block-Hankel matrix has ``2 i`` block rows; needs ``order <= (i-1) l``.
    method
        ``"n4sid"`` (robust combined algorithm of Van Overschee & De Moor) or ``"moesp"``
        (PO-MOESP); see the module docstring.
    order_rule, threshold, max_order
        Passed to :func:`choose_order` when ``order is None`` (``max_order`` defaults to
        ``(block_rows - 1) * l``).
    stabilise
        Move eigenvalues of ``A`` that are real and not in ``(0, 1)`` into it (to ``1 - 1/N``,
        a time constant as long as the longest experiment, or to a small positive value)
        and refit ``B``, ``D`` and ``x0`` by least squares for that ``A``, with a
        :class:`SubspaceWarning` naming them.  For data whose slowest mode comes out as an
        integrator (SoC drift from a current-sensor offset, an OCV error): the RC reading
        then exists and refinement or the discrepancy workflow can take over.  Complex
        eigenvalues are left alone.
    regularise
        Inputs that are distinct at lag 0 but not persistently exciting of order ``2 i``
        (piecewise-constant currents, spline channels that change slowly) are identified
        with a small ridge on the input rows of the Gram (:data:`PE_RIDGE`), with a
        :class:`SubspaceWarning` that gives the condition number; ``False`` refuses them.
        Inputs collinear at lag 0 are always refused.

    Returns
    -------
    SubspaceResult
        ``A, B, C, D`` in data units, ``x0`` of shape ``(n_experiments, n)``, the singular
        values, the order, ``block_rows`` and ``method``.

    Raises
    ------
    SubspaceError
        (a ``ValueError``) with the reason and the fix: bad shapes, too few samples, bad order,
        non-finite data (experiment, column, sample), inputs not persistently exciting, or
        a numerical failure inside the core.
    """
    with single_thread_lapack():
        return _identify(inputs, outputs, order, block_rows, method, order_rule, threshold,
                         max_order, stabilise, regularise)


class Projection(eqx.Module):
    """Stage 1 of :func:`identify` on the host: the factor of the Gram and the SVD of the projection.

    Computed once, it gives ``A`` and ``C`` for any order (:meth:`ac`), so that an order
    search reuses the Gram instead of identifying again.  ``singular_values`` as in
    :class:`SubspaceResult`.
    """

    us: list
    ys: list
    lag0s: list
    lengths: list
    lfac: jax.Array
    uvec: jax.Array
    sv: jax.Array
    rms: np.ndarray
    singular_values: np.ndarray
    block_rows: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    l: int = eqx.field(static=True)
    method: str = eqx.field(static=True)
    checked_order: int | None = eqx.field(static=True, default=None)
    #: Condition estimate of the channel-scaled input rows of the Gram: Gershgorin's bound of
    #: ``lambda_max`` over ``min L_kk^2`` (an upper bound of ``lambda_min``), within ~1.3x of
    #: ``lambda_max / min L_kk^2`` on real data; a gate for the exact check of
    #: :func:`lpvjax.scheduling.check_excitation`, ``inf`` if singular.
    input_condition: float = eqx.field(static=True, default=math.inf)
    #: ``lfac`` is the Gram's Cholesky factor (not the QR fallback's): its ``U_f`` block is
    #: nonsingular lower triangular, which :func:`_ac` uses.
    cholesky: bool = eqx.field(static=True, default=True)

    def ac(self, order: int) -> tuple[np.ndarray, np.ndarray]:
        """``A`` (n, n) and ``C`` (l, n) in data units for model order ``order``."""
        i, m, l = self.block_rows, self.m, self.l
        order = _check_order(order, i, l)
        a_s, c_s = _ac(self.lfac, self.uvec, self.sv, n=order, i=i, m=m, l=l, method=self.method,
                       triangular_uf=self.cholesky)
        a_np = np.asarray(a_s)
        c_np = np.asarray(c_s) * self.rms[m:, None]
        if not (np.isfinite(a_np).all() and np.isfinite(c_np).all()):
            raise SubspaceError(
                f"A or C came out non-finite (order={order}, block_rows={i}): the order is probably "
                "larger than the data support (near-zero singular values); choose a smaller order"
            )
        return a_np, c_np

    def fit_bdx0(self, a: np.ndarray, c: np.ndarray):
        """``B``, ``D`` and per-experiment ``x0`` by least squares for given ``A`` and ``C``."""
        with single_thread_lapack():
            return _fit_bdx0(self.us, self.ys, self.lag0s, a, c)


def projection(
    inputs: Data,
    outputs: Data,
    block_rows: int = 10,
    method: Literal["n4sid", "moesp"] = "n4sid",
    regularise: bool = True,
) -> Projection:
    """Stage 1 of :func:`identify` (Gram, factor, SVD), reusable for every candidate order."""
    with single_thread_lapack():
        return _projection(inputs, outputs, block_rows, method, regularise, None)


def _projection(inputs, outputs, block_rows, method, regularise, order) -> Projection:
    us, ys = _as_experiments(inputs, outputs)
    seq = isinstance(inputs, (list, tuple))
    i = _check_block_rows(block_rows)
    mth = _check_method(method)
    m, l = us[0].shape[1], ys[0].shape[1]
    if order is not None:
        order = _check_order(order, i, l)
    _check_samples(us, i, m, l)
    b = 2 * i
    lengths = [u.shape[0] for u in us]
    n_total = sum(lengths)
    j_total = _columns(lengths, i)

    # ---- stage 1: Gram, factor, projection, SVD (jitted per shape) ----------------------------
    # the Grams are summed inside the jitted kernel, so no eager op (and no compile) depends on
    # the number of experiments
    g_sum, lag0s = None, []
    for u, y in zip(us, ys):
        g_sum, l0 = _experiment_gram_host(u, y, b, g_sum)
        lag0s.append(np.asarray(l0))
    sumsqs = [np.diag(l0).copy() for l0 in lag0s]
    if not all(np.isfinite(s).all() for s in sumsqs):
        msg = _locate_nonfinite(us, ys, seq)
        if msg is None:
            big = max(float(np.max(np.abs(np.concatenate([u, y], 1)))) for u, y in zip(us, ys))
            msg = (
                f"the sums of squares of the data overflowed (largest |value| = {big:.3g}): "
                "rescale the data (e.g. to SI units of order 1)"
            )
        raise SubspaceError(msg)
    sumsq = sum(sumsqs)
    gp, lfac, pe, rms = _factor(g_sum, sumsq, n_total, j_total, b=b, m=m, l=l)
    rms_np = np.asarray(rms)
    zero = np.nonzero(rms_np == 0)[0]
    if zero.size:
        a = int(zero[0])
        name = f"input column {a}" if a < m else f"output column {a - m}"
        raise SubspaceError(
            f"{name} is identically zero in every experiment: remove it (an all-zero "
            + ("input cannot be identified" if a < m else "output carries no information")
            + ")"
        )
    lam_max, min_pivot, gp_finite = (float(v) for v in np.asarray(pe))
    if not gp_finite:
        raise SubspaceError(
            "non-finite values in the scaled Gram matrix although the data are finite: the "
            "data probably span too many orders of magnitude; rescale the channels"
        )
    ridge = 0.0
    if not (min_pivot > lam_max / PE_COND_LIMIT):  # cheap test; confirm with eigenvalues
        gp_np = np.asarray(gp)
        eig = np.linalg.eigvalsh(gp_np[: 2 * m * i, : 2 * m * i])
        if not (eig[0] > eig[-1] / PE_COND_LIMIT):
            # inputs collinear at lag 0 (the same samples) cannot be told apart by any horizon:
            # refuse; inputs that are only too smooth over 2i lags are regularised
            c0 = gp_np[:m, :m]
            e0 = np.linalg.eigvalsh(c0)
            if not regularise or not (e0[0] > e0[-1] / PE_COND_LIMIT):
                raise SubspaceError(_collinear_message(gp_np, eig, i, m))
            ridge = float(eig[-1]) * PE_RIDGE
            cond = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
            warnings.warn(
                f"the inputs are not persistently exciting of order 2 * block_rows = {2 * i} (input "
                f"Gram condition {cond:.3g}, limit {PE_COND_LIMIT:.0e}) although every input differs "
                f"from the others at lag 0: regularised (ridge {PE_RIDGE:.0e} x the largest "
                "eigenvalue on the input rows of the Gram); the identified model is that of the "
                "excited directions",
                SubspaceWarning,
                stacklevel=3,
            )
            gp_r = gp_np.copy()
            gp_r[np.diag_indices(2 * m * i)] += ridge
            try:
                lfac = jax.device_put(np.linalg.cholesky(gp_r))
            except np.linalg.LinAlgError:
                lfac = jax.device_put(np.full_like(gp_r, np.nan))
    l_np = np.asarray(lfac)
    project = False
    if not np.isfinite(l_np).all():
        warnings.warn(
            "Cholesky factorisation of the Gram matrix failed (not numerically positive "
            "definite, e.g. noise-free or exactly dependent outputs); falling back to a chunked "
            "QR of the block-Hankel matrix (slower, built chunk by chunk)",
            SubspaceWarning,
            stacklevel=3,
        )
        lfac = _qr_lfactor(us, ys, i, rms_np, j_total)
        project = True
    sv, uvec = _project_svd(lfac, i=i, m=m, l=l, project=project)
    sv_np = np.asarray(sv)
    if not np.isfinite(sv_np).all():
        raise SubspaceError(
            "the SVD of the subspace projection produced non-finite values: the triangular "
            "factor is numerically broken (inputs nearly collinear or data badly scaled); "
            "try fewer block_rows or rescale/clean the data"
        )

    return Projection(us, ys, lag0s, lengths, lfac, uvec, sv, rms_np, sv_np, i, m, l, mth, order,
                      float(lam_max / min_pivot) if min_pivot > 0 else math.inf, not project)


def _identify(inputs, outputs, order, block_rows, method, order_rule, threshold, max_order, stabilise=False,
              regularise=True):
    if order_rule not in ("gap", "threshold", "noise-floor"):
        raise SubspaceError(f"order_rule={order_rule!r} is not known: use 'gap', 'threshold' or 'noise-floor'")
    if max_order is not None:
        if isinstance(max_order, bool) or not isinstance(max_order, (int, np.integer)):
            raise SubspaceError(f"max_order must be a positive integer, got {max_order!r}")
        if max_order < 1:
            raise SubspaceError(f"max_order={max_order} is invalid: it must be >= 1")
    proj = _projection(inputs, outputs, block_rows, method, regularise, order)
    us, ys, lag0s, lengths, i, l = proj.us, proj.ys, proj.lag0s, proj.lengths, proj.block_rows, proj.l
    sv_np, mth = proj.singular_values, proj.method
    order = proj.checked_order
    # ---- order on the host -------------------------------------------------------------------
    nmax = _max_order(i, l)
    if order is None:
        cap = nmax if max_order is None else min(int(max_order), nmax)
        order = choose_order(sv_np, rule=order_rule, threshold=threshold, max_order=cap)

    # ---- stage 2: A, C, then B, D, x0 ---------------------------------------------------------
    a_np, c_np = proj.ac(order)
    if stabilise:
        a_np = _stabilised(a_np, max(lengths))
    rho = float(np.max(np.abs(np.linalg.eigvals(a_np))))
    if rho > 1.0:
        growth = max(lengths) * math.log(rho)
        if growth > 30.0:
            raise UnstableModelError(
                f"the identified A is unstable (spectral radius {rho:.6g}); open-loop "
                f"simulation over {max(lengths)} samples would grow by e^{growth:.0f}, so B, D "
                "and x0 cannot be fitted by simulation. Try another order, more block_rows, or "
                "check the data (drift, integrating outputs)"
            )
        warnings.warn(
            f"the identified A is unstable (spectral radius {rho:.6g})",
            SubspaceWarning,
            stacklevel=3,
        )
    b_np, d_np, x0 = _fit_bdx0(us, ys, lag0s, a_np, c_np)
    if not (np.isfinite(b_np).all() and np.isfinite(d_np).all() and np.isfinite(x0).all()):
        raise SubspaceError(
            "B, D or x0 came out non-finite: the simulation regressors are degenerate "
            "(unobservable A, C or an input that is zero in practice); try another order"
        )
    return SubspaceResult(
        # device_put: no per-shape compile (x0's shape depends on the number of experiments)
        A=jax.device_put(a_np),
        B=jax.device_put(b_np),
        C=jax.device_put(c_np),
        D=jax.device_put(d_np),
        x0=jax.device_put(x0),
        singular_values=jax.device_put(sv_np),
        order=int(order),
        block_rows=i,
        method=mth,
    )
