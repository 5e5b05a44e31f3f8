"""OCV table evaluation (host and jit), range errors, derivative, extraction."""

import jax
import numpy as np
import pytest

from lpvjax.data import make_test
from lpvjax.errors import DataError
from lpvjax.ocv import check_coverage, extract_ocv, make_ocv_table


@pytest.fixture
def table():
    z = np.array([0.0, 0.5, 1.0])
    return make_ocv_table(z, [0.0, 20.0], [[3.0, 3.2, 3.6], [3.1, 3.3, 3.8]])


def test_bilinear_values(table):
    # SoC 0.25, T 5: rows 3.1 and 3.2 -> 3.1 + 0.25 * 0.1 = 3.125
    assert float(table(0.25, 5.0)) == pytest.approx(3.125, abs=1e-14)
    assert float(table(1.0, 20.0)) == pytest.approx(3.8, abs=1e-14)
    np.testing.assert_allclose(table(np.array([0.0, 0.75]), np.array([0.0, 10.0])), [3.0, 0.5 * (3.4 + 3.55)], atol=1e-14)


def test_derivative(table):
    assert float(table.dz(0.25, 0.0)) == pytest.approx(0.4)
    assert float(table.dz(0.75, 10.0)) == pytest.approx(0.5 * (0.8 + 1.0))
    # agrees with a finite difference of the evaluator inside a segment
    fd = (float(table(0.31, 7.0)) - float(table(0.29, 7.0))) / 0.02
    assert float(table.dz(0.3, 7.0)) == pytest.approx(fd, rel=1e-10)


def test_single_temperature_applies_everywhere():
    t = make_ocv_table([0.0, 1.0], 25.0, [3.0, 4.0])
    assert float(t(0.5, -40.0)) == pytest.approx(3.5)
    assert float(t(0.5, 80.0)) == pytest.approx(3.5)


def test_out_of_range_is_error_even_under_jit(table):
    f = jax.jit(lambda z, T: table(z, T))
    assert float(f(0.5, 10.0)) == pytest.approx(3.25)
    with pytest.raises(Exception, match="outside the table's SoC range.*extrapolate=True"):
        jax.block_until_ready(f(1.2, 10.0))
    with pytest.raises(Exception, match="outside the table's temperature range"):
        jax.block_until_ready(f(0.5, 30.0))
    # on the host (concrete arrays) the same rule, the first point outside named
    with pytest.raises(DataError, match=r"sample 1: SoC 1.2000 is outside the OCV table's SoC range \[0, 1\] \(1 samples\).*extrapolate=True"):
        table(np.array([0.5, 1.2]), 10.0)
    with pytest.raises(DataError, match=r"sample 0: temperature 30 degC is outside the OCV table's range \[0, 20\]"):
        table(0.5, np.array([30.0, 10.0]))
    # explicit opt-in extends the end segments linearly
    assert float(table(1.1, 0.0, extrapolate=True)) == pytest.approx(3.6 + 0.1 * 0.8)
    assert float(table(0.5, 30.0, extrapolate=True)) == pytest.approx(3.35)


def test_gradient_through_table(table):
    g = jax.grad(lambda z: table(z, 10.0))(0.25)
    assert float(g) == pytest.approx(float(table.dz(0.25, 10.0)))


def test_host_coverage_check_names_sample(table):
    with pytest.raises(DataError, match=r"cell.csv, sample 2: SoC 1.1000"):
        check_coverage(table, np.array([0.5, 0.6, 1.1]), np.zeros(3), source="cell.csv")


def test_bad_tables():
    with pytest.raises(DataError, match="strictly increasing"):
        make_ocv_table([0.0, 0.0, 1.0], 25.0, [3, 3, 4])
    with pytest.raises(DataError, match="shape"):
        make_ocv_table([0.0, 1.0], [0.0, 25.0], [3, 4])


def _slow_test(ocv, r, direction, temp, q=2.0):
    """C/30 sweep through a cell with OCV(z) and a pure series resistance r, 2 h rests around it."""
    rate = q / 30.0
    dur = 0.98 * 30 * 3600
    t = np.concatenate([np.arange(0, 7200.0, 60.0), 7200 + np.arange(0, dur, 10.0)])
    t = np.concatenate([t, t[-1] + 10 + np.arange(0, 3600.0, 60.0)])
    i = np.where((t >= 7200) & (t < 7200 + dur), direction * rate, 0.0)
    z0 = 0.99 if direction > 0 else 0.01
    eta = np.ones_like(i)
    z = z0 - np.concatenate([[0.0], np.cumsum(eta[:-1] * i[:-1] * np.diff(t))]) / (3600 * q)
    hyst = 0.01 * direction * (i != 0)  # a symmetric 10 mV hysteresis the average removes
    v = ocv(z) - r * i - hyst
    return make_test(t, i, v, temperature_c=temp, initial_soc=z0, capacity_ah=q, role="ocv-test")


def test_extraction_recovers_known_ocv():
    def ocv(z):
        return 3.2 + 0.3 * z + 0.05 * np.tanh((z - 0.5) * 8)

    tests = [_slow_test(ocv, 0.05, +1, 25.0), _slow_test(ocv, 0.05, -1, 25.0)]
    grid = np.linspace(0.02, 0.98, 97)
    tab = extract_ocv(tests, grid)
    err = np.asarray(tab.ocv_v[0]) - ocv(grid)
    assert np.sqrt(np.mean(err**2)) < 2e-4
    # the ohmic compensation changes only the one-sided ends; without it the middle still agrees
    tab0 = extract_ocv(tests, grid, ohmic_compensation=False)
    assert np.max(np.abs(np.asarray(tab0.ocv_v[0]) - ocv(grid))[10:-10]) < 2e-4


def test_extraction_errors():
    def ocv(z):
        return 3.2 + 0.3 * z

    d = _slow_test(ocv, 0.05, +1, 25.0)
    with pytest.raises(DataError, match="no slow charge segment.*25 degC"):
        extract_ocv([d])
    with pytest.raises(DataError, match="no test with role 'ocv-test'"):
        extract_ocv([])
    c = _slow_test(ocv, 0.05, -1, 25.0)
    with pytest.raises(DataError, match=r"no slow curve covers SoC 0.000\.\."):
        extract_ocv([d, c], np.linspace(0, 1, 101))


def test_extraction_on_plett(plett_path):
    from lpvjax.campaign import load_campaign

    c = load_campaign(plett_path)
    tab = extract_ocv(c.select(role="ocv-test"))
    g = np.asarray(tab.soc)
    mid = (g >= 0.05) & (g <= 0.95)
    for k, temp in enumerate(np.asarray(tab.temperature_c)):
        ref = np.asarray(c.ocv(g, np.full_like(g, temp)))
        rms = np.sqrt(np.mean((np.asarray(tab.ocv_v[k]) - ref)[mid] ** 2))
        # Plett's table is fitted from the 25/35 degC tests only (NOTICE.md), so it is
        # close where that holds and drifts at the cold end
        if 15.0 <= temp <= 45.0:
            assert rms < 0.010, (temp, rms)
