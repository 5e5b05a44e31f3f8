"""Figures (lpvjax.plots): structure, units in the labels, plotted data equal to the model's, PNG output."""

import itertools
import struct
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.figure import Figure

from lpvjax import plots
from lpvjax.errors import LpvjaxError
from lpvjax.isothermal import equivalent_circuit
from lpvjax.localise import localise, residual_record
from lpvjax.pipeline import campaign_ocv, fit_campaign, validate_campaign
from lpvjax.simulate import simulate
from lpvjax.synthetic import a123_like_params, make_campaign, true_parameters


@pytest.fixture(scope="module")
def setup():
    c = make_campaign(temperatures=(15.0, 35.0), seed=1)
    fit = fit_campaign(c, order=2, block_rows=20)
    return c, fit


@pytest.fixture(scope="module")
def scores(setup):
    c, fit = setup
    return validate_campaign(fit.model, c)


def _model_r0(model, z, temperature_c):
    """R0 (ohm), (2, ...) for charge and discharge: a plain NumPy oracle of the model's definition.

    Written from LPVModel's docstring, independently of the package: at each SoC node
    (the knots and SoC 1) log R0 is linear in 1/T (kelvin) between the two neighbouring
    grid temperatures; in SoC the spline is linear between the nodes (and, below the
    first knot, constant: ``c_0 + sum_j c_j max(z - rho_j, 0)``).
    """
    assert model.interpolation == "arrhenius"
    grid = np.asarray(model.temperatures_c, float)
    knots = np.asarray(model.knots, float)
    coef = np.asarray(model.r0_coef, float)  # (n_T, 2, s+1)
    nodes = np.concatenate([knots, [1.0]])
    at_nodes = np.stack([[c[0] + np.array([np.sum(c[1:] * np.maximum(v - knots, 0.0)) for v in nodes])
                          for c in coef[t]] for t in range(grid.size)])  # (n_T, 2, s+1)
    z, temp = np.broadcast_arrays(np.asarray(z, float), np.asarray(temperature_c, float))
    out = np.empty((2,) + z.shape)
    for idx in np.ndindex(z.shape):
        k = int(np.clip(np.searchsorted(grid, temp[idx], side="right") - 1, 0, grid.size - 2))
        w = (1 / (temp[idx] + 273.15) - 1 / (grid[k] + 273.15)) / (1 / (grid[k + 1] + 273.15) - 1 / (grid[k] + 273.15))
        vals = np.exp((1 - w) * np.log(at_nodes[k]) + w * np.log(at_nodes[k + 1]))  # (2, s+1)
        for d in range(2):
            out[(d,) + idx] = np.interp(z[idx], nodes, vals[d]) if z[idx] >= knots[0] else vals[d, 0]
    return out


@eqx.filter_jit
def _model_tau(model, temperature_c):
    return jnp.exp(model.at_temperature(temperature_c)[0])


def _line(ax, label):
    found = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(found) == 1, [ln.get_label() for ln in ax.get_lines()]
    return found[0]


def _texts(fig):
    return [fig.get_suptitle()] + [t for ax in fig.axes for t in (ax.get_xlabel(), ax.get_ylabel(), ax.get_title())]


# --------------------------------------------------------------------------


def test_singular_values(setup):
    _, fit = setup
    fig = plots.singular_values(fit)
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and "(-)" in ax.get_xlabel() and "sigma" in ax.get_ylabel()
    for r in fit.isothermal:
        sv = np.asarray(r.model.singular_values)
        ln = _line(ax, f"{r.model.temperature_c:g} \N{DEGREE SIGN}C (order 2)")
        np.testing.assert_allclose(ln.get_ydata(), sv[:15] / sv[0])
        np.testing.assert_array_equal(ln.get_xdata(), np.arange(1, 16))
    np.testing.assert_allclose(_line(ax, "chosen order n = 2").get_xdata(), [2.5, 2.5])
    assert ax.get_legend() is not None and "Singular values" in ax.get_title()
    # the same from a list of results or of models, and max_shown
    few = plots.singular_values([r.model for r in fit.isothermal], max_shown=5)
    assert len(_line(few.axes[0], "15 \N{DEGREE SIGN}C (order 2)").get_xdata()) == 5
    assert len(plots.singular_values(fit.isothermal[0]).axes) == 1
    with pytest.raises(LpvjaxError, match="nothing to plot"):
        plots.singular_values([])


