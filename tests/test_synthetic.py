"""Tests of lpvjax.synthetic: the truth simulator, hidden effects, profiles, campaign."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

import lpvjax  # noqa: F401  (float64)
from lpvjax import synthetic as S
from lpvjax.campaign import load_campaign, save_campaign
from lpvjax.data import make_test, soc
from lpvjax.errors import DataError, LpvjaxError
from lpvjax.ocv import extract_ocv, make_ocv_table

Q = 2.3
RG, F, K0 = 8.314462618, 96485.33212, 273.15


def arr(ea, temp_c, tref_c=25.0):
    return math.exp(ea / RG * (1.0 / (temp_c + K0) - 1.0 / (tref_c + K0)))


def zoh_soc(t, i, z0, q=Q, eta=1.0):
    e = np.where(i < 0, eta, 1.0)
    return z0 - np.concatenate([[0.0], np.cumsum(e[:-1] * i[:-1] * np.diff(t))]) / (3600.0 * q)


@pytest.fixture(scope="module")
def a123():
    return S.a123_like_params()


@pytest.fixture(scope="module")
def campaign():
    t0 = time.perf_counter()
    c = S.make_campaign()
    return c, time.perf_counter() - t0


# --------------------------------------------------------------------------
# the plain RC model against hand-computed responses


def test_single_step_one_branch_uniform_and_nonuniform():
    p = S.make_cell_params(Q, 3.3, 0.010, (0.005,), (20.0,))
    cur = 2.3
    # uniform 1 s, rest for 10 samples, then a step
    t = np.arange(300.0)
    i = np.where(t >= 10.0, cur, 0.0)
    v, info = S.simulate_cell(p, t, i, temperature_c=25.0, initial_soc=0.5)
    on = t >= 10.0
    expected = 3.3 - 0.010 * cur - 0.005 * cur * (1.0 - np.exp(-(t[on] - 10.0) / 20.0))
    np.testing.assert_allclose(v[on], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v[~on], 3.3, rtol=0, atol=1e-15)
    np.testing.assert_allclose(info.branch_v[0, on], 0.005 * cur * (1 - np.exp(-(t[on] - 10.0) / 20.0)), atol=1e-12)
    # non-uniform sampling (0.05 .. 7 s)
    rng = np.random.default_rng(3)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 7.0, 400))])
    i = np.full_like(t, cur)
    v, _ = S.simulate_cell(p, t, i, temperature_c=25.0, initial_soc=0.8)
    np.testing.assert_allclose(v, 3.3 - 0.010 * cur - 0.005 * cur * (1 - np.exp(-t / 20.0)), rtol=0, atol=1e-12)


def test_two_branches_nonuniform():
    p = S.make_cell_params(Q, 3.25, 0.008, (0.003, 0.004), (12.0, 150.0))
    rng = np.random.default_rng(4)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.2, 4.0, 600))])
    cur = 4.6
    v, info = S.simulate_cell(p, t, np.full_like(t, cur), temperature_c=25.0, initial_soc=0.9)
    expected = 3.25 - 0.008 * cur - cur * (0.003 * (1 - np.exp(-t / 12.0)) + 0.004 * (1 - np.exp(-t / 150.0)))
    np.testing.assert_allclose(v, expected, rtol=0, atol=1e-12)
    assert info.branch_v.shape == (2, t.size)


def test_charge_and_discharge_resistances_are_used_correctly():
    # R0 and R1 differ by direction: [charge, discharge] (lpvjax's direction order)
    p = S.make_cell_params(Q, 3.3, (0.007, 0.010), ((0.002, 0.004),), (30.0,))
    cur, ts = 2.0, 100.0
    t = np.arange(300.0)
    i = np.where(t < ts, cur, np.where(t < 200.0, -cur, 0.0))
    v, _ = S.simulate_cell(p, t, i, temperature_c=25.0, initial_soc=0.5)
    v_ts = 0.004 * cur * (1 - np.exp(-ts / 30.0))
    d = t < ts
    np.testing.assert_allclose(v[d], 3.3 - 0.010 * cur - 0.004 * cur * (1 - np.exp(-t[d] / 30.0)), atol=1e-12)
    c = (t >= ts) & (t < 200.0)
    x = t[c] - ts
    branch = v_ts * np.exp(-x / 30.0) + 0.002 * (-cur) * (1 - np.exp(-x / 30.0))
    np.testing.assert_allclose(v[c], 3.3 + 0.007 * cur - branch, atol=1e-12)
    # rest after the charge: no ohmic term, the branch relaxes with tau
    r = t >= 200.0
    v_200 = v_ts * np.exp(-100 / 30.0) - 0.002 * cur * (1 - np.exp(-100 / 30.0))
    np.testing.assert_allclose(v[r], 3.3 - v_200 * np.exp(-(t[r] - 200.0) / 30.0), atol=1e-12)


def test_direction_rows_are_charge_then_discharge(a123):
    # one direction order in all of lpvjax: row 0 charge, row 1 discharge
    assert (S.CHARGE, S.DISCHARGE) == (0, 1)
    j = int(np.flatnonzero(np.isclose(a123.soc_knots, 0.5))[0])
    assert a123.r0_ohm[1, j] == pytest.approx(0.0100, rel=1e-12)  # discharge, 25 degC, mid SoC
    assert a123.r0_ohm[0, j] == pytest.approx(0.0095, rel=1e-12)  # charge
    tp = S.true_parameters(a123, 25.0, [0.5])
    model = S.true_model(a123, (25.0,))
    r0 = np.asarray(model.resistances(0.5, 25.0, 0)[0]), np.asarray(model.resistances(0.5, 25.0, 1)[0])
    np.testing.assert_allclose(r0, [tp.r0_charge_ohm[0], tp.r0_discharge_ohm[0]], rtol=1e-12)


def test_soc_dependent_r0_and_arrhenius(a123):
    # R0 linear in SoC, temperature-dependent with Ea; constant-current discharge
    knots = np.array([0.0, 1.0])
    p = S.make_cell_params(Q, 3.3, np.array([[0.03, 0.01], [0.02, 0.01]]), soc_knots=knots,
                           r0_ea_j_per_mol=30e3)
    t = np.arange(0.0, 3000.0, 2.0)
    i = np.full_like(t, 2.3)
    v, info = S.simulate_cell(p, t, i, temperature_c=0.0, initial_soc=0.9)
    z = zoh_soc(t, i, 0.9)
    np.testing.assert_allclose(info.soc, z, atol=1e-15)
    r0 = (0.02 + (0.01 - 0.02) * z) * arr(30e3, 0.0)
    np.testing.assert_allclose(v, 3.3 - r0 * 2.3, atol=1e-12)
    # the A123-like cell: first-sample drop equals R0(z0, T, dir) I; ratio at -5 degC
    tp25, tpm5 = S.true_parameters(a123, 25.0, [0.5]), S.true_parameters(a123, -5.0, [0.5])
    assert tp25.r0_discharge_ohm[0] == pytest.approx(0.010, rel=1e-12)
    assert 3.0 < tpm5.r0_discharge_ohm[0] / tp25.r0_discharge_ohm[0] < 4.0
    np.testing.assert_allclose(tp25.tau_s[:, 0], [15.0, 120.0], rtol=1e-12)
    for temp, cur in ((-5.0, 4.6), (35.0, -3.0)):
        t = np.arange(5.0)
        v, _ = S.simulate_cell(a123, t, np.full(5, cur), temperature_c=temp, initial_soc=0.5)
        tp = S.true_parameters(a123, temp, [0.5])
        r0 = tp.r0_discharge_ohm[0] if cur > 0 else tp.r0_charge_ohm[0]
        assert v[0] == pytest.approx(S.a123_like_ocv(0.5) - r0 * cur, abs=1e-12)


def test_input_errors_name_the_problem(a123):
    t = np.arange(10.0)
    with pytest.raises(DataError, match="strictly increasing"):
        S.simulate_cell(a123, t[::-1], np.zeros(10), temperature_c=25, initial_soc=0.5)
    with pytest.raises(DataError, match="one current per time stamp"):
        S.simulate_cell(a123, t, np.zeros(9), temperature_c=25, initial_soc=0.5)
    with pytest.raises(DataError, match="sample .*SoC"):
        S.simulate_cell(a123, np.arange(4000.0), np.full(4000, 2.3 * 2), temperature_c=25, initial_soc=0.5)
    with pytest.raises(LpvjaxError, match="soc_knots"):
        S.make_cell_params(Q, 3.3, np.ones((2, 3)) * 0.01)
    with pytest.raises(LpvjaxError, match="unknown effect"):
        S.Effects.only("hysteresys")


# --------------------------------------------------------------------------
# coulomb counting


def test_coulomb_counting_matches_data_soc(a123):
    t, i = S.step_profile(Q, seed=5, coulombic_efficiency=a123.coulombic_efficiency)
    v, info = S.simulate_cell(a123, t, i, temperature_c=25.0, initial_soc=0.9, noise_std=1e-3, seed=1)
    test = make_test(t, info.measured_current_a, v, temperature_c=25.0, initial_soc=0.9, capacity_ah=Q,
                     coulombic_efficiency=a123.coulombic_efficiency)
    np.testing.assert_allclose(soc(test), info.soc, rtol=0, atol=1e-12)
    assert a123.coulombic_efficiency < 1.0  # the test exercises the charge-only efficiency
    np.testing.assert_allclose(info.soc[-1], 0.1, atol=1e-9)


# --------------------------------------------------------------------------
# hidden effects


def _plain_and(p, t, i, eff, **kw):
    kw = {"temperature_c": 25.0, "initial_soc": 0.8, **kw}
    v0, i0 = S.simulate_cell(p, t, i, **kw)
    v1, i1 = S.simulate_cell(p, t, i, effects=eff, **kw)
    return v0, i0, v1, i1


def test_effects_off_equal_plain_model(a123):
    t, i = S.pulse_profile(Q, seed=2)
    v0, _ = S.simulate_cell(a123, t, i, temperature_c=5.0, initial_soc=0.9)
    v1, _ = S.simulate_cell(a123, t, i, temperature_c=5.0, initial_soc=0.9, effects=S.Effects())
    np.testing.assert_array_equal(v0, v1)
    zero = S.Effects(
        hysteresis=S.Hysteresis(m_v=0.0, m0_v=0.0),
        ocv_temperature=S.EntropicOCV(dudt_v_per_k=(0.0,) * 8),
        current_dependent_resistance=S.ButlerVolmer(fraction=0.0),
        missing_slow_branch=S.SlowBranch(r_ohm=0.0),
        soc_dependent_time_constants=S.SocTimeConstants(factor=(1.0,) * 7),
        soc_drift=S.SensorOffset(offset_a=0.0),
    )
    v2, info = S.simulate_cell(a123, t, i, temperature_c=5.0, initial_soc=0.9, effects=zero)
    np.testing.assert_allclose(v2, v0, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(info.measured_current_a, i)
    # and each default effect on its own does change the voltage
    for name in S.Effects.all().enabled:
        if name == "soc_drift":
            continue
        v3, _ = S.simulate_cell(a123, t, i, temperature_c=5.0, initial_soc=0.9, effects=S.Effects.only(name))
        assert np.max(np.abs(v3 - v0)) > 1e-4, name


def test_effect_names_are_those_of_lpvjax_effects():
    from lpvjax._effect_names import EFFECT_NAMES
    from lpvjax.effects import EFFECTS

    assert tuple(f.name for f in dataclasses.fields(S.Effects)) == EFFECT_NAMES == tuple(EFFECTS)
    assert S.Effects.all().enabled == EFFECT_NAMES


def test_former_effect_names_still_work_with_a_warning():
    with pytest.warns(DeprecationWarning, match="'butler_volmer' is now called 'current_dependent_resistance'"):
        old = S.Effects.only("hysteresis", "butler_volmer")
    assert old == S.Effects.only("hysteresis", "current_dependent_resistance")
    with pytest.warns(DeprecationWarning, match="'sensor_offset' is now called 'soc_drift'"):
        old = S.Effects(sensor_offset=S.SensorOffset(offset_a=0.02))
    assert old.soc_drift == S.SensorOffset(offset_a=0.02) and old.enabled == ("soc_drift",)
    with pytest.warns(DeprecationWarning), pytest.raises(LpvjaxError, match="give it once"):
        S.Effects(entropic=S.EntropicOCV(), ocv_temperature=S.EntropicOCV())
    with pytest.raises(TypeError, match="unexpected keyword argument 'entropy'"):
        S.Effects(entropy=S.EntropicOCV())


def test_hysteresis_gap_is_two_m(a123):
    h = S.Hysteresis()
    n = int(0.5 * 3600 * 5)  # C/5 for 50 % SoC each way: 90 % -> 40 % -> 90 %
    i = np.concatenate([np.zeros(60), np.full(n, Q / 5), np.zeros(600), np.full(n, -Q / 5 / a123.coulombic_efficiency)])
    t = np.arange(i.size, dtype=float)
    v0, i0, v1, i1 = _plain_and(a123, t, i, S.Effects(hysteresis=h), initial_soc=0.9)
    d = slice(60, 60 + n)
    c = slice(60 + n + 600, None)
    grid = np.linspace(0.6, 0.7, 11)  # >= 20 % SoC (8 e-folds) after each reversal
    hd = np.interp(grid, i1.soc[d][::-1], (v1 - v0)[d][::-1])
    hc = np.interp(grid, i1.soc[c], (v1 - v0)[c])
    np.testing.assert_allclose(hc - hd, 2 * (h.m_v + h.m0_v), rtol=2e-3)
    np.testing.assert_allclose(hd, -(h.m_v + h.m0_v), rtol=2e-3)
    # the measured charge curve lies ~2(M+M0) + resistive gap above the discharge curve
    gap = np.interp(grid, i1.soc[c], v1[c]) - np.interp(grid, i1.soc[d][::-1], v1[d][::-1])
    gap0 = np.interp(grid, i0.soc[c], v0[c]) - np.interp(grid, i0.soc[d][::-1], v0[d][::-1])
    np.testing.assert_allclose(gap - gap0, 0.036, rtol=2e-3)
    assert np.all(np.abs(i1.hysteresis_state) <= 1.0)
    assert i1.hysteresis_state[60 + n] < -0.999 and i1.hysteresis_state[-1] > 0.999


def test_entropic_term(a123):
    t, i = S.pulse_profile(Q, seed=1)
    e = S.EntropicOCV()
    for temp in (5.0, 25.0, 45.0):
        v0, i0, v1, i1 = _plain_and(a123, t, i, S.Effects(ocv_temperature=e), temperature_c=temp, initial_soc=0.9)
        expected = np.interp(i0.soc, e.soc_knots, e.dudt_v_per_k) * (temp - 25.0)
        np.testing.assert_allclose(v1 - v0, expected, rtol=0, atol=1e-14)
        if temp != 25.0:  # 0.1-0.3 mV/K -> a few mV at 20 K from the reference
            assert 2e-3 < np.max(np.abs(v1 - v0)) < 6e-3
    tab = S.true_ocv_table(a123, (5.0, 45.0), effects=S.Effects(ocv_temperature=e))
    assert np.asarray(tab.ocv_v)[1, 100] - np.asarray(tab.ocv_v)[0, 100] == pytest.approx(40 * 0.2e-3, rel=1e-9)


def test_butler_volmer_reduces_large_current_drop(a123):
    bv = S.ButlerVolmer()
    i = np.array([0.0, 5 * Q, 5 * Q, 0.0, -4 * Q, 0.0, 0.1 * Q, 0.0])
    t = np.arange(i.size, dtype=float)
    for temp in (25.0, -5.0):
        v0, i0, v1, i1 = _plain_and(a123, t, i, S.Effects(current_dependent_resistance=bv), temperature_c=temp, initial_soc=0.6)
        x = bv.fraction * i0.r0_ohm * i
        b = RG * (temp + K0) / (bv.alpha * F)
        np.testing.assert_allclose(v1 - v0, x - b * np.arcsinh(x / b), rtol=1e-9, atol=1e-15)
        assert (v1 - v0)[1] > 1e-3 and (v1 - v0)[4] < -5e-4  # discharge drop and charge rise both smaller
        assert abs((v1 - v0)[6]) < 1e-5  # linear for small current


def test_slow_branch_adds_tail_with_stated_tau(a123):
    sb = S.SlowBranch()
    i = np.concatenate([np.full(1000, Q), np.zeros(6000)])
    t = np.arange(i.size, dtype=float)
    v0, i0, v1, i1 = _plain_and(a123, t, i, S.Effects(missing_slow_branch=sb), initial_soc=0.9)
    tail = -(v1 - v0)[1000:]
    assert tail[0] == pytest.approx(sb.r_ohm * Q * (1 - math.exp(-1000 / sb.tau_s)), rel=1e-9)
    tau_fit = -1.0 / np.polyfit(np.arange(tail.size), np.log(tail), 1)[0]
    assert tau_fit == pytest.approx(sb.tau_s, rel=1e-9)
    assert i1.branch_v.shape[0] == 3
    tp = S.true_parameters(a123, 25.0, [0.5], effects=S.Effects(missing_slow_branch=sb))
    assert tp.tau_s[:, 0] == pytest.approx([15.0, 120.0, 2000.0])


def test_soc_dependent_time_constants(a123):
    st = S.SocTimeConstants()
    eff = S.Effects(soc_dependent_time_constants=st)
    for z0 in (0.15, 0.85):
        i = np.concatenate([np.full(30, Q), np.zeros(200)])
        t = np.arange(i.size, dtype=float)
        _, info = S.simulate_cell(a123, t, i, temperature_c=25.0, initial_soc=z0, effects=eff)
        z_rest = info.soc[-1]
        ratio = info.branch_v[:, 41:] / info.branch_v[:, 40:-1]
        tau = -1.0 / np.log(ratio)
        f = np.interp(z_rest, st.soc_knots, st.factor)
        np.testing.assert_allclose(tau, np.broadcast_to(np.array([[15.0], [120.0]]) * f, tau.shape), rtol=1e-9)
        tp = S.true_parameters(a123, 25.0, [z_rest], effects=eff)
        np.testing.assert_allclose(tp.tau_s[:, 0], [15.0 * f, 120.0 * f], rtol=1e-12)
    assert np.interp(0.15, st.soc_knots, st.factor) > 1.2 > np.interp(0.85, st.soc_knots, st.factor)


def test_self_heating_raises_temperature_and_lowers_resistance(a123):
    sh = S.SelfHeating()
    i = np.concatenate([np.zeros(10), np.full(900, 2 * Q)])  # 90 % -> 40 % SoC
    t = np.arange(i.size, dtype=float)
    v0, i0, v1, i1 = _plain_and(a123, t, i, S.Effects(self_heating=sh), temperature_c=0.0, initial_soc=0.9)
    temp = i1.temperature_c
    assert np.all(temp[:11] == 0.0) and np.all(np.diff(temp[10:]) > 0)
    assert 1.0 < temp[-1] < 10.0
    assert np.all(np.diff(i1.r0_ohm[10:]) < 0)  # R0 is flat in SoC over 80-40 %: heating lowers it
    assert i1.r0_ohm[-1] < 0.95 * i0.r0_ohm[-1]
    assert v1[-1] - v0[-1] > 5e-3  # less drop on discharge
    # energy balance: C dT/dt = P - hA (T - Tamb), integrated exactly per sample
    a = math.exp(-sh.h_a_w_per_k / sh.heat_capacity_j_per_k)
    pred = temp[:-1] * a + i1.heat_w[:-1] / sh.h_a_w_per_k * (1 - a)
    np.testing.assert_allclose(temp[1:], pred, atol=1e-10)


def test_sensor_offset_gives_soc_drift():
    p = S.make_cell_params(Q, 3.3, 0.01, (0.003,), (20.0,), coulombic_efficiency=1.0)
    off = S.SensorOffset()
    t, i = S.step_profile(Q, seed=0)
    v0, i0, v1, i1 = _plain_and(p, t, i, S.Effects(soc_drift=off), initial_soc=0.9)
    np.testing.assert_array_equal(v0, v1)  # the cell sees the same current
    np.testing.assert_allclose(i1.measured_current_a - i, off.offset_a, atol=1e-15)
    test = make_test(t, i1.measured_current_a, v1, temperature_c=25, initial_soc=0.9, capacity_ah=Q)
    drift = soc(test) - i1.soc
    np.testing.assert_allclose(drift, -off.offset_a * t / (3600 * Q), rtol=1e-9, atol=1e-13)
    assert 0.02 < -drift[-1] < 0.04


def _reference(params, t, i, t_amb, z0, eff, h0):
    """Sequential, sample-by-sample truth model (independent of the vectorised code)."""
    q, eta = params.capacity_ah, params.coulombic_efficiency
    knots = params.soc_knots
    tab_z, tab_t, tab_v = (np.asarray(x) for x in (params.ocv.soc, params.ocv.temperature_c, params.ocv.ocv_v))
    hy, en, bv, sb, st, sh, sd = (eff.hysteresis, eff.ocv_temperature, eff.current_dependent_resistance,
                                  eff.missing_slow_branch, eff.soc_dependent_time_constants, eff.self_heating,
                                  eff.solid_diffusion)
    nb = params.n_branches
    v = np.zeros(nb + 1)
    z, temp, h, s, lag = z0, t_amb, h0, np.sign(h0), 0.0  # lag: bulk minus surface SoC
    out_v, out_t = np.zeros(t.size), np.zeros(t.size)
    for k in range(t.size):
        ik = i[k]
        d = 0 if ik < 0 else 1  # direction rows as everywhere in lpvjax: 0 charge, 1 discharge
        r0 = np.interp(z, knots, params.r0_ohm[d]) * arr(params.r0_ea_j_per_mol, temp)
        r = [np.interp(z, knots, params.r_ohm[j, d]) * arr(params.r_ea_j_per_mol[j], temp) for j in range(nb)]
        f = np.interp(z, st.soc_knots, st.factor)
        tau = [params.tau_s[j] * arr(params.tau_ea_j_per_mol[j], temp) * f for j in range(nb)]
        r.append(sb.r_ohm * arr(sb.r_ea_j_per_mol, temp))
        tau.append(sb.tau_s * arr(sb.tau_ea_j_per_mol, temp))
        if ik != 0:
            s = -np.sign(ik)
        b = RG * (temp + K0) / (bv.alpha * F)
        ohm = (1 - bv.fraction) * r0 * ik + b * math.asinh(bv.fraction * r0 * ik / b)
        w = (temp - tab_t[0]) / (tab_t[1] - tab_t[0])
        zs = z - lag  # the surface SoC (inside the table in this test)
        ocv = (1 - w) * np.interp(zs, tab_z, tab_v[0]) + w * np.interp(zs, tab_z, tab_v[1])
        ocv += np.interp(z, en.soc_knots, en.dudt_v_per_k) * (temp - en.t_ref_c)
        out_v[k] = ocv + hy.m_v * h + hy.m0_v * s - ohm - v.sum()
        out_t[k] = temp
        heat = ik * ohm + sum(v[j] ** 2 / r[j] for j in range(nb + 1))
        if k + 1 < t.size:
            dt = t[k + 1] - t[k]
            for j in range(nb + 1):
                lam = math.exp(-dt / tau[j])
                v[j] = lam * v[j] + r[j] * (1 - lam) * ik
            e = eta if ik < 0 else 1.0
            a = math.exp(-abs(e * ik * hy.gamma * dt / (3600 * q)))
            h = a * h - (1 - a) * np.sign(ik)
            z -= e * ik * dt / (3600 * q)
            tau_d = sd.tau_s * arr(sd.tau_ea_j_per_mol, temp)
            ld = math.exp(-dt / tau_d)
            lag = ld * lag + (1 - ld) * sd.gain * tau_d * e * ik / (3600 * q)
            at = math.exp(-dt * sh.h_a_w_per_k / sh.heat_capacity_j_per_k)
            temp = t_amb + (temp - t_amb) * at + heat / sh.h_a_w_per_k * (1 - at)
    return out_v, out_t


def test_all_effects_match_sequential_reference():
    base = S.a123_like_params()
    g = np.asarray(base.ocv.soc)
    ocv = make_ocv_table(g, [0.0, 40.0], np.stack([S.a123_like_ocv(g), S.a123_like_ocv(g) + 0.005]))
    p = dataclasses.replace(base, ocv=ocv)
    rng = np.random.default_rng(11)
    blocks = []
    while sum(map(len, blocks)) < 900:
        c = rng.choice([0.0, 1.0, 3.0, 5.0, -2.0, -4.0]) * Q
        blocks.append(np.full(int(rng.integers(5, 60)), c))
    i = np.concatenate(blocks)[:900]
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.5, 3.0, i.size - 1))])
    eff = S.Effects.all()
    v, info = S.simulate_cell(p, t, i, temperature_c=0.0, initial_soc=0.6, effects=eff, initial_hysteresis=-0.3)
    assert 0.1 < info.soc.min() and info.soc.max() < 0.95
    assert info.temperature_c.max() > 0.5 and info.iterations > 2
    rv, rt = _reference(p, t, i, 0.0, 0.6, eff, -0.3)
    np.testing.assert_allclose(info.temperature_c, rt, rtol=0, atol=1e-10)
    np.testing.assert_allclose(v, rv, rtol=0, atol=1e-10)


# --------------------------------------------------------------------------
# profiles


def _steps(t, i):
    """(start, stop) of every constant non-zero current step."""
    edges = np.flatnonzero(np.diff(np.concatenate([[np.nan], i, [np.nan]])) != 0)
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if i[a] != 0]


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_step_profile_visits_every_zone_with_both_directions(seed):
    t, i = S.step_profile(Q, seed=seed)
    np.testing.assert_allclose(np.diff(t), 1.0)
    z = zoh_soc(t, i, 0.9)
    assert z.max() <= 0.9 + 1e-9 and z.min() >= 0.1 - 1e-9 and z[-1] == pytest.approx(0.1, abs=1e-9)
    assert np.all(i[:300] == 0) and np.all(i[-300:] == 0)  # starts after rest, ends in rest
    counts = np.zeros((10, 2), int)
    for a, b in _steps(t, i):
        counts[int(np.floor(z[(a + b) // 2] * 10)), int(i[a] < 0)] += 1
    assert np.all(counts[1:9] >= 1), counts  # zones 10-20 % ... 80-90 %: discharge and charge
    assert counts[0].sum() == 0 and counts[9].sum() == 0
    assert i.max() <= 2.0 * Q + 1e-12 and i.min() >= -1.5 * Q - 1e-12
    # net discharge between zones: the SoC at the zone rests steps down by 10 %
    rest_socs = [z[b] for a, b in _steps(t, i) if b < i.size and np.all(i[b:b + 600] == 0)]
    np.testing.assert_allclose(rest_socs[-8:], np.arange(0.8, 0.05, -0.1), atol=1e-9)


def test_pulse_profile_range_and_amplitudes():
    t, i = S.pulse_profile(Q, seed=3)
    z = zoh_soc(t, i, 0.9)
    assert z.max() <= 0.9 + 1e-9 and z.min() >= 0.5 - 1e-9 and z[-1] == pytest.approx(0.5, abs=1e-9)
    pulses = [(a, b) for a, b in _steps(t, i) if abs(i[a]) > 1.5 * Q]
    assert len(pulses) >= 40
    assert all(1 <= b - a <= 10 for a, b in pulses)
    amp = np.array([i[a] for a, _ in pulses]) / Q
    assert amp.max() <= 5 + 1e-12 and amp[amp > 0].min() >= 2 and amp.min() >= -4 - 1e-12 and (amp < 0).sum() > 10


def test_drive_cycle_profile_has_regen():
    t, i = S.drive_cycle_profile(Q, seed=0)
    drive = i[300:-300]
    assert drive.max() == pytest.approx(3 * Q) and drive.min() >= -1.5 * Q - 1e-12
    assert 0.05 < np.mean(drive < 0) < 0.5 and 0.1 * Q < drive.mean() < 0.6 * Q
    assert np.mean(drive == 0) > 0.1  # stops


@pytest.mark.parametrize("gen", [S.step_profile, S.pulse_profile, S.drive_cycle_profile])
def test_profiles_deterministic_from_seed(gen):
    t1, i1 = gen(Q, seed=4)
    t2, i2 = gen(Q, seed=4)
    t3, i3 = gen(Q, seed=5)
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(i1, i2)
    assert t1.size != t3.size or np.any(i1 != i3)


# --------------------------------------------------------------------------
# campaign


def test_make_campaign_roles_temperatures_and_validity(campaign):
    c, elapsed = campaign
    assert elapsed < 5.0
    fit, val = c.select("fit"), c.select("validate")
    assert [t.temperature_c for t in fit] == [-5.0, 0.0, 5.0, 15.0, 25.0, 35.0, 45.0]
    assert [t.temperature_c for t in val] == [15.0, 25.0, 35.0, 45.0]
    assert c.capacity_ah == Q and c.ocv is not None
    assert c.ocv.temperature_range == (-5.0, 45.0)
    for test in c.tests:
        z = soc(test)
        assert np.all(test.current_a[:300] == 0.0)  # starts after a rest
        assert 0.05 < z.min() and z.max() < 0.95
        lo = 0.1 if test.role == "fit" else 0.5
        assert z.min() == pytest.approx(lo, abs=1e-6) and z[0] == 0.9
        # voltage noise of the requested size around a plausible LFP voltage
        assert 2.8 < test.voltage_v.min() and test.voltage_v.max() < 3.7
        make_test(test.time_s, test.current_a, test.voltage_v, temperature_c=test.temperature_c,
                  initial_soc=test.initial_soc, capacity_ah=test.capacity_ah,
                  coulombic_efficiency=test.coulombic_efficiency, role=test.role)
    # deterministic, seed-dependent
    c2 = S.make_campaign(temperatures=(25.0,), validate_temperatures=())
    np.testing.assert_array_equal(c2.tests[0].voltage_v, c.select("fit", 25.0)[0].voltage_v)
    c3 = S.make_campaign(temperatures=(25.0,), validate_temperatures=(), seed=1)
    assert c3.tests[0].n_samples != c2.tests[0].n_samples or np.any(c3.tests[0].voltage_v != c2.tests[0].voltage_v)


def test_campaign_noise_level_and_truth(a123):
    c = S.make_campaign(temperatures=(25.0,), validate_temperatures=(), noise_std=1e-3)
    test = c.tests[0]
    t = test.time_s
    _, info = S.simulate_cell(a123, t, test.current_a, temperature_c=25.0, initial_soc=0.9, initial_hysteresis=-1)
    resid = test.voltage_v - info.voltage_clean_v
    assert resid.std() == pytest.approx(1e-3, rel=0.05) and abs(resid.mean()) < 5e-5


def test_campaign_round_trip(campaign, tmp_path):
    c, _ = campaign
    folder = save_campaign(c, tmp_path / "synth")
    back = load_campaign(folder)
    assert len(back.tests) == len(c.tests)
    for a, b in zip(c.tests, back.tests):
        assert (a.role, a.temperature_c, a.initial_soc, a.capacity_ah) == (b.role, b.temperature_c, b.initial_soc, b.capacity_ah)
        for x, y in ((a.time_s, b.time_s), (a.current_a, b.current_a), (a.voltage_v, b.voltage_v)):
            np.testing.assert_allclose(y, x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(back.ocv.ocv_v), np.asarray(c.ocv.ocv_v), atol=1e-12)
    assert dict(back.extra)["synthetic"] == dict(c.extra)["synthetic"]


def test_write_campaign_with_effects_and_temperature(tmp_path):
    folder = S.write_campaign(tmp_path / "c", temperatures=(0.0, 25.0), effects=S.Effects.all(),
                              record_temperature=True, drive_cycle_temperatures=(25.0,))
    back = load_campaign(folder)
    roles = sorted((t.role, t.temperature_c, t.source.split("/")[-1]) for t in back.tests)
    assert roles == [("fit", 0.0, "step_0C.csv"), ("fit", 25.0, "step_25C.csv"),
                     ("validate", 25.0, "drive_25C.csv"), ("validate", 25.0, "pulse_25C.csv")]
    step0 = back.select("fit", 0.0)[0]
    assert step0.measured_temperature_c is not None and step0.measured_temperature_c.max() > 0.3
    # sensor offset is recorded in the current: rests read the offset
    np.testing.assert_allclose(step0.current_a[:300], 0.015)
    assert "hysteresis" in dict(back.extra)["synthetic"]


# --------------------------------------------------------------------------
# OCV extraction from the synthetic raw OCV tests


def _ocv_rms(table, params, effects):
    g = np.asarray(table.soc)
    m = (g >= 0.05 - 1e-12) & (g <= 0.95 + 1e-12)
    out = []
    for row, temp in zip(np.asarray(table.ocv_v), np.asarray(table.temperature_c)):
        err = row - S.true_ocv(params, temp, g, effects=effects)
        out.append(float(np.sqrt(np.mean(err[m] ** 2))))
    return np.array(out)


@pytest.mark.parametrize(
    "effects, noise, limit_v",
    [(None, 0.0, 0.5e-3), (S.Effects.only("hysteresis"), 0.0, 1e-3), (S.Effects.all(), 1e-3, 1.5e-3)],
)
def test_extract_ocv_recovers_known_ocv(a123, effects, noise, limit_v):
    temps = (-5.0, 25.0, 45.0)
    tests = S.make_ocv_tests(a123, temps, effects=effects, noise_std=noise)
    assert [t.role for t in tests] == ["ocv-test"] * 6
    table = extract_ocv(tests)
    np.testing.assert_allclose(np.asarray(table.temperature_c), temps)
    rms = _ocv_rms(table, a123, effects)
    assert np.all(rms < limit_v), rms * 1e3
    # the check can fail: an OCV off by 3 mV is detected
    assert np.all(_ocv_rms(make_ocv_table(table.soc, table.temperature_c, np.asarray(table.ocv_v) + 3e-3),
                           a123, effects) > limit_v)
