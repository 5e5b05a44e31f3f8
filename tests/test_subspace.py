"""Tests of lpvjax.subspace: structured Gram, NumPy oracle, recovery of known systems, errors."""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

import lpvjax  # noqa: F401  (float64)
from lpvjax import _gram
from lpvjax import subspace as S
from lpvjax.subspace import (
    SubspaceError,
    SubspaceResult,
    SubspaceWarning,
    block_hankel_gram,
    choose_order,
    identify,
)

PROBLEM = Path(__file__).resolve().parents[1].parent / "shared" / "bench" / "subspace_problem.py"


# ---------------------------------------------------------------------------------------------
# helpers: simulation and a plain NumPy oracle (explicit Hankel, QR, VODM/MOESP formulas)
# ---------------------------------------------------------------------------------------------


def simulate(a, b, c, d, u, x0=None):
    n = a.shape[0]
    x = np.zeros(n) if x0 is None else np.array(x0, float)
    y = np.empty((u.shape[0], c.shape[0]))
    for k in range(u.shape[0]):
        y[k] = c @ x + d @ u[k]
        x = a @ x + b @ u[k]
    return y


def make_system(lams, m, l, seed):
    rng = np.random.default_rng(seed)
    n = len(lams)
    t = rng.standard_normal((n, n)) + 3 * np.eye(n)
    a = t @ np.diag(lams) @ np.linalg.inv(t)
    b = rng.standard_normal((n, m))
    c = rng.standard_normal((l, n))
    d = rng.standard_normal((l, m))
    return a, b, c, d


def hankel(x, b, j):
    return np.vstack([x[p:p + j].T for p in range(b)])


def explicit_gram(us, ys, i):
    b = 2 * i
    g = 0.0
    for u, y in zip(us, ys):
        j = u.shape[0] - b + 1
        h = np.vstack([hankel(u, b, j), hankel(y, b, j)])
        g = g + h @ h.T
    return g


def oracle(u, y, i, n, method):
    """Textbook implementation: explicit block Hankel, numpy QR, Van Overschee-De Moor steps."""
    nn, m = u.shape
    l = y.shape[1]
    b = 2 * i
    j = nn - b + 1
    su = np.sqrt((u ** 2).mean(0))
    sy = np.sqrt((y ** 2).mean(0))
    h = np.vstack([hankel(u / su, b, j), hankel(y / sy, b, j)]) / np.sqrt(j)
    r = np.linalg.qr(h.T, mode="r").T  # lower triangular, rows [U_p; U_f; Y_p; Y_f]
    mi = m * i
    yf = (2 * m + l) * i
    rf = r[yf:]
    rp = np.vstack([r[:mi], r[2 * mi:yf]])
    ru = r[mi:2 * mi, :2 * mi]

    def perp(x):
        xu = x[:, :2 * mi]
        xu = xu - (xu @ np.linalg.pinv(ru)) @ ru
        return np.hstack([xu, x[:, 2 * mi:]])

    ob = perp(rf) @ np.linalg.pinv(perp(rp)) @ rp  # oblique projection Y_f /_{U_f} W_p
    uu, s, _ = np.linalg.svd(perp(ob))  # O_i Pi_{U_f^perp}
    gam = uu[:, :n] * np.sqrt(s[:n])
    if method == "moesp":
        a = np.linalg.lstsq(gam[:-l], gam[l:], rcond=None)[0]
        c = gam[:l]
    else:
        kk = yf + l
        rhs = np.vstack([
            np.hstack([np.linalg.pinv(gam) @ r[yf:, :yf], np.zeros((n, l))]),
            r[mi:2 * mi, :kk],
        ])
        lhs = np.vstack([np.linalg.pinv(gam[:-l]) @ r[yf + l:, :kk], r[yf:yf + l, :kk]])
        sol = lhs @ np.linalg.pinv(rhs)
        a, c = sol[:n, :n], sol[n:, :n]
    c = c * sy[:, None]
    # B, D, x0: least squares on explicitly simulated unit-input regressors
    st = np.zeros((m, n, n))  # state for B = e_bb e_a^T
    o = c.copy()
    rows = []
    for k in range(nn):
        resp = st @ c.T  # (m, n, l)
        for q in range(l):
            rows.append(np.concatenate([resp[:, :, q].ravel(), np.kron(np.eye(l)[q], u[k]), o[q]]))
        st = st @ a.T + u[k][:, None, None] * np.eye(n)[None]
        o = o @ a
    phi = np.array(rows)
    theta = np.linalg.lstsq(phi, y.ravel(), rcond=None)[0]
    bm = theta[: m * n].reshape(m, n).T
    dm = theta[m * n: m * n + l * m].reshape(l, m)
    x0 = theta[m * n + l * m:]
    return dict(A=a, B=bm, C=c, D=dm, x0=x0, sv=s)


