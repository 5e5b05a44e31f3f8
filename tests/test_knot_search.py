"""The knot search against known truth (a resistance with a kink between two of the paper's knots), and the
reuse of the standard-form normal equations that it and the kinetics search rely on."""

import numpy as np
import pytest

from lpvjax._lti import lti_outputs
from lpvjax.errors import LpvjaxError
from lpvjax.knot_search import Record, search_knots
from lpvjax.scheduling import node_matrix, scheduling_input

KNOTS = np.round(np.arange(0.1, 0.85, 0.1), 10)  # the paper's knots (0.1 ... 0.8)
TAU_S, DT_S, CAPACITY_AH = 40.0, 1.0, 2.0
LAM = np.array([np.exp(-DT_S / TAU_S)])


def _record(kink: float | None, seed: int = 0, noise_v: float = 2e-4):
    """A 0.9 -> 0.12 SoC step test (discharge-heavy, with charge steps) of an order-1 RC cell whose R0
    rises below ``kink`` (a kink no knot of :data:`KNOTS` can follow); ``None``: R0 linear in SoC."""
    rng = np.random.default_rng(seed)
    levels = rng.choice([2.0, 1.0, 3.0, -1.0, -2.0, 0.0], size=2000, p=[0.25, 0.2, 0.15, 0.15, 0.1, 0.15])
    i = np.repeat(levels, rng.integers(5, 40, size=levels.size))
    z = 0.9 - np.cumsum(i) * DT_S / 3600.0 / CAPACITY_AH
    stop = int(np.argmax(z < 0.12)) or z.size
    i, z = i[:stop], z[:stop]
    knots = np.sort(np.append(KNOTS, kink)) if kink is not None else KNOTS
    nodes = np.append(knots, 1.0)
    r0 = 0.03 + 0.01 * nodes + (0.3 * np.maximum(kink - nodes, 0.0) if kink is not None else 0.0)
    r1 = np.full(nodes.size, 0.015)
    minv = np.linalg.inv(node_matrix(knots))
    d = -(minv @ r0)
    b = minv @ (r1 * (1.0 - LAM[0]))
    B = np.concatenate([b, b])[None, :]
    D = np.concatenate([d, d])[None, :]
    y = lti_outputs(np.diag(LAM), B, -np.ones((1, 1)), D, [scheduling_input(i, z, knots)])[0][:, 0]
    return Record(i, z, y + noise_v * rng.standard_normal(y.size))


def _search(records, **kw):
    return search_knots({25.0: records}, {25.0: LAM}, KNOTS, {25.0: KNOTS}, {25.0: (0.125, 0.9)}, **kw)


def test_the_knot_where_the_resistance_bends_is_added_and_the_fit_reaches_the_noise():
    rec = _record(kink=0.45)
    found = _search([rec])
    assert found.added[0] == pytest.approx(0.45), found.lines
    assert 0.45 in found.knots.tolist() and np.any(np.isclose(found.used[25.0], 0.45))
    assert found.lines[0].startswith("knot 0.45:") and found.lines[0].endswith("added")
    # with the knot the fit is at the noise floor (2e-4 V): the residual is the noise
    sse = found.fits[25.0].sse
    assert sse / rec.y.size < 1.3 * 2e-4**2, (sse / rec.y.size, found.lines)


def test_no_knot_is_added_where_the_paper_knots_already_fit():
    found = _search([_record(kink=None, seed=1)])
    assert found.added == () and found.fits == {} and found.knots.tolist() == KNOTS.tolist(), found.lines
    assert found.lines and found.lines[-1].endswith("not added")


def test_max_added_and_bad_settings():
    rec = _record(kink=0.45)
    assert _search([rec], max_added=0).added == ()
    with pytest.raises(LpvjaxError, match="max_added"):
        _search([rec], max_added=-1)
    with pytest.raises(LpvjaxError, match="criterion_margin"):
        _search([rec], criterion_margin=float("nan"))
    with pytest.raises(LpvjaxError, match="lam has temperatures"):
        search_knots({25.0: [rec]}, {5.0: LAM}, KNOTS, {25.0: KNOTS}, {25.0: (0.125, 0.9)})
    with pytest.raises(LpvjaxError, match="record 0 at 25 degC"):
        _search([Record(rec.current_a, rec.z[:-1], rec.y)])
    with pytest.raises(LpvjaxError, match=r"eigenvalues in \(0, 1\)"):
        search_knots({25.0: [rec]}, {25.0: np.array([1.2])}, KNOTS, {25.0: KNOTS}, {25.0: (0.125, 0.9)})


def test_the_gram_of_every_channel_gives_the_same_fit_as_fit_standard_form():
    """The search takes each knot set's normal equations as a principal submatrix of those over
    every channel; the plain fit on that knot set is the oracle."""
    from lpvjax.knot_search import _Temperature
    from lpvjax.physical import fit_standard_form

    recs = [_record(kink=0.45, seed=2), _record(kink=0.45, seed=3)]
    lam = np.exp(-DT_S / np.array([15.0, 150.0]))
    state = _Temperature(recs, lam, [0.15, 0.25, 0.45, *KNOTS.tolist()])
    for knots in (KNOTS, np.sort(np.append(KNOTS, 0.45)), np.array([0.25, 0.5, 0.7])):
        got = state.fit(knots)
        want = fit_standard_form([(scheduling_input(r.current_a, r.z, knots), r.y) for r in recs], lam, knots)
        assert np.allclose(got.B, want.B, rtol=1e-8, atol=1e-12) and np.allclose(got.D, want.D, rtol=1e-8, atol=1e-12)
        assert np.allclose(got.x0, want.x0, rtol=1e-6, atol=1e-9) and got.sse == pytest.approx(want.sse, rel=1e-8)
        assert got.moved == want.moved