def test_voltage_fit(setup, scores):
    c, fit = setup
    test = c.select(role="validate", temperature_c=15.0)[0]
    fig = plots.voltage_fit(fit.model, test, c.ocv)
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    top, bottom = fig.axes
    assert "(V)" in top.get_ylabel() and "(mV)" in bottom.get_ylabel() and "(h)" in bottom.get_xlabel()
    meas = _line(top, "measured")
    (sim_line,) = [ln for ln in top.get_lines() if ln.get_label().startswith("simulated")]
    sim = np.asarray(simulate(fit.model, test, c.ocv).voltage_v)
    np.testing.assert_allclose(meas.get_xdata(), (test.time_s - test.time_s[0]) / 3600.0)
    np.testing.assert_allclose(meas.get_ydata(), test.voltage_v)
    np.testing.assert_allclose(sim_line.get_ydata(), sim)
    np.testing.assert_allclose(bottom.get_lines()[0].get_ydata(), 1e3 * (sim - test.voltage_v))
    rms = next(s.rms_mv for s in scores if s.file == "pulse_15C.csv")
    assert f"{rms:.2f} mV" in fig.get_suptitle() and f"{rms:.2f} mV" in sim_line.get_label()
    # an isothermal model runs on its own temperature only; the LPV model only inside its grid
    assert len(plots.voltage_fit(fit.isothermal[0].model, c.tests[0], c.ocv).axes) == 2
    with pytest.raises(LpvjaxError, match="identified at 15 degC"):
        plots.voltage_fit(fit.isothermal[0].model, c.select(role="validate", temperature_c=35.0)[0], c.ocv)
    hot = eqx.tree_at(lambda t: t.temperature_c, test, 50.0)
    with pytest.raises(LpvjaxError, match="outside the model's range"):
        plots.voltage_fit(fit.model, hot, c.ocv)


def test_extended_model_simulates_its_effects_and_plots_its_base(setup):
    from lpvjax.effects import ButlerVolmer, ExtendedModel

    c, fit = setup
    ext = ExtendedModel(fit.model, (ButlerVolmer(jnp.asarray(1.5)),))
    test = c.select(role="validate", temperature_c=15.0)[0]
    fig = plots.voltage_fit(ext, test, c.ocv)
    (sim_line,) = [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith("simulated")]
    with_effect = np.asarray(simulate(ext, test, c.ocv).voltage_v)
    np.testing.assert_allclose(sim_line.get_ydata(), with_effect)
    assert np.max(np.abs(with_effect - np.asarray(simulate(fit.model, test, c.ocv).voltage_v))) > 1e-3
    # the parameter figures show the base model's parameters
    for a, b in zip(plots.r0_vs_soc(ext, 15.0).axes[0].get_lines(), plots.r0_vs_soc(fit.model, 15.0).axes[0].get_lines()):
        np.testing.assert_array_equal(a.get_ydata(), b.get_ydata())


def test_r0_vs_soc_lpv_and_isothermal(setup):
    _, fit = setup
    z = np.linspace(0.0, 1.0, 101)
    fig = plots.r0_vs_soc(fit.model, 25.0)
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    assert "(mOhm)" in ax.get_ylabel() and "SoC (%)" == ax.get_xlabel() and "25" in ax.get_title()
    expect = _model_r0(fit.model, z, 25.0)
    for d, name in enumerate(("charge", "discharge")):
        ln = _line(ax, name)
        np.testing.assert_allclose(ln.get_xdata(), 100.0 * z)
        np.testing.assert_allclose(ln.get_ydata(), 1e3 * expect[d], rtol=1e-9)
    # and the curve is the synthetic cell's true R0 at 25 degC, between the fitted 15 and 35 degC
    truth = true_parameters(a123_like_params((15.0, 35.0)), 25.0, z[10:91])
    for d, true_r0 in enumerate((truth.r0_charge_ohm, truth.r0_discharge_ohm)):
        np.testing.assert_allclose(expect[d, 10:91], true_r0, rtol=0.05)
    # at a grid temperature the LPV model and its isothermal model draw the same curve
    iso = fit.isothermal[1].model
    zs = np.linspace(0.05, 0.95, 19)
    ec = equivalent_circuit(iso, zs)
    for fig_ in (plots.r0_vs_soc(iso, soc=zs), plots.r0_vs_soc(fit.isothermal[1], 35.0, soc=zs),
                 plots.r0_vs_soc(fit.model, 35.0, soc=zs), plots.r0_vs_soc(ec, 35.0)):
        for d, name in enumerate(("charge", "discharge")):
            np.testing.assert_allclose(_line(fig_.axes[0], name).get_ydata(), 1e3 * ec.r0_ohm[d], rtol=1e-9)