def markov(a, b, c, d, k=6):
    out = [d]
    p = np.eye(a.shape[0])
    for _ in range(k):
        out.append(c @ p @ b)
        p = a @ p
    return np.stack(out)


def free_response(a, c, x0, k=10):
    out, x = [], np.array(x0)
    for _ in range(k):
        out.append(c @ x)
        x = a @ x
    return np.array(out)


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def load_problem():
    if not PROBLEM.exists():
        pytest.skip(f"{PROBLEM} not present")
    spec = importlib.util.spec_from_file_location("subspace_problem", PROBLEM)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make


def _small_problem(m, l, lams, seed):
    a, b, c, d = make_system(lams, m=m, l=l, seed=seed)
    rng = np.random.default_rng(seed + 1)
    u = rng.standard_normal((500, m))
    x0 = rng.standard_normal(len(lams))
    y = simulate(a, b, c, d, u, x0=x0) + 0.05 * rng.standard_normal((500, l))
    return u, y, (a, b, c, d)


@pytest.fixture(scope="module")
def small_data():
    return _small_problem(2, 1, [0.8, 0.5], seed=1)


# ---------------------------------------------------------------------------------------------
# structured Gram
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gemm_rows", [1, 5, 128])
@pytest.mark.parametrize("n_samples", [157, 160, 1003])
def test_structured_gram_equals_explicit(n_samples, gemm_rows, monkeypatch):
    """Every block plan of the lag kernel (one-sample blocks, blocks shorter than the
    ``b = 6`` lags with three shifts, and ``s = b``) gives the explicit Gram."""
    monkeypatch.setattr(_gram, "GEMM_ROWS", gemm_rows)
    assert _gram.block_plan(6, 4) == {1: (1, 5), 5: (2, 3), 128: (6, 1)}[gemm_rows]
    rng = np.random.default_rng(n_samples)
    u = rng.standard_normal((n_samples, 2)) + 0.3
    y = rng.standard_normal((n_samples, 2))
    want = explicit_gram([u], [y], 3)
    got = block_hankel_gram(u, y, block_rows=3)
    assert got.shape == want.shape
    assert rel(got, want) < 1e-10
    # many small segments and chunks: exercises the overlap / padding / tail logic
    monkeypatch.setattr(_gram, "SEG_SAMPLES", 96)
    monkeypatch.setattr(_gram, "CHUNK_BLOCKS", 2)
    got2 = block_hankel_gram(u, y, block_rows=3)
    assert rel(got2, want) < 1e-10


def test_gram_of_two_experiments_is_the_sum():
    rng = np.random.default_rng(5)
    u1, y1 = rng.standard_normal((300, 3)), rng.standard_normal((300, 1))
    u2, y2 = rng.standard_normal((211, 3)), rng.standard_normal((211, 1))
    g12 = block_hankel_gram([u1, u2], [y1, y2], block_rows=4)
    g1 = block_hankel_gram(u1, y1, block_rows=4)
    g2 = block_hankel_gram(u2, y2, block_rows=4)
    assert rel(g12, g1 + g2) < 1e-12
    assert rel(g12, explicit_gram([u1, u2], [y1, y2], 4)) < 1e-10
    # and it is not the Gram of the concatenated record (the seam columns are absent)
    gcat = block_hankel_gram(np.vstack([u1, u2]), np.vstack([y1, y2]), block_rows=4)
    assert rel(gcat, g12) > 1e-6