def test_branch_normals_reused_with_another_feedthrough_give_the_plain_fit():
    """The kinetics refits keep each test's branch blocks (lpvjax.physical.branch_normals) and change
    only the feed-through input; the plain fit on the same input is the oracle."""
    from lpvjax.physical import branch_normals, fit_standard_form

    recs = [_record(kink=0.45, seed=4), _record(kink=None, seed=5)]
    lam = np.exp(-DT_S / np.array([15.0, 150.0]))
    data = [(scheduling_input(r.current_a, r.z, KNOTS), r.y) for r in recs]
    normals = [branch_normals(mu, y, lam) for mu, y in data]
    for scale in (1.0, 0.7):  # e.g. an effective current for the series resistance
        feed = [scale * np.tanh(mu) for mu, _ in data]
        got = fit_standard_form(data, lam, KNOTS, feedthrough=feed, normals=normals)
        want = fit_standard_form(data, lam, KNOTS, feedthrough=feed)
        assert np.allclose(got.B, want.B, rtol=1e-9, atol=1e-13) and np.allclose(got.D, want.D, rtol=1e-9, atol=1e-13)
        assert np.allclose(got.x0, want.x0, rtol=1e-7, atol=1e-10) and got.sse == pytest.approx(want.sse, rel=1e-9)


def test_the_searchs_normals_on_the_chosen_knots_are_those_formed_on_them():
    """search_knots hands the Butler-Volmer search each record's branch blocks on the chosen knots, cut
    from its all-channel ones; branch_normals on those knots' own channels is the oracle, and the
    kinetics fit with either is the same."""
    from lpvjax.isothermal import IsothermalModel, Prepared
    from lpvjax.kinetics import identify_kinetics
    from lpvjax.physical import branch_normals

    recs = [_record(kink=0.45, seed=6), _record(kink=0.45, seed=7)]
    found = _search(recs)
    used = found.used[25.0]
    assert np.any(np.isclose(used, 0.45)), found.lines  # the chosen set is not the given one
    for rec, got in zip(recs, found.normals[25.0]):
        want = branch_normals(scheduling_input(rec.current_a, rec.z, used), rec.y, LAM)
        for name in ("phi_b", "xcol", "g_bb", "h_b", "g_bx", "gi", "h_x"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.shape == b.shape and np.allclose(a, b, rtol=1e-10, atol=1e-14 * np.abs(b).max()), name
        assert got.y_rest == pytest.approx(want.y_rest, rel=1e-10)
    fit = found.fits[25.0]
    model = IsothermalModel(25.0, DT_S, used, np.diag(LAM), fit.B, -np.ones((1, 1)), fit.D, "standard", np.ones(1), (), (0.1, 0.9))
    from lpvjax.data import make_test

    prepared = [Prepared(make_test(np.arange(r.z.size) * DT_S, r.current_a, 3.3 + r.y, temperature_c=25.0, initial_soc=0.9,
                                   capacity_ah=CAPACITY_AH), r.z, r.y, scheduling_input(r.current_a, r.z, used)) for r in recs]
    a = identify_kinetics({25.0: prepared}, {25.0: model}, fractions=(0.5,), min_gain=0.0)
    b = identify_kinetics({25.0: prepared}, {25.0: model}, fractions=(0.5,), min_gain=0.0, normals=found.normals)
    assert a.rms_mv[25.0] == pytest.approx(b.rms_mv[25.0], rel=1e-9) and a.fractions == b.fractions
    with pytest.raises(LpvjaxError, match="normal-equation blocks at 25 degC"):
        identify_kinetics({25.0: prepared}, {25.0: model}, normals={25.0: found.normals[25.0][:1]})


def test_a_rebuild_with_more_knots_equals_a_fresh_build_on_them():
    """The search's rebuild (more knots: the kept channels' filters and Gram blocks are copied,
    only the new ones formed) gives every record's blocks and the summed normal equations of a
    build made directly on the grown knot set, with two branches and two records."""
    from lpvjax.knot_search import _Temperature

    recs = [_record(kink=0.45, seed=11), _record(kink=0.55, seed=12)]
    lam = np.array([np.exp(-DT_S / 15.0), np.exp(-DT_S / 200.0)])
    grown = _Temperature(recs, lam, [0.2, 0.5, 0.8])
    grown._channels(np.array([0.35, 0.5, 0.65]))  # two new knots: a rebuild
    assert grown.keys == [0.2, 0.35, 0.5, 0.65, 0.8]
    fresh = _Temperature(recs, lam, grown.keys)
    for a, b in zip(grown.normals, fresh.normals):
        for name in ("phi_b", "g_bb", "h_b", "g_bx", "gi", "h_x"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.shape == y.shape and np.allclose(x, y, rtol=1e-12, atol=1e-12 * np.abs(y).max()), name
    assert np.allclose(grown.S, fresh.S, rtol=1e-12, atol=1e-12 * np.abs(fresh.S).max())
    assert np.allclose(grown.r, fresh.r, rtol=1e-12, atol=1e-12 * np.abs(fresh.r).max())