def test_r0_vs_soc_errors(setup):
    _, fit = setup
    with pytest.raises(LpvjaxError, match="needs a temperature"):
        plots.r0_vs_soc(fit.model)
    with pytest.raises(LpvjaxError, match="outside the model's range"):
        plots.r0_vs_soc(fit.model, 50.0)
    with pytest.raises(LpvjaxError, match="identified at 15 degC"):
        plots.r0_vs_soc(fit.isothermal[0].model, 25.0)
    unstable = eqx.tree_at(lambda m: m.A, fit.isothermal[0].model, -fit.isothermal[0].model.A)
    with pytest.raises(LpvjaxError, match="no RC reading"):
        plots.r0_vs_soc(unstable)
    with pytest.raises(LpvjaxError, match="no RC reading"):
        plots.time_constants(unstable)
    with pytest.raises(LpvjaxError, match="strictly increasing"):
        plots.r0_vs_soc(fit.model, 25.0, soc=[0.5, 0.2])


def test_r0_surface(setup):
    _, fit = setup
    m = fit.model
    z, temps = np.linspace(0.0, 1.0, 51), np.linspace(15.0, 35.0, 61)
    data = {}
    for direction in ("charge", "discharge"):
        fig = plots.r0_surface(m, direction)
        assert isinstance(fig, Figure) and len(fig.axes) == 2  # the contour and its colour bar
        ax, cax = fig.axes
        assert ax.get_xlabel() == "SoC (%)" and "\N{DEGREE SIGN}C" in ax.get_ylabel() and direction in ax.get_title()
        assert "(mOhm)" in cax.get_ylabel()
        filled = [cs for cs in ax.collections if getattr(cs, "filled", False)]
        assert len(filled) == 1
        d = ("charge", "discharge").index(direction)
        expect = 1e3 * _model_r0(m, z[None, :], temps[:, None])[d]
        np.testing.assert_allclose([filled[0].zmin, filled[0].zmax], [expect.min(), expect.max()], rtol=1e-9)
        np.testing.assert_allclose(_line(ax, "identified temperatures").get_ydata(), [15.0, 35.0])
        data[direction] = (filled[0].zmin, filled[0].zmax)
    assert data["charge"] != data["discharge"]
    one = plots.r0_surface(m, 1)
    assert [c.zmax for c in one.axes[0].collections if getattr(c, "filled", False)] == [data["discharge"][1]]
    with pytest.raises(LpvjaxError, match="direction"):
        plots.r0_surface(m, "up")
    with pytest.raises(LpvjaxError, match="direction"):
        plots.r0_surface(m, 2)
    with pytest.raises(LpvjaxError, match="outside the model's range"):
        plots.r0_surface(m, 0, temperatures_c=[10.0, 20.0])
    with pytest.raises(LpvjaxError, match="at least two"):
        plots.r0_surface(fit.isothermal[0].model, 0)


def test_time_constants(setup):
    _, fit = setup
    m = fit.model
    fig = plots.time_constants(m)
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and ax.get_ylabel().endswith("(s)") and "\N{DEGREE SIGN}C" in ax.get_xlabel()
    tau_grid = np.exp(np.asarray(m.log_tau))
    for k in range(m.order):
        pts = _line(ax, rf"$\tau_{{{k + 1}}}$ identified")
        np.testing.assert_allclose(pts.get_xdata(), [15.0, 35.0])
        np.testing.assert_allclose(pts.get_ydata(), tau_grid[:, k])
        ln = _line(ax, rf"$\tau_{{{k + 1}}}$ interpolated")
        t, y = np.asarray(ln.get_xdata()), np.asarray(ln.get_ydata())
        np.testing.assert_allclose(y[[0, -1]], tau_grid[:, k], rtol=1e-12)
        mid = np.argmin(np.abs(t - 25.0))
        np.testing.assert_allclose(y[mid], np.asarray(_model_tau(m, jnp.asarray(t[mid])))[k], rtol=1e-12)
    assert np.all(np.diff(tau_grid, axis=1) > 0)
    no_rc = eqx.tree_at(lambda x: (x.log_tau, x.r_coef), m, (jnp.zeros((2, 0)), jnp.zeros((2, 0, 2, m.knots.size + 1))))
    with pytest.raises(LpvjaxError, match="no RC branch"):
        plots.time_constants(no_rc)