# ---------------------------------------------------------------------------------------------
# oracle agreement
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["n4sid", "moesp"])
@pytest.mark.parametrize("m, l, lams", [(2, 1, [0.8, 0.5]), (2, 2, [0.9, 0.6, -0.4])])
def test_matches_numpy_oracle(method, m, l, lams):
    u, y, _ = _small_problem(m, l, lams, seed=1)
    i, n = 4, len(lams)
    ref = oracle(u, y, i, n, method)
    res = identify(u, y, order=n, block_rows=i, method=method)
    assert isinstance(res, SubspaceResult)
    assert res.A.shape == (n, n) and res.B.shape == (n, m) and res.C.shape == (l, n)
    assert res.D.shape == (l, m) and res.x0.shape == (1, n)
    assert res.order == n and res.block_rows == i and res.method == method
    assert rel(res.singular_values, ref["sv"][: i * l]) < 1e-8
    ev = np.sort_complex(np.linalg.eigvals(np.asarray(res.A)))
    ev_ref = np.sort_complex(np.linalg.eigvals(ref["A"]))
    assert np.max(np.abs(ev - ev_ref)) < 1e-8
    got = markov(*(np.asarray(v) for v in (res.A, res.B, res.C, res.D)))
    want = markov(ref["A"], ref["B"], ref["C"], ref["D"])
    assert rel(got, want) < 1e-8
    fr = free_response(np.asarray(res.A), np.asarray(res.C), np.asarray(res.x0[0]))
    fr_ref = free_response(ref["A"], ref["C"], ref["x0"])
    assert rel(fr, fr_ref) < 1e-8


def test_ac_on_the_columns_past_uf_equals_the_full_regression():
    """N4SID's [X_i; U_f] regression: dropping U_f's triangle gives the same A, C."""
    u, y, _ = _small_problem(3, 2, [0.95, 0.7, -0.3], seed=4)
    i = 6
    proj = S.projection(u, y, block_rows=i)
    assert proj.cholesky
    for n in (1, 2, 3):
        kw = dict(n=n, i=i, m=3, l=2, method="n4sid")
        a_fast, c_fast = S._ac(proj.lfac, proj.uvec, proj.sv, triangular_uf=True, **kw)
        a_full, c_full = S._ac(proj.lfac, proj.uvec, proj.sv, triangular_uf=False, **kw)
        assert rel(a_fast, a_full) < 1e-10 and rel(c_fast, c_full) < 1e-10


def test_methods_agree_with_slicot_when_available():
    ctrlsys = pytest.importorskip("ctrlsys")
    a, b, c, d = make_system([0.9, 0.6, 0.3], m=2, l=2, seed=7)
    rng = np.random.default_rng(8)
    u = rng.standard_normal((3000, 2))
    y = simulate(a, b, c, d, u) + 0.1 * rng.standard_normal((3000, 2))
    u = u / np.sqrt((u ** 2).mean(0))  # unit RMS: lpvjax's scaling is then the identity
    y = y / np.sqrt((y ** 2).mean(0))
    i, n = 5, 3
    _, r, sv, _, info = ctrlsys.ib01ad("N", "C", "N", "O", "N", "N", i, 2, 2,
                                       np.asfortranarray(u), np.asfortranarray(y), 0.0, -1.0)
    assert info == 0
    out = ctrlsys.ib01bd("N", "C", "N", i, n, 2, 2, 3000, r, 0.0)
    res = identify(u, y, order=n, block_rows=i)
    j = 3000 - 2 * i + 1
    assert rel(np.asarray(res.singular_values) * np.sqrt(j), sv[: 2 * i]) < 1e-7
    ev = np.sort_complex(np.linalg.eigvals(np.asarray(res.A)))
    assert np.max(np.abs(ev - np.sort_complex(np.linalg.eigvals(out[0])))) < 1e-8


# ---------------------------------------------------------------------------------------------
# known systems
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def known_system_data():
    lams = [0.5, 0.9, 0.99]
    a, b, c, d = make_system(lams, m=2, l=1, seed=11)
    rng = np.random.default_rng(12)
    u = rng.standard_normal((20_000, 2))
    y = simulate(a, b, c, d, u) + 1e-4 * rng.standard_normal((20_000, 1))
    return u, y, lams, (a, b, c, d)


