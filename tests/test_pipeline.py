"""Campaign-level steps: default knots, common order, validation scores."""

import equinox as eqx
import numpy as np
import pytest

from lpvjax.data import make_test
from lpvjax.errors import LpvjaxError
from lpvjax.pipeline import default_knots, fit_campaign, validate_campaign
from lpvjax.synthetic import make_campaign


def _test(z_hi_charge):
    """Discharge 0.95 -> 0.15; charging only while SoC < z_hi_charge."""
    n = 20000
    t = np.arange(float(n))
    rng = np.random.default_rng(0)
    mean, z, blocks = 0.6 * 3600 * 2.0 / n, 0.95, []
    for _ in range(n // 20):
        amp = mean + rng.uniform(-1.5, 1.5)
        if z > z_hi_charge:
            amp = abs(amp)  # no charging up here
        elif z < 0.15:
            amp = -abs(amp)  # stay above 10 % SoC
        blocks.append(amp)
        z -= 20 * amp / 7200
    i = np.repeat(blocks, 20)
    return make_test(t, i, np.full(n, 3.3) - 0.01 * i, temperature_c=25.0, initial_soc=0.95, capacity_ah=2.0)


def test_default_knots_follow_both_directions():
    from lpvjax.data import soc

    full = default_knots([_test(1.0)])
    t = _test(0.62)
    z, i = soc(t), t.current_a
    knots = default_knots([t])
    hi = min(z[i > 0].max(), z[i < 0].max())
    lo = max(z[i > 0].min(), z[i < 0].min())
    assert hi < 0.63 and knots.max() < hi - 0.02 and full.max() > 0.8  # charging stops at 0.62
    assert np.sum(knots <= lo) <= 1 and np.all(np.isin(np.round(knots, 6), np.round(np.arange(1, 10) / 10, 6)))
    assert knots.size >= 4


def test_default_knots_need_both_directions():
    t = make_test(np.arange(100.0), np.ones(100), np.full(100, 3.3), temperature_c=25.0, initial_soc=0.9, capacity_ah=2.0)
    with pytest.raises(LpvjaxError, match="never charge"):
        default_knots([t])


def test_fit_campaign_common_order_and_validation():
    c = make_campaign(temperatures=(15.0, 35.0), seed=5)
    fit = fit_campaign(c, order=None, max_order=4)
    # the cell has two RC branches (15 s and 120 s at 25 degC): the singular values find both
    assert fit.order == 2 and len(fit.order_votes) == 2
    assert all(r.model.order == fit.order for r in fit.isothermal)
    scores = validate_campaign(fit.model, c)
    assert [s.file for s in scores] == ["step_15C.csv", "step_35C.csv", "pulse_15C.csv", "pulse_35C.csv"]
    # its own model class: every test, fit or held out, at the 1 mV noise floor
    assert all(0.8 < s.rms_mv < 1.3 and s.rms_mv_soc_5_95 <= s.rms_mv * 1.5 for s in scores), scores
    no_fit = eqx.tree_at(lambda x: x.tests, c, c.select(role="validate"))
    with pytest.raises(LpvjaxError, match="no dataset with role 'fit'"):
        fit_campaign(no_fit)


def test_identify_options_equal_keywords():
    from lpvjax.isothermal import IdentifyOptions

    c = make_campaign(temperatures=(15.0, 35.0), seed=5)
    by_kw = fit_campaign(c, order=2, block_rows=20)
    by_opt = fit_campaign(c, options=IdentifyOptions(order=2, block_rows=20))
    assert np.array_equal(np.asarray(by_kw.model.r0_coef), np.asarray(by_opt.model.r0_coef))
    # a keyword overrides a field of the options; a misspelt one is refused
    over = fit_campaign(c, options=IdentifyOptions(order=1, block_rows=20), order=2)
    assert over.order == 2
    with pytest.raises(TypeError, match="blockrows"):
        fit_campaign(c, blockrows=20)