def test_rms_table_figure(scores):
    fig = plots.rms_table_figure(scores)
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    assert "(mV)" in ax.get_ylabel()
    np.testing.assert_allclose([p.get_height() for p in ax.patches], [s.rms_mv for s in scores])
    assert ax.get_xticklabels()[0].get_text() == "step_15C.csv\n(fit)"
    # subspace vs refined: dicts in another order are matched by file name
    after = [dict(s.as_dict(), rms_mv=0.5 * s.rms_mv) for s in reversed(scores)]
    fig2 = plots.rms_table_figure(scores, after)
    heights = [p.get_height() for p in fig2.axes[0].patches]
    np.testing.assert_allclose(heights, [s.rms_mv for s in scores] + [0.5 * s.rms_mv for s in scores])
    assert [t.get_text() for t in fig2.legends[0].get_texts()] == ["subspace", "refined"]
    assert "subspace vs refined" in fig2.axes[0].get_title()
    with pytest.raises(LpvjaxError, match="same tests"):
        plots.rms_table_figure(scores, after[1:])
    with pytest.raises(LpvjaxError, match="empty"):
        plots.rms_table_figure([])
    with pytest.raises(LpvjaxError, match="TestScores"):
        plots.rms_table_figure([1.0, 2.0])


def test_save_all_writes_pngs(setup, scores, tmp_path):
    c, fit = setup
    figs = {
        "singular_values": plots.singular_values(fit),
        "voltage_fit": plots.voltage_fit(fit.model, c.tests[0], c.ocv),
        "r0_vs_soc": plots.r0_vs_soc(fit.model, 25.0),
        "r0_surface_charge": plots.r0_surface(fit.model, 0),
        "time_constants": plots.time_constants(fit.model),
        "rms": plots.rms_table_figure(scores),
    }
    for fig in figs.values():
        assert all(t is not None for t in _texts(fig))
    paths = plots.save_all(figs, tmp_path / "figs")
    assert [p.name for p in paths] == [f"{n}.png" for n in figs]
    for p, fig in zip(paths, figs.values()):
        head = p.read_bytes()[:24]
        assert p.stat().st_size > 5000 and head[:8] == b"\x89PNG\r\n\x1a\n"
        w, h = struct.unpack(">II", head[16:24])
        assert (w, h) == tuple(round(x * 120) for x in fig.get_size_inches())
    with pytest.raises(LpvjaxError, match="plain file name"):
        plots.save_all({"../x": figs["rms"]}, tmp_path)
    with pytest.raises(LpvjaxError, match="not a matplotlib Figure"):
        plots.save_all({"x": "not a figure"}, tmp_path)


def test_plots_never_use_pyplot():
    src = Path(plots.__file__).read_text()
    assert "import pyplot" not in src and "matplotlib.pyplot" not in src and "plt." not in src


# --------------------------------------------------------------------------
# discrepancy localisation


@pytest.fixture(scope="module")
def records(setup):
    c, fit = setup
    ocv = campaign_ocv(c)
    return [residual_record(t, simulate(fit.model, t, ocv)) for t in c.tests]


def _axes_by_title(fig):
    return {ax.get_title(): ax for ax in fig.axes if ax.get_title()}