@pytest.mark.parametrize("method", ["n4sid", "moesp"])
def test_recovers_known_eigenvalues(known_system_data, method):
    u, y, lams, (a, b, c, d) = known_system_data
    res = identify(u, y, method=method)  # order by the largest singular-value gap
    assert res.order == 3
    ev = np.sort(np.linalg.eigvals(np.asarray(res.A)).real)
    assert np.max(np.abs(ev - np.array(lams))) < 1e-3
    got = markov(*(np.asarray(v) for v in (res.A, res.B, res.C, res.D)), k=20)
    assert rel(got, markov(a, b, c, d, k=20)) < 1e-2


def test_several_experiments_together():
    lams = [0.9, 0.99]
    a, b, c, d = make_system(lams, m=2, l=1, seed=21)
    rng = np.random.default_rng(22)
    us, ys, yc, x0s = [], [], [], [[1.0, -2.0], [-0.5, 0.7]]
    for n_e, x0 in zip([9000, 6000], x0s):
        u = rng.standard_normal((n_e, 2))
        clean = simulate(a, b, c, d, u, x0=x0)
        us.append(u)
        yc.append(clean)
        ys.append(clean + 1e-4 * rng.standard_normal(clean.shape))
    res = identify(us, ys, order=2)
    assert res.x0.shape == (2, 2)
    ev = np.sort(np.linalg.eigvals(np.asarray(res.A)).real)
    assert np.max(np.abs(ev - np.array(lams))) < 1e-3
    am, bm, cm, dm = (np.asarray(v) for v in (res.A, res.B, res.C, res.D))
    for e in range(2):
        ysim = simulate(am, bm, cm, dm, us[e], x0=np.asarray(res.x0[e]))
        assert np.sqrt(np.mean((ysim - yc[e]) ** 2)) < 1e-3 * np.sqrt(np.mean(yc[e] ** 2))
        # the initial-state response is recovered, not just the input response
        fr = free_response(am, cm, np.asarray(res.x0[e]), k=50)
        assert rel(fr, free_response(a, c, np.array(x0s[e]), k=50)) < 1e-2


def test_battery_like_problem():
    make = load_problem()
    data, meta = make(20_000)
    u, y = data["mu"], data["y"]
    for method in ("n4sid", "moesp"):
        res = identify(u, y, block_rows=10, method=method)
        assert res.order == 2
        ev = np.sort(np.linalg.eigvals(np.asarray(res.A)).real)
        assert np.max(np.abs(ev - np.array([0.9, 0.99]))) < 1e-3
    am, bm, cm, dm = (np.asarray(v) for v in (res.A, res.B, res.C, res.D))
    ysim = simulate(am, bm, cm, dm, u, x0=np.asarray(res.x0[0]))[:, 0]
    # open-loop simulation error well below the 1e-4 V measurement noise
    assert np.sqrt(np.mean((ysim - data["y_clean"]) ** 2)) < 5e-5


def test_noise_free_data_use_qr_fallback():
    a, b, c, d = make_system([0.9, 0.5], m=2, l=1, seed=31)
    rng = np.random.default_rng(32)
    u = rng.standard_normal((3000, 2))
    y = simulate(a, b, c, d, u)
    with pytest.warns(SubspaceWarning, match="Cholesky"):
        res = identify(u, y, block_rows=5)
    assert res.order == 2
    ev = np.sort(np.linalg.eigvals(np.asarray(res.A)).real)
    assert np.max(np.abs(ev - np.array([0.5, 0.9]))) < 1e-8
    assert rel(markov(*(np.asarray(v) for v in (res.A, res.B, res.C, res.D))),
               markov(a, b, c, d)) < 1e-7


# ---------------------------------------------------------------------------------------------
# internals: normal equations (Lyapunov shortcut vs direct accumulation vs explicit)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seg", [1 << 16, 1024])
def test_regressor_normal_equations(seg, monkeypatch):
    import jax.numpy as jnp

    monkeypatch.setattr(_gram, "SEG_SAMPLES", seg)
    rng = np.random.default_rng(41)
    n_e, m, l, n = 2500, 3, 2, 3
    u = rng.standard_normal((n_e, m))
    y = rng.standard_normal((n_e, l))
    a = np.diag([0.6, 0.9, 0.97])
    a[0, 2] = 0.2
    c = rng.standard_normal((l, n))
    w = np.hstack([u, y])
    lag0 = jnp.asarray(w.T @ w)
    direct = S._ls_normal(u, y, lag0, jnp.asarray(a), jnp.asarray(c), lyap=False)
    lyap = S._ls_normal(u, y, lag0, jnp.asarray(a), jnp.asarray(c), lyap=True)
    r = np.zeros((m, l, n))
    o = c.copy()
    rows = []
    for k in range(n_e):
        for q in range(l):
            rows.append(np.concatenate([r[:, q, :].ravel(), np.kron(np.eye(l)[q], u[k]), o[q],
                                        [y[k, q]]]))
        r = r @ a + u[k][:, None, None] * c[None]
        o = o @ a
    psi = np.array(rows)
    want = psi.T @ psi
    assert rel(direct, want) < 1e-12
    assert rel(lyap, want) < 1e-10


