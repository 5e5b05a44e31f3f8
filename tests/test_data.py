"""Data layer: Test construction, validation errors, coulomb counting, resampling."""

import warnings

import numpy as np
import pytest

from lpvjax.data import make_test, resample, soc
from lpvjax.errors import DataError, DataWarning
from lpvjax.ocv import make_ocv_table, overvoltage


def _test(t=None, i=None, v=None, **kw):
    t = np.arange(10.0) if t is None else t
    i = np.zeros_like(t) if i is None else i
    v = np.full_like(t, 3.3) if v is None else v
    kw.setdefault("temperature_c", 25.0)
    kw.setdefault("initial_soc", 0.5)
    kw.setdefault("capacity_ah", 2.0)
    return make_test(t, i, v, **kw)


def test_coulomb_counting_analytic():
    # 1 A discharge for 3600 s on a 2 Ah cell: -0.5 SoC; then 1 A charge at eta 0.9 for 1800 s
    t = np.concatenate([np.arange(0, 3600.0, 10.0), 3600 + np.arange(0, 1801.0, 10.0)])
    i = np.where(t < 3600, 1.0, -1.0)
    tst = _test(t, i, initial_soc=0.9, coulombic_efficiency=0.9)
    z = soc(tst)
    assert z[0] == 0.9
    k = np.searchsorted(t, 3600.0)
    assert z[k] == pytest.approx(0.9 - 0.5, abs=1e-12)
    assert z[-1] == pytest.approx(0.4 + 0.9 * 1800 / 7200, abs=1e-12)


def test_coulomb_counting_nonuniform():
    t = np.array([0.0, 1.0, 3.0, 7.0, 8.0])
    i = np.array([2.0, 2.0, -1.0, 0.0, 0.0])
    z = soc(_test(t, i, initial_soc=0.5, coulombic_efficiency=0.5))
    q = 3600 * 2.0
    expect = 0.5 - np.cumsum([0, 2 * 1, 2 * 2, -0.5 * 1 * 4, 0]) / q
    np.testing.assert_allclose(z, expect, atol=1e-15)


def test_soc_leaving_range_names_sample():
    t = np.arange(0, 4000.0)
    with pytest.raises(DataError, match=r"sample \d+.*capacity, the initial SoC or the current sign"):
        _test(t, np.full_like(t, 2.0), initial_soc=0.5, capacity_ah=1.0)


@pytest.mark.parametrize(
    "field, bad, message",
    [
        ("t", np.array([0.0, 1, 1, 2]), r"'time_s', sample 2.*strictly increasing"),
        ("t", np.array([0.0, 2, 1, 3]), r"sample 2.*not after"),
        ("v", np.array([3.3, 3.3, np.nan, 3.3]), r"'voltage_v', sample 2.*not finite"),
        ("i", np.array([0.0, np.inf, 0, 0]), r"'current_a', sample 1.*not finite"),
        ("v", np.array([3.3, 3300.0, 3.3, 3.3]), r"'voltage_v', sample 1.*outside \(0.0, 5.0\) V.*mV"),
    ],
)
def test_bad_arrays(field, bad, message):
    arrays = dict(t=np.arange(4.0), i=np.zeros(4), v=np.full(4, 3.3))
    arrays[field] = bad
    with pytest.raises(DataError, match=message):
        _test(arrays["t"], arrays["i"], arrays["v"])


def test_bad_scalars_and_role():
    with pytest.raises(DataError, match="unknown role 'train'"):
        _test(role="train")
    with pytest.raises(DataError, match="capacity_ah"):
        _test(capacity_ah=-1)
    with pytest.raises(DataError, match="initial_soc"):
        _test(initial_soc=50)
    with pytest.raises(DataError, match="shape"):
        make_test(np.arange(4.0), np.zeros(3), np.full(4, 3.3), temperature_c=25, initial_soc=0.5, capacity_ah=2)


def _step_test(sign=1.0, scale=1.0):
    """Pulses of discharge current; the voltage drops under load (or rises if sign=-1)."""
    t = np.arange(200.0)
    i = scale * np.where((t // 20) % 2 == 1, 2.0, 0.0)
    v = 3.3 - sign * 0.01 * i / scale
    return t, i, v


def test_warns_on_milliamps():
    t, i, v = np.arange(3.0), np.array([0.0, 2000.0, 0.0]), np.array([3.3, 3.2, 3.3])
    with pytest.warns(DataWarning, match=r"1000C for a 2 Ah cell.*mA"):
        _test(t, i, v, capacity_ah=2.0)
    # over a longer test the SoC leaves its range too; the error then says why
    t = np.arange(100.0)
    with pytest.warns(DataWarning), pytest.raises(DataError, match="looks like mA"):
        _test(t, np.full_like(t, 2000.0), capacity_ah=2.0)


def test_warns_on_reversed_sign():
    t, i, v = _step_test(sign=-1.0)
    with pytest.warns(DataWarning, match=r"same direction as the current.*negate current_a"):
        _test(t, i, v)


def test_no_warning_on_plausible_data():
    t, i, v = _step_test()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _test(t, i, v)


def test_resample_window_average_uniform():
    t = np.arange(0.0, 100.0, 0.1)
    i = np.sin(t)
    tst = _test(t, i, np.full_like(t, 3.3) - 0.001 * i)
    r = resample(tst, 1.0)
    assert r.time_s[1] - r.time_s[0] == 1.0
    # each window is the mean of its 10 raw samples, not a picked sample
    np.testing.assert_allclose(r.current_a[:5], i[:50].reshape(5, 10).mean(axis=1), atol=1e-12)
    # charge is conserved: SoC at window starts equals the raw SoC there
    np.testing.assert_allclose(soc(r), soc(tst)[::10][: r.n_samples], atol=1e-13)


def test_resample_nonuniform_zero_order_hold():
    t = np.array([0.0, 0.5, 2.0, 2.2, 4.0, 5.0])
    i = np.array([1.0, 3.0, -2.0, 0.0, 5.0, 5.0])
    r = resample(_test(t, i, np.full(6, 3.3)), 1.0)
    # hand integral of the held signal over [0,1), [1,2), ..., [4,5)
    expect = [(0.5 * 1 + 0.5 * 3), 3.0, (0.2 * -2 + 0.8 * 0), 0.0, 5.0]
    np.testing.assert_allclose(r.current_a, expect, atol=1e-12)
    np.testing.assert_allclose(r.time_s, [0, 1, 2, 3, 4])


def test_resample_bad_period():
    with pytest.raises(DataError, match="period_s"):
        resample(_test(), 0.0)
    with pytest.raises(DataError, match="shorter than two periods"):
        resample(_test(), 100.0)


def test_overvoltage():
    table = make_ocv_table([0.0, 1.0], 25.0, [3.0, 4.0])
    t = np.arange(0.0, 360.0)
    tst = _test(t, np.full_like(t, 2.0), np.full_like(t, 3.4), initial_soc=0.5, capacity_ah=2.0)
    z = soc(tst)
    np.testing.assert_allclose(overvoltage(tst, table), 3.4 - (3.0 + z), atol=1e-12)
    narrow = make_ocv_table([0.6, 1.0], 25.0, [3.6, 4.0])
    with pytest.raises(DataError, match=r"sample 0: SoC 0.5000 is outside the OCV table"):
        overvoltage(tst, narrow)