def _no_overlapping_ticks(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        labels = [t for t in ax.get_xticklabels() if t.get_text()]
        for a, b in itertools.pairwise(labels):
            angle = np.deg2rad(a.get_rotation())
            if angle == 0:
                assert not a.get_window_extent(renderer).overlaps(b.get_window_extent(renderer)), ax.get_title()
            else:  # parallel slanted labels: their distance across the slant must exceed a line of text
                x_a, x_b = (ax.transData.transform((t.get_position()[0], 0))[0] for t in (a, b))
                assert (x_b - x_a) * np.sin(angle) > a.get_fontsize() * fig.dpi / 72.0, ax.get_title()


def test_discrepancy_report(records):
    loc = localise(records)
    fig = plots.discrepancy_report(loc)
    assert isinstance(fig, Figure)
    panels = _axes_by_title(fig)
    assert len(fig.axes) == 8  # six bar panels, the current x temperature heat map and its colour bar
    for title, table in (("RMS by SoC band", "soc"), ("RMS by soak temperature", "temperature"),
                         ("RMS by current direction and C-rate", "current"),
                         ("RMS by time since the last current-direction change", "since_direction_change"),
                         ("RMS at rest vs under load", "rest_load")):
        ax = panels[title]
        assert ax.get_ylabel() == "RMS residual (mV)" and ax.get_xlabel()
        np.testing.assert_allclose([p.get_height() for p in ax.patches],
                                   [r.rms_mv if r.n else 0.0 for r in loc[table]])
        assert len(ax.get_xticklabels()) == len(loc[table])
    assert panels["RMS by SoC band"].get_xlabel() == "SoC band (%)"
    assert "\N{DEGREE SIGN}C" in panels["RMS by soak temperature"].get_xlabel()
    assert "(s)" in panels["RMS by time since the last current-direction change"].get_xlabel()
    freq = next(ax for t, ax in panels.items() if t.startswith("Residual energy by frequency"))
    assert freq.get_ylabel() == "share of squared error (%)" and "(Hz)" in freq.get_xlabel()
    np.testing.assert_allclose([p.get_height() for p in freq.patches], [100 * r.share for r in loc["frequency"]])
    assert freq.get_xticklabels()[0].get_text() == "mean (DC)"
    heat = next(ax for t, ax in panels.items() if t.startswith("RMS (mV) by current"))
    assert "\N{DEGREE SIGN}C" in heat.get_xlabel() and heat.get_ylabel() == "current direction and C-rate"
    assert f"{loc.overall.rms_mv:.2f} mV" in fig.get_suptitle()
    assert all(t for t in _texts(fig)[:1])
    _no_overlapping_ticks(fig)
    # without a cross table: the six bar panels only
    assert len(plots.discrepancy_report(localise(records, crosses=())).axes) == 6
    assert len(plots.discrepancy_report(localise(records[:1])).axes) == 6  # one temperature: the map would repeat
    with pytest.raises(LpvjaxError, match="expected a Localisation"):
        plots.discrepancy_report({"tables": {}})


def test_residual_comparison(records):
    rec = records[0]
    after = 0.5 * rec.residual_v
    fig = plots.residual_comparison(rec.time_s, rec.residual_v, after)
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    assert ax.get_xlabel() == "time (h)" and "(mV)" in ax.get_ylabel()
    rms_b = 1e3 * np.sqrt(np.mean(rec.residual_v**2))
    before_line = _line(ax, f"before (RMS {rms_b:.2f} mV)")
    after_line = _line(ax, f"after (RMS {rms_b / 2:.2f} mV)")
    np.testing.assert_allclose(before_line.get_xdata(), (rec.time_s - rec.time_s[0]) / 3600.0)
    np.testing.assert_allclose(before_line.get_ydata(), 1e3 * rec.residual_v)
    np.testing.assert_allclose(after_line.get_ydata(), 1e3 * after)
    assert f"{rms_b:.2f} -> {rms_b / 2:.2f} mV" in fig.get_suptitle()
    # a list of tests: one panel each, named
    many = plots.residual_comparison([r.time_s for r in records[:3]], [r.residual_v for r in records[:3]],
                                     [0.1 * r.residual_v for r in records[:3]], labels=("plain", "repaired"),
                                     names=[r.source for r in records[:3]], title="repair")
    assert len(many.axes) == 3 and many.get_suptitle() == "repair"
    for ax, r in zip(many.axes, records[:3]):
        assert ax.get_title(loc="right") == r.source and ax.get_xlabel() == "time (h)"
        assert ax.get_legend().get_texts()[0].get_text().startswith("plain (RMS ")
    with pytest.raises(LpvjaxError, match="same length"):
        plots.residual_comparison(rec.time_s, rec.residual_v, after[:-1])
    with pytest.raises(LpvjaxError, match="residual_after_v sample 3"):
        plots.residual_comparison(rec.time_s, rec.residual_v, np.where(np.arange(after.size) == 3, np.nan, after))
    with pytest.raises(LpvjaxError, match="lists of the same length"):
        plots.residual_comparison([rec.time_s], [rec.residual_v], after)


def test_discrepancy_pngs(records, tmp_path):
    loc = localise(records)
    figs = {"discrepancy": plots.discrepancy_report(loc),
            "residual_comparison": plots.residual_comparison(records[0].time_s, records[0].residual_v,
                                                             0.5 * records[0].residual_v)}
    for p in plots.save_all(figs, tmp_path):
        assert p.stat().st_size > 5000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