def test_no_recompilation_for_same_shape(small_data):
    u, y, _ = small_data
    identify(u, y, order=2, block_rows=4)
    fns = [_gram.lag_segment, _gram.experiment_gram, _gram.ls_lyap_segment, _gram.ls_assemble,
           S._factor, S._project_svd, S._ac]
    sizes = [f._cache_size() for f in fns]
    identify(u * 2.0, y + 1.0, order=2, block_rows=4)
    identify(u[:480], y[:480], order=2, block_rows=4)
    assert [f._cache_size() for f in fns] == sizes


class CompileCounter:
    """Names of all XLA backend compilations (jitted stages *and* eager ops) while active."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __enter__(self):
        import jax

        self.names = []
        jax.monitoring.register_event_duration_secs_listener(self._record)
        return self

    def _record(self, event, duration, **kwargs):
        if event == self.EVENT:
            self.names.append(kwargs.get("fun_name", "?"))

    def __exit__(self, *exc):
        import jax

        jax.monitoring.unregister_event_duration_listener(self._record)
        return False


def test_compile_counter_sees_compilations():
    """Guard: if JAX renamed the event, the no-recompilation test below would pass vacuously."""
    import jax

    with CompileCounter() as cc:
        jax.jit(lambda x: x * 3.0 + 1.0)(np.zeros(7))
    assert len(cc.names) >= 1


def _records(lengths, seed, noise=0.05):
    """Noisy records of a 2-state, 2-input, 1-output system, one per length."""
    a, b, c, d = make_system([0.8, 0.5], m=2, l=1, seed=seed)
    rng = np.random.default_rng(seed + 1)
    us = [rng.standard_normal((n, 2)) for n in lengths]
    ys = [simulate(a, b, c, d, u, x0=rng.standard_normal(2))
          + noise * rng.standard_normal((len(u), 1)) for u in us]
    return us, ys


@pytest.mark.parametrize("path", ["default", "small_segments", "direct_ls", "qr_fallback"])
def test_no_recompilation_for_new_record_length(path, monkeypatch):
    """A record of another length (or several of them) reuses every compiled kernel.

    The lengths cross powers of two and segment boundaries (the old bucketed plan recompiled
    there); ``small_segments`` makes them span several segments with a padded tail.
    """
    if path in ("small_segments", "direct_ls"):
        monkeypatch.setattr(_gram, "SEG_SAMPLES", 256)
        monkeypatch.setattr(_gram, "CHUNK_BLOCKS", 4)
        monkeypatch.setattr(_gram, "GEMM_ROWS", 5)  # blocks shorter than b, three shifts
        monkeypatch.setattr(_gram, "LS_SUB", 8)
        monkeypatch.setattr(_gram, "LS_SUBS", 4)
    if path == "direct_ls":
        monkeypatch.setattr(S, "_LYAP_MARGIN", 2.0)  # |1 - lam_i lam_j| < 2: direct kernel
    if path == "qr_fallback":
        monkeypatch.setattr(_gram, "QR_CHUNK", 64)
        factor = S._factor

        # force the chunked-QR fallback (noise-free data fail Cholesky only by rounding luck)
        def failed_cholesky(*args, **kwargs):
            gp, lfac, pe, rms = factor(*args, **kwargs)
            return gp, np.full(lfac.shape, np.nan), pe, rms

        monkeypatch.setattr(S, "_factor", failed_cholesky)
    spied = {"direct_ls": "ls_segment", "qr_fallback": "qr_segment"}.get(path)
    n_spied = []
    if spied is not None:  # make sure the path under test is really taken
        kernel = getattr(_gram, spied)

        def spy(*args, **kwargs):
            n_spied.append(1)
            return kernel(*args, **kwargs)

        monkeypatch.setattr(_gram, spied, spy)
    calls = [[500], [1100], [300, 2100], [777]]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SubspaceWarning)
        for k, lengths in enumerate(calls):
            us, ys = _records(lengths, seed=60 + k)
            with CompileCounter() as cc:
                res = identify(us if len(us) > 1 else us[0], ys if len(ys) > 1 else ys[0],
                               order=2, block_rows=4)
            ev = np.sort(np.linalg.eigvals(np.asarray(res.A)).real)
            assert np.max(np.abs(ev - np.array([0.5, 0.8]))) < 0.05
            assert res.x0.shape == (len(lengths), 2)
            if k == 0:
                continue  # warm-up: compiles whatever earlier tests did not
            assert cc.names == [], f"N={lengths} recompiled: {cc.names}"
    fallback = [w for w in caught if issubclass(w.category, SubspaceWarning)]
    assert len(fallback) == (len(calls) if path == "qr_fallback" else 0)
    assert (len(n_spied) > 0) == (spied is not None)


# ---------------------------------------------------------------------------------------------
# order selection
# ---------------------------------------------------------------------------------------------


def test_choose_order_rules():
    s = np.array([10.0, 3.0, 1e-3, 8e-4, 7e-4])
    assert choose_order(s) == 2
    assert choose_order(s, rule="threshold", threshold=1e-2) == 2
    assert choose_order(s, rule="threshold", threshold=1e-5) == 4  # clipped to len - 1
    assert choose_order(s, max_order=1) == 1
    with pytest.raises(SubspaceError, match="not known"):
        choose_order(s, rule="aic")
    with pytest.raises(SubspaceError, match="all singular values are zero"):
        choose_order(np.zeros(4))


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------


def test_too_few_samples_names_minimum_and_fix():
    rng = np.random.default_rng(0)
    u, y = rng.standard_normal((300, 20)), rng.standard_normal((300, 1))
    with pytest.raises(SubspaceError) as exc:
        identify(u, y, block_rows=10)
    msg = str(exc.value)
    assert "too few samples" in msg and "block_rows=10" in msg
    assert "N >= 2 * block_rows * (m + l + 1) - 1 = 439" in msg
    assert "use block_rows <= 6" in msg
    assert isinstance(exc.value, ValueError)


def test_order_too_large():
    rng = np.random.default_rng(0)
    u, y = rng.standard_normal((1000, 2)), rng.standard_normal((1000, 1))
    pat = r"order=12 is too large for block_rows=10.*<= \(block_rows - 1\) \* l = 9.*at least 13"
    with pytest.raises(SubspaceError, match=pat):
        identify(u, y, order=12, block_rows=10)
    with pytest.raises(SubspaceError, match="order=0"):
        identify(u, y, order=0)
    with pytest.raises(SubspaceError, match="block_rows=1"):
        identify(u, y, block_rows=1)


def test_nonfinite_data_named_by_experiment_column_sample():
    rng = np.random.default_rng(0)
    u1, y1 = rng.standard_normal((400, 2)), rng.standard_normal((400, 1))
    u2, y2 = rng.standard_normal((400, 2)), rng.standard_normal((400, 1))
    u2[123, 1] = np.nan
    u2[200, 0] = np.nan
    pat = r"inputs\[1\] \(experiment 1\) column 1 .*nan.* sample 123"
    with pytest.raises(SubspaceError, match=pat):
        identify([u1, u2], [y1, y2], block_rows=3)
    y1[77, 0] = np.inf
    with pytest.raises(SubspaceError, match=r"outputs column 0 .*inf.* sample 77"):
        identify(u1, y1, block_rows=3)


def test_not_persistently_exciting_names_collinear_inputs():
    rng = np.random.default_rng(0)
    u = rng.standard_normal((2000, 3))
    u[:, 2] = 2.0 * u[:, 0]
    y = rng.standard_normal((2000, 1))
    with pytest.raises(SubspaceError) as exc:
        identify(u, y, block_rows=4)
    msg = str(exc.value)
    assert "not persistently exciting" in msg and "condition number" in msg
    assert "column(s) 0 (weight" in msg and "2 (weight" in msg and "1 (weight" not in msg
    z = u.copy()
    z[:, 1] = 0.0
    with pytest.raises(SubspaceError, match="input column 1 is identically zero"):
        identify(z, y, block_rows=4)


def test_shape_errors():
    rng = np.random.default_rng(0)
    u, y = rng.standard_normal((500, 2)), rng.standard_normal((499, 1))
    with pytest.raises(SubspaceError, match="500 samples but outputs has 499"):
        identify(u, y)
    with pytest.raises(SubspaceError, match="both be arrays"):
        identify([u], y[:500])
    with pytest.raises(SubspaceError, match="2 input arrays but 1 output"):
        identify([u, u], [y])
    with pytest.raises(SubspaceError, match=r"inputs\[1\] has 3 columns but inputs\[0\] has 2"):
        identify([u[:499], rng.standard_normal((500, 3))], [y, rng.standard_normal((500, 1))])
    with pytest.raises(SubspaceError, match="method='bogus'"):
        identify(u[:499], y, method="bogus")
    with pytest.raises(SubspaceError, match="must be 2-D"):
        identify(np.zeros((10, 2, 2)), y)


def test_nan_inside_core_is_reported(small_data, monkeypatch):
    import jax.numpy as jnp

    u, y, _ = small_data

    def broken(lfac, **kw):
        return jnp.full((4,), jnp.nan), jnp.zeros((4, 4))

    monkeypatch.setattr(S, "_project_svd", broken)
    with pytest.raises(SubspaceError, match="non-finite.*likely|non-finite.*numerically broken"):
        identify(u, y, order=2, block_rows=4)


def test_accepts_jax_and_1d_arrays_and_is_a_pytree(small_data):
    import jax
    import jax.numpy as jnp

    u, y, _ = small_data
    ref = identify(u, y, order=2, block_rows=4)
    res = identify(jnp.asarray(u), jnp.asarray(y[:, 0]), order=2, block_rows=4)  # 1-D output
    assert rel(markov(*(np.asarray(v) for v in (res.A, res.B, res.C, res.D))),
               markov(*(np.asarray(v) for v in (ref.A, ref.B, ref.C, ref.D)))) < 1e-12
    leaves = jax.tree_util.tree_leaves(res)
    assert len(leaves) == 6 and all(leaf.dtype == jnp.float64 for leaf in leaves)
    # order by threshold on normalised singular values
    sv = np.asarray(ref.singular_values)
    thr = identify(u, y, block_rows=4, order_rule="threshold", threshold=0.5 * sv[1] / sv[0])
    assert thr.order == 2
    # over-fitting this noisy 2-state record with 3 states gives an unstable spurious pole
    with pytest.raises(SubspaceError, match="unstable .*spectral radius"):
        identify(u, y, order=3, block_rows=4)


def test_noise_floor_order_rule():
    # a dominant first value, a weaker but clear second mode, then a flat noise floor
    sv = np.array([1.0, 0.1, 0.031, 0.0309, 0.0305, 0.030, 0.0299, 0.0297, 0.0296, 0.0295])
    assert choose_order(sv, rule="gap", max_order=4) == 1  # the largest gap stops at the first value
    assert choose_order(sv, rule="noise-floor", max_order=4) == 2
    assert choose_order(sv * 7.0, rule="noise-floor", max_order=4) == 2  # scale-free
    flat = np.full(10, 0.5)
    flat[0] = 1.0
    assert choose_order(flat, rule="noise-floor", max_order=4) == 1


@pytest.mark.parametrize("b,m,l", [(8, 3, 1), (6, 2, 2), (2, 1, 1)])
def test_core_order_by_slices_is_the_core_permutation(b, m, l):
    """``_to_core_order`` (slices and a concatenation) reorders like indexing with ``_perm_core``."""
    r = b * (m + l)
    x = np.random.default_rng(b + m + l).normal(size=(r, r + 1, r))
    perm = S._perm_core(b // 2, m, l)
    for axis in (0, 2):
        got = np.asarray(S._to_core_order(x, axis, b=b, m=m, l=l))
        np.testing.assert_array_equal(got, np.take(x, perm, axis=axis))
