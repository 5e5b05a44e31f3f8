"""Command line: fit, validate (--json), simulate, help texts, exit codes, errors without tracebacks."""

import json

import numpy as np
import pytest

from lpvjax.cli import main
from lpvjax.synthetic import write_campaign


@pytest.fixture(scope="module")
def small_campaign(tmp_path_factory):
    return write_campaign(tmp_path_factory.mktemp("camp") / "c", temperatures=(15.0, 35.0), seed=3)


@pytest.fixture(scope="module")
def fitted(small_campaign, tmp_path_factory):
    model = tmp_path_factory.mktemp("model") / "m.json"
    assert main(["fit", str(small_campaign), "--order", "2", "--block-rows", "20", "-o", str(model)]) == 0
    return model


def test_fit_validate_json(small_campaign, fitted, capsys):
    model = fitted
    doc = json.loads(model.read_text())
    assert doc["metadata"]["kind"] == "subspace" and doc["metadata"]["order"] == 2
    assert main(["validate", str(model), str(small_campaign), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    files = {t["file"]: t for t in doc["tests"]}
    assert set(files) == {"step_15C.csv", "step_35C.csv", "pulse_15C.csv", "pulse_35C.csv"}
    for t in doc["tests"]:
        assert set(t) == {"file", "role", "temperature_c", "rms_mv", "rms_mv_soc_5_95", "knee_trimmed_s"}
        assert 0.5 < t["rms_mv"] < 3.0  # 1 mV noise in the synthetic data
    assert files["pulse_15C.csv"]["role"] == "validate"
    # the knot search's rounds are in the file (on this equivalent-circuit cell it adds nothing)
    rounds = doc_meta(model)["knot_search"]
    assert rounds and all(line.startswith("knot ") for line in rounds) and rounds[-1].endswith("not added")


def doc_meta(model):
    return json.loads(model.read_text())["metadata"]


def test_validate_names_tests_beyond_the_fitted_c_rates_from_the_model_file(small_campaign, fitted, tmp_path, capsys):
    reach = doc_meta(fitted)["fit_c_rate_max"]
    assert set(reach) == {"15", "35"} and all(1.8 < d["discharge"] <= 2.0 for d in reach.values())
    assert main(["validate", str(fitted), str(small_campaign)]) == 0
    err = capsys.readouterr().err
    assert "2 test(s) reach C-rates beyond those of the fit tests" in err and "pulse_35C.csv (35 degC)" in err
    # the file's record is used: a model fitted up to 5 C gets no warning on the same campaign
    doc = json.loads(fitted.read_text())
    doc["metadata"]["fit_c_rate_max"] = {k: {"charge": 5.0, "discharge": 5.0} for k in reach}
    wide = tmp_path / "wide.json"
    wide.write_text(json.dumps(doc))
    assert main(["validate", str(wide), str(small_campaign)]) == 0
    assert "beyond those of the fit tests" not in capsys.readouterr().err
    # a malformed record is ignored: the campaign's own fit tests stand in
    doc["metadata"]["fit_c_rate_max"] = {"15": {"charge": "lots", "discharge": -1}}
    wide.write_text(json.dumps(doc))
    assert main(["validate", str(wide), str(small_campaign)]) == 0
    err = capsys.readouterr().err
    assert "2 test(s) reach C-rates beyond" in err
    assert "metadata 'fit_c_rate_max' is not a table of C-rates" in err and "lots" not in err  # said, not echoed


def test_fixed_knots_skips_the_knot_search(small_campaign, tmp_path, capsys):
    model = tmp_path / "f.json"
    assert main(["fit", str(small_campaign), "--order", "2", "--block-rows", "20", "--fixed-knots", "--linear-current",
                 "-o", str(model)]) == 0
    assert doc_meta(model)["knot_search"] == [] and "knot 0." not in capsys.readouterr().err


def test_fit_refine(small_campaign, tmp_path, capsys):
    model = tmp_path / "r.json"
    assert main(["fit", str(small_campaign), "--order", "2", "--block-rows", "20", "--refine", "--max-steps", "30",
                 "-o", str(model)]) == 0
    cap = capsys.readouterr()
    assert "refinement: converged" in cap.err and "RMS after/mV" in cap.out
    # the equivalent-circuit campaign has no solid diffusion: tried, refitted, and not added
    assert "trying solid_diffusion on the fit tests" in cap.err and "not added solid_diffusion" in cap.err
    meta = json.loads(model.read_text())["metadata"]
    assert meta["kind"] == "refined" and "effects_added" not in meta


def test_fit_effects_option_names_library_effects_or_none(small_campaign, tmp_path, capsys):
    out = tmp_path / "n.json"
    assert main(["fit", str(small_campaign), "--order", "2", "--block-rows", "20", "--refine", "--max-steps", "3",
                 "--effects", "none", "-o", str(out)]) == 0
    assert "trying" not in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["fit", str(small_campaign), "--refine", "--effects", "solid_difusion", "-o", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unknown effect 'solid_difusion'" in err and "solid_diffusion" in err


def test_bad_input_exit_code_2(small_campaign, tmp_path, capsys):
    assert main(["fit", str(tmp_path / "missing"), "--order", "2", "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "campaign.json: not found" in err and "Traceback" not in err
    assert main(["fit", str(small_campaign), "--soc-knots", "0.95", "--order", "1", "-o", str(tmp_path / "y.json")]) == 2
    assert "at or above the highest SoC" in capsys.readouterr().err


def test_validate_outside_temperature_range(fitted, tmp_path, capsys):
    other = write_campaign(tmp_path / "cold", temperatures=(-5.0,), seed=1)
    model = fitted
    assert main(["validate", str(model), str(other)]) == 2
    assert "outside the model's range [15, 35]" in capsys.readouterr().err
    assert main(["validate", str(model), str(other), "--extrapolate"]) == 0


def test_failed_refinement_exit_1_keeps_subspace_model(small_campaign, tmp_path, capsys, monkeypatch):
    import importlib

    refine_module = importlib.import_module("lpvjax.refine")  # the module, not the re-exported function
    Status = refine_module.Status

    real = refine_module.refine

    def failing(model, tests, ocv, **kw):
        res = real(model, tests, ocv, **{**kw, "max_steps": 1})
        fields = {f: getattr(res, f) for f in res.__dataclass_fields__}
        return type(res)(**{**fields, "status": Status.FAILED, "message": "failed: injected"})

    monkeypatch.setattr(refine_module, "refine", failing)
    out = tmp_path / "f.json"
    code = main(["fit", str(small_campaign), "--order", "2", "--block-rows", "20", "--refine", "-o", str(out)])
    assert code == 1
    assert "holds the unrefined subspace model" in capsys.readouterr().err
    meta = json.loads(out.read_text())["metadata"]
    assert meta["kind"] == "subspace" and meta["refinement_status"] == "failed: injected"


def test_plot_writes_figures(small_campaign, fitted, tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["plot", str(fitted), str(small_campaign), "-o", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"time_constants.png", "rms.png", "r0_surface_charge.png", "r0_vs_soc_15C.png",
            "voltage_pulse_35C.png"} <= names
    assert all((out / n).stat().st_size > 5000 for n in names)


def _read_csv(path):
    header = path.read_text().splitlines()[0].split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1)


def test_simulate_campaign_test_writes_csv(small_campaign, fitted, tmp_path, capsys):
    out = tmp_path / "sim.csv"
    assert main(["simulate", str(fitted), str(small_campaign), "--test", "pulse_15C.csv", "-o", str(out)]) == 0
    cap = capsys.readouterr()
    assert "RMS/mV" in cap.out and "pulse_15C.csv" in cap.out and f"wrote {out}" in cap.err
    rms = float(cap.out.splitlines()[-1].split()[2])
    assert 0.5 < rms < 3.0  # 1 mV noise
    header, data = _read_csv(out)
    assert header == ["time_s", "current_a", "voltage_v", "overvoltage_v", "soc", "measured_voltage_v", "error_v"]
    err = data[:, 2] - data[:, 5]
    np.testing.assert_allclose(data[:, 6], err, atol=1e-8)
    assert abs(1e3 * np.sqrt(np.mean(err**2)) - rms) < 0.01  # the printed RMS is the file's
    assert data[0, 4] == pytest.approx(0.9)

    folder = tmp_path / "all"  # every fit/validate test, one CSV each
    assert main(["simulate", str(fitted), str(small_campaign), "-o", str(folder)]) == 0
    assert {f.name for f in folder.iterdir()} == {"step_15C.csv", "step_35C.csv", "pulse_15C.csv", "pulse_35C.csv"}
    assert main(["simulate", str(fitted), str(small_campaign), "-o", str(small_campaign)]) == 2
    assert "would overwrite the input" in capsys.readouterr().err


def test_simulate_unknown_test_lists_available(small_campaign, fitted, capsys):
    assert main(["simulate", str(fitted), str(small_campaign), "--test", "pulse_25C.csv"]) == 2
    err = capsys.readouterr().err
    assert "no test named 'pulse_25C.csv'" in err and "step_15C.csv" in err and "pulse_35C.csv" in err
    assert "Traceback" not in err


def test_simulate_profile_csv(small_campaign, fitted, tmp_path, capsys):
    header, data = _read_csv(small_campaign / "pulse_35C.csv")
    t, i, v = (data[:, header.index(c)] for c in ("time_s", "current_a", "voltage_v"))
    profile = tmp_path / "profile.csv"
    np.savetxt(profile, np.c_[t, i], delimiter=",", header="time_s,current_a", comments="", fmt="%.10g")
    out = tmp_path / "p.csv"
    args = ["simulate", str(fitted), str(profile), "--ocv", str(small_campaign), "--initial-soc", "0.9"]
    assert main([*args, "--temperature", "35", "-o", str(out)]) == 0
    h, sim = _read_csv(out)
    assert h == ["time_s", "current_a", "voltage_v", "overvoltage_v", "soc"]  # nothing measured to compare
    assert 1e3 * np.sqrt(np.mean((sim[:, 2] - v) ** 2)) < 3.0
    capsys.readouterr()
    assert main(args) == 2  # no temperature
    assert "--temperature" in capsys.readouterr().err
    assert main([*args, "--temperature", "35"]) == 2  # no voltage and no -o: nothing to show
    assert "give -o" in capsys.readouterr().err
    assert main(["simulate", str(fitted), str(profile), "--temperature", "35", "--initial-soc", "0.9"]) == 2
    assert "--ocv" in capsys.readouterr().err
    assert main([*args, "--temperature", "5", "-o", str(out)]) == 2  # outside [15, 35] degC
    assert "--extrapolate" in capsys.readouterr().err


def test_simulate_bad_csv_exit_2(small_campaign, fitted, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,current_a\n0,0\n1,1\n")
    args = ["simulate", str(fitted), str(bad), "--ocv", str(small_campaign), "--temperature", "25",
            "--initial-soc", "0.5", "-o", str(tmp_path / "o.csv")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "required column 'time_s' is missing (found 'time'" in err and "Traceback" not in err
    bad.write_text("time_s,current_a\n0,0\n1,x\n")
    assert main(args) == 2
    assert "column 'current_a', line 3" in capsys.readouterr().err
    assert main(["simulate", str(fitted), str(tmp_path / "none.csv")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["simulate", str(fitted), str(small_campaign), "--temperature", "25"]) == 2
    assert "only for a profile CSV" in capsys.readouterr().err


@pytest.mark.parametrize("command", [None, "demo", "fit", "validate", "simulate", "plot"])
def test_help_has_examples_and_exit_codes(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"] if command else ["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "examples:\n  lpvjax" in out  # the raw formatter keeps the example lines
    assert f"lpvjax {command}" in out if command else True
    assert "exit codes: 0 success, 1" in out and "2 bad input" in out


def test_debug_after_the_command(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "m.json"), str(tmp_path), "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "model file not found" in err
    assert main(["validate", str(tmp_path / "m.json"), str(tmp_path)]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_rms_table():
    from lpvjax.pipeline import RMS_TABLE_HEADER, TestScore, rms_table

    def score(file, role, temp, rms):
        return TestScore(file, role, temp, rms, rms + 0.5)

    before = [score("s5", "fit", 5.0, 2.0), score("s25", "fit", 25.0, 1.5), score("p25", "validate", 25.0, 3.0),
              score("d25", "validate", 25.0, 4.0)]
    after = [score(s.file, s.role, s.temperature_c, s.rms_mv / 2) for s in before]
    rows = rms_table(before, after)
    assert len(RMS_TABLE_HEADER) == 5
    assert rows[0] == (5.0, 2.0, 1.0, None, None)
    t, fb, fa, vb, va = rows[1]
    assert (t, fb, fa) == (25.0, 1.5, 0.75)
    assert vb == pytest.approx(np.sqrt((9 + 16) / 2)) and va == pytest.approx(vb / 2)  # quadratic mean
    assert rms_table(before, after, [25.0, 45.0])[1] == (45.0, None, None, None, None)
    assert rms_table(before, after, [5.0], field="rms_mv_soc_5_95")[0][1:3] == (2.5, 1.5)


def test_validate_time_split(small_campaign, tmp_path, capsys):
    assert main(["validate", "--time-split", "0.6", str(small_campaign), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["holdout"] == "time split 0.6"
    rows = {r["file"]: r for r in doc["tests"]}
    assert set(rows) == {"step_15C.csv", "step_35C.csv"}
    for r in rows.values():
        # its own model class with 1 mV noise: the fitted 60 % sit at the noise floor; the step test
        # runs 90 % -> 10 % SoC, so the held-out rest lies below the fitted SoC range (flagged) and
        # the spline is extrapolated there: a few mV, not the noise floor
        assert 0.5 < r["fit_rms_mv"] < 1.5 and r["extrapolated_soc"], r
        assert r["fit_rms_mv"] < r["heldout_rms_mv"] < 10.0, r
    assert main(["validate", "--time-split", "0.6", str(tmp_path / "m.json"), str(small_campaign)]) == 2
    assert "give only the campaign folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["validate", "--time-split", "1.2", str(small_campaign)])
    assert e.value.code == 2 and "in [0.05, 0.95]" in capsys.readouterr().err
    assert main(["validate", "--leave-one-temperature-out", "--refine-steps", "5", str(small_campaign)]) == 2
    assert "--refine-steps and --add-effect apply only with --time-split" in capsys.readouterr().err
    assert main(["validate", "--time-split", "0.6", "--add-effect", "hysterisis", str(small_campaign)]) == 2
    err = capsys.readouterr().err
    assert "unknown effect 'hysterisis'" in err and "Did you mean 'hysteresis'?" in err
    assert main(["validate", "--time-split", "0.6", "--add-effect", "hysteresis", "--add-effect", "hysteresis",
                 str(small_campaign)]) == 2
    assert "more than once" in capsys.readouterr().err


def test_demo_end_to_end(tmp_path, capsys):
    """The README's main command, shortened (2 LM steps, no twin diagnosis): every stage runs."""
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--order", "2", "--max-steps", "2", "--no-diagnosis"]) == 0
    printed = capsys.readouterr().out
    assert "Table 1 layout" in printed and "total (wall clock)" in printed
    for name in ("model_subspace.json", "model_refined.json"):
        assert json.loads((out / name).read_text())["metadata"]["kind"] in ("subspace", "refined")
    assert len(list((out / "figures").glob("*.png"))) == 7


@pytest.mark.slow
def test_demo_twin_diagnosis_runs_in_its_own_process(tmp_path, capsys):
    """The discrepancy stage runs in a spawned process beside the main stages; its report and files come back."""
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--order", "2", "--max-steps", "2"]) == 0
    printed = capsys.readouterr().out
    assert "named: hysteresis" in printed and "(in parallel, second core)" in printed
    meta = json.loads((out / "model_repaired.json").read_text())["metadata"]
    assert meta["effects_added"] == ["hysteresis"]
    assert (out / "figures" / "discrepancy_report.png").is_file()


def test_a_failed_effect_search_keeps_the_refined_model(small_campaign, tmp_path, capsys, monkeypatch):
    import importlib

    from lpvjax.errors import DiagnoseError

    diagnose_module = importlib.import_module("lpvjax.diagnose")

    def failing(*a, **k):
        raise DiagnoseError("cannot score 'solid_diffusion' on these tests: injected.")

    monkeypatch.setattr(diagnose_module, "find_effects", failing)
    out = tmp_path / "r.json"
    assert main(["fit", str(small_campaign), "--order", "2", "--block-rows", "20", "--refine", "--max-steps", "3",
                 "-o", str(out)]) == 0
    assert "the effect search stopped: cannot score 'solid_diffusion' on these tests: injected." in capsys.readouterr().err
    meta = json.loads(out.read_text())["metadata"]
    assert meta["kind"] == "refined" and "effect search stopped" in meta["refinement_status"]
