"""Command line: fit, validate (--json), exit codes, errors without tracebacks."""

import json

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
        assert set(t) == {"file", "role", "temperature_c", "rms_mv", "rms_mv_soc_5_95"}
        assert 0.5 < t["rms_mv"] < 3.0  # 1 mV noise in the synthetic data
    assert files["pulse_15C.csv"]["role"] == "validate"


def test_fit_refine(small_campaign, tmp_path, capsys):
    model = tmp_path / "r.json"
    assert main(["fit", str(small_campaign), "--order", "2", "--block-rows", "20", "--refine", "--max-steps", "30",
                 "-o", str(model)]) == 0
    cap = capsys.readouterr()
    assert "refinement: converged" in cap.err and "RMS after/mV" in cap.out
    assert json.loads(model.read_text())["metadata"]["kind"] == "refined"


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

    real = refine_module.refine

    def failing(model, tests, ocv, **kw):
        res = real(model, tests, ocv, **{**kw, "max_steps": 1})
        return type(res)(**{**{f: getattr(res, f) for f in res.__dataclass_fields__}, "status": "failed: injected"})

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
