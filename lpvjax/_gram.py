"""Private: the Gram ``H H^T`` of the stacked block-Hankel data matrix, never forming ``H``.

Notation.  ``w[t] = [u[t]; y[t]]`` (``d = m + l`` channels), ``b = 2 * block_rows`` block rows,
``j = N - b + 1`` Hankel columns.  Column ``t`` of the block-Hankel matrix is
``h_t = [w[t]; w[t+1]; ...; w[t+b-1]]``; its Gram in this *interleaved* order is made of the
``d x d`` blocks

    G[p, q] = sum_{t=0}^{j-1} w[t+p] w[t+q]^T,     0 <= p, q < b.

Structure used (no Hankel, O(r^2 + r * chunk) memory, ``r = b d``):

1. Lagged products over the whole record, ``L_k = sum_t w[t] w[t+k]^T`` for ``k < b``, from the
   record cut into consecutive blocks of ``s`` samples (``s <= b``, see :func:`block_plan`),
   ``Z[q] = [w[qs]; ...; w[qs+s-1]]``: the shifted block products
   ``P_j = sum_q Z[q] Z[q+j]^T`` for ``j = 0 .. J``, ``J = ceil((b - 1) / s)`` (``J + 1`` dense
   ``s d x s d`` GEMMs per chunk of blocks, accumulated in a ``lax.fori_loop`` over chunks).
   Block ``(p, p')`` of ``P_j`` sums the pairs ``w[t] w[t+k]^T`` with ``k = j s + p' - p``, each
   pair exactly once, so ``L_k`` is a sum of block diagonals.  The flops per sample are
   ``2 (J + 1) s d^2 ~ 2 (b + s) d^2`` against ``2 b d^2`` for the lags themselves: short
   blocks waste little, long ones (``s = b``, two products) twice as much and, for large
   ``b d``, update a large accumulator from thin GEMMs.
2. With ``w`` zero outside the record, the windows ``t = -(b-1) .. N-1`` sum to the block
   Toeplitz matrix of the ``L_k``; ``G`` is that matrix minus the ``b - 1`` windows before the
   record and the ``b - 1`` past its end, two GEMMs with zero-padded edge Hankels.

The record is fed in fixed-size *segments* (host slices, the last one zero padded) of fixed-size
*chunks*.  Chunk lengths depend only on ``b`` and the module constants below, never on ``N``;
segments come in two lengths, a short one for records of at most ``SEG_SAMPLES`` samples
(so that a 1e4-sample record is not padded and copied to 3e4) and a long one otherwise.  How
much of a segment is real is a traced (dynamic) count, so every kernel compiles at most twice
per ``(m, l, b, order)`` and a record of another length reuses the compiled code.  Device
memory does not grow with ``N``.  All quantities are in the units of the data (no scaling here).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _x64 as _x64  # noqa: F401


# Segment length (samples) fed to one jitted call and chunk sizes inside it.  None of the sizes
# depends on the record length beyond the short/long choice (so a new N recompiles at most
# once); the tail of a record is padded to a whole segment on the host and the kernels stop
# after the last chunk holding data.  Module-level so tests can shrink them to exercise the
# multi-segment / multi-chunk paths.
SEG_SAMPLES = 1 << 15
SHORT_SEGMENT_DIVISOR = 4  # records of <= SEG_SAMPLES samples go in segments this much shorter
CHUNK_SAMPLES = 5120  # target samples per GEMM chunk of the lagged products ...
CHUNK_BLOCKS = 512  # ... and at most this many blocks per chunk
GEMM_ROWS = 128  # the lag kernel's blocks are the fewest samples s with s d >= this (or s = b)
LS_SUB = 32  # sub-block length of the two-level simulation-regressor kernel
LS_SUBS = 32  # sub-blocks per chunk (chunk = LS_SUB * LS_SUBS samples)
QR_CHUNK = 256  # Hankel columns per QR update in the fallback path


def seg_plan(chunk: int, n: int) -> int:
    """Segment length for a record of ``n`` samples: the largest multiple of ``chunk`` in
    ``SEG_SAMPLES``, or in ``SEG_SAMPLES // SHORT_SEGMENT_DIVISOR`` when ``n <= SEG_SAMPLES``
    (at least one chunk).  Measured at ``n = 1e4`` (2 cores): the short segments take 0.9x
    the time of one padded long segment (identify, min and median of 40 calls); at ``1e6`` the
    short ones would cost 1.1x."""
    chunk = max(1, int(chunk))
    cap = SEG_SAMPLES if n > SEG_SAMPLES else SEG_SAMPLES // max(1, int(SHORT_SEGMENT_DIVISOR))
    return max(chunk, cap // chunk * chunk)


def block_plan(b: int, d: int) -> tuple[int, int]:
    """Block length ``s`` (samples) and number of shifts ``J`` of the lag kernel for ``b`` lags.

    ``s`` minimises the work ``(J + 1) s`` (``J = ceil((b - 1) / s)``) over the blocks whose
    GEMMs have at least :data:`GEMM_ROWS` rows (``s d >= GEMM_ROWS``), the longest on a tie;
    ``s = b`` (two products) when ``b d`` is below that.  Measured on 2 cores, ``d = 21``:
    ``b = 20`` -> ``s = 7`` (0.9x the time of ``s = b``), ``b = 80`` -> ``s = 8`` (0.3x).
    """
    lo = max(1, -(-int(GEMM_ROWS) // d))
    if lo >= b:
        return b, 1
    best = None
    for s in range(lo, b + 1):
        shifts = -(-(b - 1) // s)
        key = ((shifts + 1) * s, -s)
        if best is None or key < best[0]:
            best = (key, s, shifts)
    return best[1], best[2]


def gram_plan(b: int, d: int, n: int) -> tuple[int, int, int, int]:
    """``(s, J, nbk, cs)``: block length and shifts (:func:`block_plan`), blocks per segment
    buffer ``nbk`` (:func:`seg_plan` for a record of ``n`` samples) and blocks per chunk ``cs``.

    ``cs * s ~ CHUNK_SAMPLES``: long enough that the per-chunk ``(J + 1, s d, s d)`` accumulator
    update is small next to the GEMMs, short enough that the zero padding of the last chunk
    costs little.
    """
    s, shifts = block_plan(b, d)
    cs = max(1, min(CHUNK_BLOCKS, CHUNK_SAMPLES // s))
    nbk = seg_plan(cs * s, n) // s
    assert nbk % cs == 0
    return s, shifts, nbk, cs


def segments(arrays, seg_len: int, overlap: int, n: int):
    """Yield ``(buffers, n_valid)``: consecutive windows of ``seg_len + overlap`` rows.

    Window ``s`` starts at ``s * seg_len``; rows past the end of the record are zero.  A window
    fully inside the record is a view (no host copy).
    """
    total = seg_len + overlap
    start = 0
    while start < n:
        bufs = []
        for a in arrays:
            if start + total <= a.shape[0]:
                bufs.append(a[start:start + total])
            else:
                buf = np.zeros((total, a.shape[1]), dtype=np.float64)
                tail = a[start:]
                buf[: tail.shape[0]] = tail
                bufs.append(buf)
        yield bufs, min(seg_len, n - start)
        start += seg_len


def stream(step, carry, arrays, seg_len: int, overlap: int, n: int):
    """``carry = step(carry, buffers, n_valid)`` over the segments of a record (host buffers).

    The host buffers go to the jitted ``step`` as they are: its C++ dispatch copies them
    (cheaper than a Python-level ``jax.device_put`` per buffer).  At most two segments live
    on the device at once (dispatch is asynchronous: without the wait every segment's copy
    would be queued, i.e. the whole record copied).
    """
    prev = None
    for bufs, nv in segments(arrays, seg_len, overlap, n):
        if prev is not None:
            jax.block_until_ready(prev)
        carry = step(carry, bufs, nv)
        prev = carry
    return carry


# --------------------------------------------------------------------------------------------
# jitted kernels
# --------------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("blk", "shifts", "cs"), donate_argnums=0)
def lag_segment(acc, u_buf, y_buf, n_chunks, *, blk: int, shifts: int, cs: int):
    """Add one segment's shifted block products ``P_j = sum_q Z[q] Z[q+j]^T``, ``j <= shifts``.

    ``acc`` is ``(shifts + 1, r, r)``, ``r = blk (m + l)``, interleaved order, and is donated
    (its buffer becomes the result's: the caller must not use it again); the segment buffers
    hold ``nbk * blk + shifts * blk`` samples (the last ``shifts * blk`` overlap the next
    segment); only the first ``n_chunks`` chunks of ``cs`` blocks are visited (the rest is
    padding).
    """
    m = u_buf.shape[1]
    l = y_buf.shape[1]
    r = blk * (m + l)
    win_len = (cs + shifts) * blk

    def body(c, acc):
        start = c * (cs * blk)
        wu = lax.dynamic_slice_in_dim(u_buf, start, win_len)
        wy = lax.dynamic_slice_in_dim(y_buf, start, win_len)
        zt = jnp.concatenate([wu, wy], axis=1).reshape(cs + shifts, r).T  # (r, cs + shifts)
        z0 = zt[:, :cs]
        return acc + jnp.stack([z0 @ zt[:, j:j + cs].T for j in range(shifts + 1)])

    return lax.fori_loop(0, n_chunks, body, acc)


def _lagged_products(acc, b: int, d: int):
    """``L_k = sum_t w[t] w[t+k]^T`` for ``k = 0..b-1`` from the shifted block products; ``(b, d, d)``.

    Block ``(p, p + delta)`` of ``P_j`` holds lag ``j s + delta``; the block diagonals are
    summed, then added into their lags (lag ``< 0``: the unused lower triangle of ``P_0``).
    """
    n_shift, r, _ = acc.shape
    s = r // d
    blocks = acc.reshape(n_shift, s, d, s, d).transpose(0, 1, 3, 2, 4)  # (J + 1, s, s, d, d)
    delta = np.arange(-(s - 1), s)
    p = np.arange(s)
    q = p[None, :] + delta[:, None]  # (2s - 1, s)
    inside = (q >= 0) & (q < s)
    diag = jnp.where(inside[None, :, :, None, None],
                     blocks[:, np.broadcast_to(p, q.shape), np.clip(q, 0, s - 1)], 0.0).sum(axis=2)
    lag = np.arange(n_shift)[:, None] * s + delta[None, :]  # (J + 1, 2s - 1)
    keep = (lag >= 0) & (lag < b)
    return jnp.zeros((b, d, d), acc.dtype).at[lag[keep]].add(diag[keep])


def _edge_hankel(edge, b: int, front: bool):
    """``(b d, b - 1)`` block-Hankel of ``b - 1`` edge samples zero-padded to ``2 b - 2``.

    ``front=True`` pads in front (the ``b - 1`` windows that start before sample 0), ``False``
    behind (the ``b - 1`` windows that run past the last sample).  Block ``(p, c)`` is
    ``padded[c + p]``.
    """
    d = edge.shape[1]
    zeros = jnp.zeros((b - 1, d), edge.dtype)
    padded = jnp.concatenate([zeros, edge] if front else [edge, zeros], axis=0)  # (2b - 2, d)
    idx = np.arange(b)[:, None] + np.arange(b - 1)[None, :]  # (b, b - 1), at most 2b - 3
    return padded[idx].transpose(0, 2, 1).reshape(b * d, b - 1)


@partial(jax.jit, static_argnames=("b",))
def experiment_gram(acc, head, tail, *, b: int):
    """Exact Gram ``H H^T`` of one experiment (interleaved order) and its lag-0 product.

    ``acc`` = the stacked shifted block products (:func:`lag_segment`) over the whole record, ``head = w[0:b-1]``,
    ``tail = w[N-b+1:N]`` (``(b-1, d)`` each).  Returns ``(G, L0)`` with ``G`` of shape ``(b d, b d)`` and
    ``L0 = sum_{t<N} w[t] w[t]^T`` (``d x d``, whole record).

    With ``w`` zero outside the record, the sum of ``h_t h_t^T`` over every window that overlaps
    it (``t = -(b-1) .. N-1``) is the block Toeplitz matrix of the lagged products ``L_k``; the
    Hankel columns are the windows ``0 .. j-1``, so ``G`` is that Toeplitz matrix minus the
    ``b - 1`` windows before the record and the ``b - 1`` past its end: two small GEMMs with the
    zero-padded edge Hankels (``O(b^3 d^2)`` flops, no ``(b, 2b, d, d)`` gathers).
    """
    d = head.shape[1]
    lag = _lagged_products(acc, b, d)  # (b, d, d)
    pq = np.arange(b)[None, :] - np.arange(b)[:, None]  # q - p
    toep = jnp.where(
        (pq >= 0)[..., None, None],
        lag[np.abs(pq)],
        jnp.swapaxes(lag[np.abs(pq)], -1, -2),
    )
    hh = _edge_hankel(head, b, front=True)
    ht = _edge_hankel(tail, b, front=False)
    edges = jnp.concatenate([hh, ht], axis=1)  # (b d, 2b - 2)
    g = toep.transpose(0, 2, 1, 3).reshape(b * d, b * d) - edges @ edges.T
    return g, lag[0]


@partial(jax.jit, static_argnames=("b", "cq"))
def qr_segment(rfac, u_buf, y_buf, n_valid, col_scale, perm, *, b: int, cq: int):
    """Fallback: update the upper-triangular ``R`` (``R^T R = H_s H_s^T``) with one segment.

    ``H_s`` is the *scaled* block-Hankel matrix, rows permuted by ``perm`` (from the interleaved
    order); it is built ``cq`` columns at a time, never whole.  ``n_valid`` columns of this
    segment are real.
    """
    m = u_buf.shape[1]
    l = y_buf.shape[1]
    d = m + l
    nch = (n_valid + cq - 1) // cq

    def body(c, rf):
        start = c * cq
        wu = lax.dynamic_slice_in_dim(u_buf, start, cq + b - 1)
        wy = lax.dynamic_slice_in_dim(y_buf, start, cq + b - 1)
        w = jnp.concatenate([wu, wy], axis=1)
        h = jnp.stack([w[k:k + cq] for k in range(b)], axis=1).reshape(cq, b * d)
        h = (h * col_scale)[:, perm]
        valid = (start + jnp.arange(cq)) < n_valid
        h = jnp.where(valid[:, None], h, 0.0)
        return jnp.linalg.qr(jnp.concatenate([rf, h], axis=0), mode="r")

    return lax.fori_loop(0, nch, body, rfac)


def _ls_tables(a_mat, c_mat, c2: int, q: int):
    """Powers ``A^s`` (s <= c2), ``A^(c2 k)`` (k <= q) and the Toeplitz tables of ``C A^s``."""
    n = a_mat.shape[0]

    def pw(p_, _):
        return p_ @ a_mat, p_

    _, apow = lax.scan(pw, jnp.eye(n, dtype=a_mat.dtype), None, length=c2 + 1)
    ac2 = apow[c2]

    def pw2(p_, _):
        return p_ @ ac2, p_

    _, aq = lax.scan(pw2, jnp.eye(n, dtype=a_mat.dtype), None, length=q + 1)
    cm = jnp.einsum("rn,snk->srk", c_mat, apow[:c2])  # C A^s, (c2, l, n)
    lag = np.arange(c2 + 1)[:, None] - 1 - np.arange(c2)[None, :]
    toep = jnp.where((lag >= 0)[..., None, None], cm[np.clip(lag, 0, c2 - 1)], 0.0)
    lag2 = np.arange(q)[:, None] - 1 - np.arange(q)[None, :]
    toep2 = jnp.where((lag2 >= 0)[..., None, None], aq[np.clip(lag2, 0, q)], 0.0)
    return apow, aq, toep, toep2


def _chunk_states(xc, uc, tables, m: int, l: int, c2: int, q: int):
    """Regressor states of one chunk, closed form (no per-sample loop).

    Returns ``xi`` of shape ``(c, l, m n + n)`` (row ``(k, r)`` = ``[R[k][:, r, :].ravel(),
    O[k][r, :]]``, the state *before* sample ``k`` acts) and the carry after the chunk.
    """
    apow, aq, toep, toep2 = tables
    n = apow.shape[1]
    c = c2 * q
    ml = m * l
    xr, xo = xc[:ml], xc[ml:]
    ub = uc.reshape(q, c2, m)
    xloc = jnp.einsum("strb,kta->ksarb", toep, ub).reshape(q, c2 + 1, ml, n)
    e = xloc[:, c2]
    xs_r = jnp.einsum("xn,knj->kxj", xr, aq[:q]) + jnp.einsum("pxn,kpnj->kxj", e, toep2)
    xs_o = jnp.einsum("rn,knj->krj", xo, aq[:q])
    xf_r = jnp.einsum("kxn,snj->ksxj", xs_r, apow[:c2]) + xloc[:, :c2]
    xf_o = jnp.einsum("krn,snj->ksrj", xs_o, apow[:c2])
    phi_b = xf_r.reshape(c, m, l, n).transpose(0, 2, 1, 3).reshape(c, l, m * n)
    xi = jnp.concatenate([phi_b, xf_o.reshape(c, l, n)], axis=2)
    xr_new = xs_r[q - 1] @ apow[c2] + e[q - 1]
    xo_new = xo @ aq[q]
    return xi, jnp.concatenate([xr_new, xo_new], axis=0)


def _carry_as_xi(xc, m: int, l: int):
    """Carry ``(m l + l, n)`` -> regressor-state rows ``(l, m n + n)``."""
    n = xc.shape[1]
    xr = xc[: m * l].reshape(m, l, n).transpose(1, 0, 2).reshape(l, m * n)
    return jnp.concatenate([xr, xc[m * l:]], axis=1)


@partial(jax.jit, static_argnames=("c2", "q"))
def ls_segment(x, acc, u_buf, y_buf, n_valid, a_mat, c_mat, *, c2: int, q: int):
    """Accumulate the normal equations of the open-loop output in ``(vec B, vec D, x0)`` directly.

    For ``x[k+1] = A x[k] + B u[k]``, ``y[k] = C x[k] + D u[k]``, ``x[0] = x0``::

        y_r[k] = sum_{a,b} R[k][a, r, b] B[b, a] + sum_a D[r, a] u_a[k] + (C A^k x0)_r,
        R[k+1] = R[k] A + u[k] (x) C,   O[k] = C A^k,

    so the regressors are simulated responses.  The carry ``x`` stacks ``R`` (``m l`` rows,
    input-major) over ``O`` (``l`` rows), ``(m l + l, n)``.  Within a chunk of ``q * c2``
    samples the recursion is evaluated in closed form (Toeplitz products with ``C A^s`` and
    powers ``A^s``), so there is no per-sample loop.  ``acc`` is the ``(p+1, p+1)`` matrix
    ``[Phi, y]^T [Phi, y]`` with ``p = n m + l m + n``; parameters are ordered
    ``B^T.ravel()`` (input-major), ``D.ravel()``, ``x0``.  Only rows ``< n_valid`` count.
    This is the reference path (cost ``l p^2`` per sample); :func:`ls_lyap_segment` is faster.
    """
    m = u_buf.shape[1]
    l = y_buf.shape[1]
    n = a_mat.shape[0]
    c = c2 * q
    tables = _ls_tables(a_mat, c_mat, c2, q)
    eye_l = jnp.eye(l, dtype=a_mat.dtype)
    nch = (n_valid + c - 1) // c

    def body(ci, carry):
        xc, acc = carry
        start = ci * c
        uc = lax.dynamic_slice_in_dim(u_buf, start, c)
        yc = lax.dynamic_slice_in_dim(y_buf, start, c)
        xi, xc_new = _chunk_states(xc, uc, tables, m, l, c2, q)
        phi_d = (eye_l[None, :, :, None] * uc[:, None, None, :]).reshape(c, l, l * m)
        psi = jnp.concatenate(
            [xi[:, :, : m * n], phi_d, xi[:, :, m * n:], yc[:, :, None]], axis=2
        )
        valid = (start + jnp.arange(c)) < n_valid
        psi = jnp.where(valid[:, None, None], psi, 0.0).reshape(c * l, -1)
        return xc_new, acc + psi.T @ psi

    return lax.fori_loop(0, nch, body, (x, acc))


@partial(jax.jit, static_argnames=("c2", "q"))
def ls_lyap_segment(x, acc, x_end, u_buf, y_buf, n_valid, a_mat, c_mat, *, c2: int, q: int):
    """Like :func:`ls_segment` but accumulates only ``T_r = sum_k xi_r[k] [u[k]; y_r[k]]^T``.

    ``acc`` is ``(l, m n + n, m + 1)``; ``x_end`` (``(l, m n + n)``) receives the regressor
    state at sample ``n_valid`` (the end of the record when this is the last segment).  The
    regressor Gram ``sum_k xi xi^T`` then follows from a discrete Lyapunov equation
    (:func:`ls_assemble`), so the cost is ``l (m n + n)(m + 1)`` per sample instead of
    ``l p^2``.
    """
    m = u_buf.shape[1]
    l = y_buf.shape[1]
    c = c2 * q
    tables = _ls_tables(a_mat, c_mat, c2, q)
    nch = (n_valid + c - 1) // c

    def body(ci, carry):
        xc, acc, x_end = carry
        start = ci * c
        uc = lax.dynamic_slice_in_dim(u_buf, start, c)
        yc = lax.dynamic_slice_in_dim(y_buf, start, c)
        xi, xc_new = _chunk_states(xc, uc, tables, m, l, c2, q)
        valid = (start + jnp.arange(c)) < n_valid
        xi_m = jnp.where(valid[:, None, None], xi, 0.0)
        uext = jnp.concatenate([jnp.broadcast_to(uc[:, None, :], (c, l, m)), yc[:, :, None]], 2)
        acc = acc + jnp.einsum("crk,cra->rka", xi_m, uext)
        idx = n_valid - start
        inside = (idx >= 0) & (idx < c)
        x_end = jnp.where(inside, xi[jnp.clip(idx, 0, c - 1)], x_end)
        return xc_new, acc, x_end

    xc, acc, x_end = lax.fori_loop(0, nch, body, (x, acc, x_end))
    x_end = jnp.where(n_valid % c == 0, _carry_as_xi(xc, m, l), x_end)
    return xc, acc, x_end


@jax.jit
def ls_assemble(acc, x_end, lag0, a_mat, c_mat):
    """Normal matrix ``[Phi, y]^T [Phi, y]`` (as :func:`ls_segment`) from the Lyapunov sums.

    With ``xi_r[k+1] = F xi_r[k] + G_r u[k]`` (``F = I_{m+1} (x) A^T``, ``G_r`` puts
    ``C[r]^T`` in each input block), ``P_r = sum_{k<N} xi_r xi_r^T`` solves
    ``P - F P F^T = xi_r[0] xi_r[0]^T - xi_r[N] xi_r[N]^T + F S_r G_r^T + G_r S_r^T F^T
    + G_r R_uu G_r^T``, ``S_r = sum_k xi_r[k] u[k]^T``.  ``lag0 = sum_k w w^T`` (``w = [u; y]``,
    the whole record).  Requires ``1 - lambda_i lambda_j`` away from zero (checked by caller).
    """
    n = a_mat.shape[0]
    l, k1, m1 = acc.shape
    m = m1 - 1
    mn = m * n
    p0 = mn + l * m
    p = p0 + n
    ruu = lag0[:m, :m]
    ruy = lag0[:m, m:]
    ryy = lag0[m:, m:]
    kmat = jnp.eye(n * n) - jnp.kron(a_mat.T, a_mat.T)
    at = a_mat.T
    out = jnp.zeros((p + 1, p + 1))
    qbs = []
    for r in range(l):
        s_r = acc[r, :, :m]  # (k1, m)
        fs = jnp.einsum("ij,ajk->aik", at, s_r.reshape(m + 1, n, m)).reshape(k1, m)
        cr = c_mat[r]
        fsg = jnp.concatenate([jnp.einsum("xa,j->xaj", fs, cr).reshape(k1, mn),
                               jnp.zeros((k1, n))], axis=1)
        grg = jnp.zeros((k1, k1)).at[:mn, :mn].set(
            jnp.einsum("ab,i,j->aibj", ruu, cr, cr).reshape(mn, mn))
        xi0 = jnp.zeros(k1).at[mn:].set(cr)
        xin = x_end[r]
        qm = jnp.outer(xi0, xi0) - jnp.outer(xin, xin) + fsg + fsg.T + grg
        qbs.append(qm)
        # cross terms with the D block of output r
        cols = slice(mn + r * m, mn + (r + 1) * m)
        out = out.at[:mn, cols].set(s_r[:mn]).at[cols, p0:p].set(s_r[mn:].T)
        out = out.at[cols, cols].set(ruu)
        out = out.at[cols, p].set(ruy[:, r])
    # one linear solve (one LAPACK call) for all outputs: P_r - A^T P_r A = Q_r, summed over r
    qsum = sum(qbs)
    qb = qsum.reshape(m + 1, n, m + 1, n).transpose(0, 2, 1, 3).reshape(-1, n * n)
    pb = jnp.linalg.solve(kmat, qb.T).T
    pr_sum = pb.reshape(m + 1, m + 1, n, n).transpose(0, 2, 1, 3).reshape(k1, k1)
    out = out.at[:mn, :mn].set(pr_sum[:mn, :mn])
    out = out.at[:mn, p0:p].set(pr_sum[:mn, mn:])
    out = out.at[p0:p, p0:p].set(pr_sum[mn:, mn:])
    hy = acc[:, :, m].sum(axis=0)
    out = out.at[:mn, p].set(hy[:mn]).at[p0:p, p].set(hy[mn:])
    out = out.at[p, p].set(jnp.trace(ryy))
    upper = jnp.triu(out)
    return upper + jnp.triu(out, 1).T
