"""Reliability and security (issue 10): no file outside the campaign, no lost file, no silent garbage.

Every case is a small synthetic campaign written into ``tmp_path``; nothing here identifies a model.
"""

import errno
import json
import os
import subprocess
import sys
import textwrap
import warnings

import equinox as eqx
import numpy as np
import pytest

from lpvjax import _io
from lpvjax.campaign import load_campaign, read_ocv_csv, save_campaign
from lpvjax.cli import main
from lpvjax.errors import DataError, DataWarning, LpvjaxError
from lpvjax.model import LPVModel
from lpvjax.serialization import ModelFileError, json_safe, load_model, save_model

SECRET = "LPVJAX_SECRET_TOKEN=hunter2"


# --------------------------------------------------------------------------
# a tiny campaign


def _csv_text(n=300, dt=1.0, sep=",", decimal=".", extra_header="", t0=0.0):
    t = t0 + dt * np.arange(n)
    i = np.where((np.arange(n) // 20) % 2 == 0, 1.0, -0.5)
    v = 3.3 - 0.01 * i
    head = sep.join(["time_s", "current_a", "voltage_v"]) + (sep + extra_header if extra_header else "")
    rows = []
    for a, b, c in zip(t, i, v):
        cells = [repr(float(a)), repr(float(b)), f"{c:.4f}"]
        if decimal != ".":
            cells = [x.replace(".", decimal) for x in cells]
        rows.append(sep.join(cells) + (sep + "x" if extra_header else ""))
    return head + "\n" + "\n".join(rows) + "\n"


def _ocv_text(values=None, temps=(25.0,)):
    z = np.linspace(0.0, 1.0, 11)
    lines = ["soc,temperature_c,ocv_v"]
    for temp in temps:
        v = 3.0 + 0.6 * z if values is None else values
        lines += [f"{a:g},{temp:g},{b:.6g}" for a, b in zip(z, v)]
    return "\n".join(lines) + "\n"


def _write(folder, datasets=None, manifest=None, csv=None, ocv=None):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "test.csv").write_text(_csv_text() if csv is None else csv)
    (folder / "ocv.csv").write_text(_ocv_text() if ocv is None else ocv)
    meta = {"cell": "tiny", "capacity_ah": 2.0, "ocv": "ocv.csv",
            "datasets": datasets or [{"file": "test.csv", "temperature_c": 25.0, "initial_soc": 0.5, "role": "fit"}]}
    meta.update(manifest or {})
    (folder / "campaign.json").write_text(json.dumps(meta))
    return folder


@pytest.fixture
def camp(tmp_path):
    return _write(tmp_path / "camp")


def _entry(**kw):
    return {"file": "test.csv", "temperature_c": 25.0, "initial_soc": 0.5, "role": "fit", **kw}


def test_tiny_campaign_loads(camp):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = load_campaign(camp)
    assert c.tests[0].n_samples == 300


# --------------------------------------------------------------------------
# security: paths, no echo of arbitrary files


@pytest.fixture
def secret(tmp_path):
    p = tmp_path / "private.txt"
    p.write_text(SECRET + "\n" + "x" * 500 + "\n")
    return p


@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_dataset_outside_campaign_refused_without_echo(tmp_path, secret, how):
    folder = _write(tmp_path / "a" / "camp")
    name = {"absolute": str(secret), "dotdot": "../../private.txt", "symlink": "link.csv"}[how]
    if how == "symlink":
        (folder / "link.csv").symlink_to(secret)
    _write(folder, datasets=[_entry(file=name)])
    with pytest.raises(DataError) as e:
        load_campaign(folder)
    msg = str(e.value)
    assert "campaign.json, datasets[0]" in msg and "outside the campaign folder" in msg and "--allow-outside" in msg
    assert "hunter2" not in msg and "SECRET" not in msg


def test_ocv_outside_campaign_refused(tmp_path, secret):
    folder = _write(tmp_path / "a" / "camp", manifest={"ocv": str(secret)})
    with pytest.raises(DataError, match=r"campaign.json: 'ocv' names .*outside the campaign folder") as e:
        load_campaign(folder)
    assert "hunter2" not in str(e.value)


def test_valid_csv_outside_needs_opt_in(tmp_path, capsys):
    shared = tmp_path / "shared"
    shared.mkdir()
    (shared / "ocv.csv").write_text(_ocv_text())
    folder = _write(tmp_path / "camp", manifest={"ocv": "../shared/ocv.csv"})
    with pytest.raises(DataError, match="outside the campaign folder"):
        load_campaign(folder)
    c = load_campaign(folder, allow_outside=True)
    assert c.ocv is not None
    # the CLI flag: simulate reads the campaign (refused without the flag, before any model is needed)
    assert main(["simulate", str(tmp_path / "none.json"), str(folder)]) == 2
    assert "model file not found" in capsys.readouterr().err
    model = tmp_path / "m.json"
    _tiny_model_file(model)
    assert main(["simulate", str(model), str(folder)]) == 2
    assert "outside the campaign folder" in capsys.readouterr().err


def test_non_csv_file_is_not_quoted(tmp_path, secret):
    folder = _write(tmp_path / "camp")
    (folder / "notes.txt").write_text(SECRET + "\nmore private text\n")
    _write(folder, datasets=[_entry(file="notes.txt")])
    with pytest.raises(DataError, match=r"notes.txt, line 1: is not a CSV header naming the columns") as e:
        load_campaign(folder)
    assert "hunter2" not in str(e.value)
    (folder / "bin.csv").write_bytes(b"time_s,current_a,voltage_v\n" + SECRET.encode() + b"\x00\x01\x02\n")
    _write(folder, datasets=[_entry(file="bin.csv")])
    with pytest.raises(DataError, match=r"bin.csv, line 2: holds a NUL byte") as e:
        load_campaign(folder)
    assert "hunter2" not in str(e.value)


def test_quoted_cell_is_short_and_escaped(camp):
    lines = (camp / "test.csv").read_text().splitlines()
    lines[4] = "3.0,\x1b[31m" + "A" * 200 + ",3.3"
    (camp / "test.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"column 'current_a', line 5") as e:
        load_campaign(camp)
    msg = str(e.value)
    assert "\x1b" not in msg and "\\x1b" in msg and "A" * 61 not in msg and "..." in msg


def test_excerpt():
    assert _io.excerpt("abc") == "'abc'"
    long = _io.excerpt("x" * 100 + "\x00")
    assert len(long) <= _io.EXCERPT_CHARS + 5 and long.endswith("...'")
    assert _io.excerpt("a\tb\x07") == "'a\\tb\\x07'"


# --------------------------------------------------------------------------
# decoding and separators


def test_latin1_header_and_bom(camp):
    (camp / "test.csv").write_bytes(_csv_text(extra_header="T/\xb0C").encode("cp1252"))
    assert load_campaign(camp).tests[0].n_samples == 300
    (camp / "test.csv").write_bytes(b"\xef\xbb\xbf" + _csv_text().encode())
    assert load_campaign(camp).tests[0].n_samples == 300


def test_semicolon_and_decimal_comma_detected(camp):
    (camp / "test.csv").write_text(_csv_text(sep=";", decimal=","))
    c = load_campaign(camp)
    np.testing.assert_allclose(c.tests[0].voltage_v[:2], [3.29, 3.29])
    np.testing.assert_allclose(c.tests[0].time_s[:3], [0.0, 1.0, 2.0])


def test_decimal_comma_in_comma_file_refused(camp):
    lines = (camp / "test.csv").read_text().splitlines()
    lines[10] = "9.0,1.0,3,2900"
    (camp / "test.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"test.csv, line 11: has 4 fields, but the header has 3.*decimal comma"):
        load_campaign(camp)


def test_trailing_separators_accepted(camp):
    text = "\n".join(ln + "," for ln in _csv_text().splitlines()) + "\n"
    (camp / "test.csv").write_text(text)
    assert load_campaign(camp).tests[0].n_samples == 300


def test_utf16_file_names_file_and_line(camp):
    (camp / "test.csv").write_bytes(_csv_text().encode("utf-16"))
    with pytest.raises(DataError, match=r"test.csv, line 1: holds a NUL byte.*UTF-8"):
        load_campaign(camp)


# --------------------------------------------------------------------------
# nothing lost: atomic writes


def _tiny_model(interp="arrhenius", temps=(15.0, 35.0), r0=(0.02, 0.012)):
    knots = np.array([0.3, 0.6])
    nt = len(temps)
    r0c = np.zeros((nt, 2, 3))
    r0c[:, :, 0] = np.asarray(r0)[:, None]
    rc = np.zeros((nt, 1, 2, 3))
    rc[..., 0] = 0.01
    return LPVModel(np.asarray(temps, float), knots, np.full((nt, 1), np.log(100.0)), rc, r0c, interp, (0.1, 0.9))


def _tiny_model_file(path, **meta):
    return save_model(_tiny_model(), path, {"kind": "subspace", "capacity_ah": 2.0, **meta})


def test_failed_model_save_keeps_old_file_file_size_limit(tmp_path):
    """The issue's case: a file-size limit makes the write fail half-way; the old model must survive."""
    pytest.importorskip("resource")
    keep = tmp_path / "keep.json"
    _tiny_model_file(keep)
    before = keep.read_bytes()
    script = textwrap.dedent(f"""
        import resource, signal, sys
        import numpy as np
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        from lpvjax.serialization import save_model
        from lpvjax.model import LPVModel
        nt, s = 40, 30
        m = LPVModel(np.linspace(-20, 50, nt), np.linspace(0.02, 0.98, s), np.full((nt, 3), 4.0),
                     np.full((nt, 3, 2, s + 1), 1e-3), np.full((nt, 2, s + 1), 1e-3), "linear", (0.0, 1.0))
        resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))
        try:
            save_model(m, {str(keep)!r})
        except OSError as e:
            print("failed", e.errno)
            sys.exit(0)
        sys.exit(3)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "failed" in r.stdout, r.stderr[-2000:]
    assert keep.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.json"]  # no temporary file left


@pytest.mark.parametrize("exc", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()])
def test_failed_writes_keep_old_files(tmp_path, monkeypatch, exc):
    from lpvjax import plots
    from lpvjax.campaign import write_ocv_csv
    from lpvjax.ocv import make_ocv_table

    model = tmp_path / "m.json"
    _tiny_model_file(model)
    folder = _write(tmp_path / "camp")
    c = load_campaign(folder)
    out = save_campaign(c, tmp_path / "copy")
    import matplotlib.figure

    fig = matplotlib.figure.Figure()
    fig.add_subplot().plot([0, 1])
    plots.save_all({"f": fig}, tmp_path / "figs")
    old = {p: p.read_bytes() for p in [model, *out.iterdir(), tmp_path / "figs" / "f.png"]}

    def boom(fd):
        raise exc

    monkeypatch.setattr(_io.os, "fsync", boom)  # the data are written, then the disk fails
    with pytest.raises(type(exc), match="m.json was not written; a file already there is unchanged"
                       if isinstance(exc, OSError) else None):
        save_model(_tiny_model(r0=(0.03, 0.02)), model)
    with pytest.raises(type(exc)):
        save_campaign(c, out)
    with pytest.raises(type(exc)):
        write_ocv_csv(make_ocv_table([0.0, 1.0], 25.0, [3.0, 3.9]), out / "ocv.csv")
    with pytest.raises(type(exc)):
        plots.save_all({"f": fig}, tmp_path / "figs")
    for p, data in old.items():
        assert p.read_bytes() == data, p
    leftovers = [p for d in (tmp_path, out, tmp_path / "figs") for p in d.iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_atomic_write_keeps_permissions(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("old")
    os.chmod(p, 0o640)
    _io.atomic_write_text(p, "new")
    assert p.read_text() == "new" and (p.stat().st_mode & 0o777) == 0o640


# --------------------------------------------------------------------------
# CLI: outputs checked first, Ctrl-C, options


@pytest.fixture
def no_fit(monkeypatch):
    import lpvjax.pipeline

    def fail(*a, **k):
        raise AssertionError("fit_campaign must not run")

    monkeypatch.setattr(lpvjax.pipeline, "fit_campaign", fail)


def test_fit_output_checked_before_work(camp, tmp_path, capsys, no_fit, monkeypatch):
    assert main(["fit", str(camp), "-o", str(tmp_path / "missing" / "m.json")]) == 2
    err = capsys.readouterr().err
    assert "folder" in err and "does not exist" in err and err.count("\n") == 1
    assert main(["fit", str(camp), "-o", str(tmp_path)]) == 2
    assert "is a folder; give a file name" in capsys.readouterr().err
    import lpvjax.cli

    real = os.access
    monkeypatch.setattr(lpvjax.cli.os, "access", lambda p, mode: False if str(p) == str(tmp_path) else real(p, mode))
    assert main(["fit", str(camp), "-o", str(tmp_path / "m.json")]) == 2
    assert "is not writable" in capsys.readouterr().err


def test_plot_output_existing_file(camp, tmp_path, capsys):
    model = _tiny_model_file(tmp_path / "m.json")
    (tmp_path / "figs").write_text("a file")
    assert main(["plot", str(model), str(camp), "-o", str(tmp_path / "figs")]) == 2
    err = capsys.readouterr().err
    assert "is an existing file, but a folder is expected" in err and "Traceback" not in err


def test_diagnose_outputs_checked_first(camp, tmp_path, capsys):
    model = _tiny_model_file(tmp_path / "m.json")
    assert main(["diagnose", str(model), str(camp), "--repair", "-o", str(tmp_path / "no" / "r.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_ctrl_c_exit_130_one_line(camp, tmp_path, capsys, monkeypatch):
    import lpvjax.pipeline

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(lpvjax.pipeline, "fit_campaign", interrupted)
    assert main(["fit", str(camp), "-o", str(tmp_path / "m.json")]) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["lpvjax fit: interrupted (Ctrl-C)"]


def test_refine_interrupt_keeps_subspace_model(camp, tmp_path, capsys, monkeypatch):
    import lpvjax.cli
    import lpvjax.pipeline

    fit = lpvjax.pipeline.CampaignFit(_tiny_model(), (), 1, ((15.0, 1), (35.0, 1)))
    monkeypatch.setattr(lpvjax.pipeline, "fit_campaign", lambda *a, **k: fit)
    seen = {}

    def refine_interrupted(model, campaign, max_steps):
        seen["on_disk"] = load_model(out)[1]["kind"]  # written before refinement starts
        raise KeyboardInterrupt

    monkeypatch.setattr(lpvjax.cli, "_refine_step", refine_interrupted)
    out = tmp_path / "m.json"
    assert main(["fit", str(camp), "--refine", "-o", str(out)]) == 130
    err = capsys.readouterr().err
    assert f"interrupted during refinement; {out} holds the unrefined subspace model" in err
    model, meta = load_model(out)
    assert seen["on_disk"] == "subspace" and meta["kind"] == "subspace" and meta["refinement_status"] == "interrupted"
    np.testing.assert_array_equal(np.asarray(model.r0_coef), np.asarray(fit.model.r0_coef))


def test_an_interrupted_effect_search_keeps_the_refined_model(camp, tmp_path, capsys, monkeypatch):
    import lpvjax.cli
    import lpvjax.pipeline
    from lpvjax.refine import Status

    fit = lpvjax.pipeline.CampaignFit(_tiny_model(), (), 1, ((15.0, 1), (35.0, 1)))
    refined = eqx.tree_at(lambda m: m.r0_coef, fit.model, fit.model.r0_coef * 1.1)
    monkeypatch.setattr(lpvjax.pipeline, "fit_campaign", lambda *a, **k: fit)
    monkeypatch.setattr(lpvjax.cli, "_refine_step", lambda *a: (refined, "refined", Status.CONVERGED, "converged"))
    seen = {}

    def search_interrupted(model, tests, ocv, effects):
        seen["on_disk"] = load_model(out)[1]["kind"]  # the refined model, written before the search
        raise KeyboardInterrupt

    monkeypatch.setattr(lpvjax.cli, "_add_effects", search_interrupted)
    out = tmp_path / "m.json"
    assert main(["fit", str(camp), "--refine", "-o", str(out)]) == 130
    assert f"interrupted during the effect search; {out} holds the refined model" in capsys.readouterr().err
    model, meta = load_model(out)
    assert seen["on_disk"] == "refined" and meta["kind"] == "refined"
    assert meta["refinement_status"] == "converged; the effect search was interrupted"
    np.testing.assert_array_equal(np.asarray(model.r0_coef), np.asarray(refined.r0_coef))


@pytest.mark.parametrize("value, message", [
    ("0", "at least 1"), ("-1", "at least 1"), ("x", "not an integer")])
def test_max_steps_must_be_positive(camp, tmp_path, capsys, value, message):
    with pytest.raises(SystemExit) as e:
        main(["fit", str(camp), "--refine", "--max-steps", value, "-o", str(tmp_path / "m.json")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--max-steps" in err and message in err


@pytest.mark.parametrize("knots, message", [
    ("0.5,1.5", "strictly inside (0, 1)"),
    ("10,20,50", "looks like percentages: write 0.1,0.2,0.5"),
    ("nan", "not finite"),
    ("0.5,0.3", "not strictly increasing"),
    ("-0.2,0.7", "strictly inside (0, 1)"),
    ("0.2,abc", "not a list of numbers"),
])
def test_soc_knots_usage_errors(camp, tmp_path, capsys, knots, message):
    with pytest.raises(SystemExit) as e:
        main(["fit", str(camp), "--soc-knots", knots, "-o", str(tmp_path / "m.json")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--soc-knots" in err and message in err and "Traceback" not in err


def test_validate_knots_raises_data_error():
    from lpvjax.scheduling import validate_knots

    for bad in ([0.5, 1.5], [0.5, 0.3], [float("nan")], ["a", "b"], [[0.2, 0.5], [0.3]]):
        with pytest.raises(DataError):
            validate_knots(bad)


def test_bad_soc_knots_through_the_api_exit_2(camp, tmp_path, capsys, monkeypatch):
    """Knots that reach fit_campaign some other way than --soc-knots (a script, a wrapper) are bad input."""
    import lpvjax.pipeline

    real = lpvjax.pipeline.fit_campaign
    monkeypatch.setattr(lpvjax.pipeline, "fit_campaign", lambda c, **k: real(c, **{**k, "soc_knots": ["x"]}))
    assert main(["fit", str(camp), "-o", str(tmp_path / "m.json")]) == 2
    assert "soc_knots" in capsys.readouterr().err


def test_error_classes_and_their_exit_codes():
    from lpvjax import errors
    from lpvjax.diagnose import DiagnoseError
    from lpvjax.subspace import SubspaceError, SubspaceWarning, UnstableModelError
    from lpvjax.synthetic import CellParameterError
    from lpvjax.synthetic.dfn import PhysicsCampaignError

    # the old import paths name the classes of lpvjax.errors
    assert (DiagnoseError, SubspaceError, UnstableModelError, CellParameterError, PhysicsCampaignError,
            ModelFileError, SubspaceWarning) == (errors.DiagnoseError, errors.SubspaceError,
            errors.UnstableModelError, errors.CellParameterError, errors.PhysicsCampaignError,
            errors.ModelFileError, errors.SubspaceWarning)
    for cls in (DataError, errors.ExcitationError, ModelFileError, SubspaceError, DiagnoseError,
                CellParameterError, PhysicsCampaignError, LpvjaxError):
        assert issubclass(cls, ValueError) and errors.exit_code(cls("x")) == 2, cls
    for cls in (errors.FitError, UnstableModelError):
        assert issubclass(cls, LpvjaxError) and errors.exit_code(cls("x")) == 1, cls
    assert issubclass(UnstableModelError, SubspaceError)  # `except SubspaceError` still catches it
    assert errors.exit_code(RuntimeError("x")) == 1 and errors.exit_code(KeyboardInterrupt()) == 130
    assert errors.exit_code(FileNotFoundError("x")) == 2


@pytest.mark.parametrize("error, code", [
    ("FitError", 1), ("UnstableModelError", 1), ("DataError", 2), ("SubspaceError", 2), ("ExcitationError", 2),
    ("LpvjaxError", 2)])
def test_cli_exit_code_by_error_class(camp, tmp_path, capsys, monkeypatch, error, code):
    import lpvjax.errors
    import lpvjax.pipeline

    def raising(*a, **k):
        raise getattr(lpvjax.errors, error)("injected")

    monkeypatch.setattr(lpvjax.pipeline, "fit_campaign", raising)
    assert main(["fit", str(camp), "-o", str(tmp_path / "m.json")]) == code
    err = capsys.readouterr().err
    assert "injected" in err and "Traceback" not in err and err.count("\n") == 1


def test_identification_error_names_temperature_and_files(camp, tmp_path, capsys, monkeypatch):
    import lpvjax.pipeline

    def too_short(campaign, progress=None, **k):
        progress("identifying 25 degC ...")
        raise LpvjaxError("400 samples are too few to check excitation of 4 channels")

    monkeypatch.setattr(lpvjax.pipeline, "fit_campaign", too_short)
    assert main(["fit", str(camp), "-o", str(tmp_path / "m.json")]) == 2
    assert "at 25 degC (test.csv): 400 samples are too few" in capsys.readouterr().err


# --------------------------------------------------------------------------
# silent garbage: model files


def _doc(tmp_path):
    p = _tiny_model_file(tmp_path / "m.json")
    return json.loads(p.read_text())


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(r0_coef=(-np.asarray(m["r0_coef"])).tolist()), r"'model.r0_coef'\[0, 0\]: R0.*positive"),
    (lambda m: m.update(r_coef=(-np.asarray(m["r_coef"])).tolist()), r"'model.r_coef'\[0, 0, 0\]: R_k.*branch 0, 15 degC, charge.*positive"),
    (lambda m: m.update(log_tau=[[-60.0], [4.6]]), r"'model.log_tau'\[0\]\[0\] = -60.*time constant"),
    (lambda m: m.update(log_tau=[[4.6], [800.0]]), r"'model.log_tau'\[1\]\[0\] = 800"),
    (lambda m: m.update(temperature_interpolation="cubic"), r"temperature_interpolation' is 'cubic'.*arrhenius"),
    (lambda m: m.update(knots=[0.6, 0.3]), r"'model.knots'.*strictly increasing"),
    (lambda m: m.update(temperatures_c=[35.0, 15.0]), r"'model.temperatures_c'.*strictly increasing"),
])
def test_model_file_garbage_refused(tmp_path, edit, message):
    doc = _doc(tmp_path)
    edit(doc["model"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=message) as e:
        load_model(bad)
    assert str(bad) in str(e.value)


def test_linear_model_branch_resistance(tmp_path):
    doc = _doc(tmp_path)
    doc["model"]["temperature_interpolation"] = "linear"
    rc = np.asarray(doc["model"]["r_coef"])
    rc[0, 0, 1, 1] = -0.1  # R_1 discharge at 15 degC turns negative above SoC 0.4: a warning, not an error
    doc["model"]["r_coef"] = rc.tolist()
    (tmp_path / "lin.json").write_text(json.dumps(doc))
    with pytest.warns(DataWarning, match=r"R_k of branch 0 \(15 degC, discharge\).*not positive"):
        load_model(tmp_path / "lin.json")
    rc[0, 0, 1] = -np.abs(rc[0, 0, 1])
    doc["model"]["r_coef"] = rc.tolist()
    (tmp_path / "lin.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=r"not positive anywhere"):
        load_model(tmp_path / "lin.json")


def test_save_model_metadata_strict_json(tmp_path):
    p = save_model(_tiny_model(), tmp_path / "m.json", {"rms": float("nan"), "xs": [1.0, float("inf")]})
    doc = json.loads(p.read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert doc["metadata"]["rms"] is None and "rms_reason" in doc["metadata"] and doc["metadata"]["xs"] == [1.0, None]


def test_json_safe():
    out = json_safe({"a": np.float64("nan"), "b": np.arange(2), "c": {"d": float("-inf")}}, {"a": "why"})
    assert out == {"a": None, "a_reason": "why", "b": [0, 1], "c": {"d": None, "d_reason": "not a finite number (-inf)"}}
    json.dumps(out, allow_nan=False)


def test_validate_json_never_nan(camp, tmp_path, capsys, monkeypatch):
    import lpvjax.pipeline

    model = _tiny_model_file(tmp_path / "m.json")
    scores = [lpvjax.pipeline.TestScore("test.csv", "fit", 25.0, 1.5, float("nan"))]
    monkeypatch.setattr(lpvjax.pipeline, "validate_campaign", lambda *a, **k: scores)
    assert main(["validate", str(model), str(camp), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    t = doc["tests"][0]
    assert t["rms_mv"] == 1.5 and t["rms_mv_soc_5_95"] is None and "5..95" in t["rms_mv_soc_5_95_reason"]
    scores[0] = lpvjax.pipeline.TestScore("test.csv", "fit", 25.0, float("nan"), float("nan"))
    assert main(["validate", str(model), str(camp), "--json"]) == 1  # a non-finite simulation is a failure
    cap = capsys.readouterr()
    assert json.loads(cap.out)["tests"][0]["rms_mv"] is None and "not finite" in cap.err


def test_campaign_capacity_differs_from_model(camp, tmp_path, capsys, monkeypatch):
    import lpvjax.pipeline

    model = save_model(_tiny_model(), tmp_path / "m.json", {"capacity_ah": 5.0})
    monkeypatch.setattr(lpvjax.pipeline, "validate_campaign", lambda *a, **k: [])
    assert main(["validate", str(model), str(camp)]) == 0
    assert "fitted with capacity 5 Ah" in capsys.readouterr().err


def test_simulate_non_finite_is_failure(camp, tmp_path, capsys, monkeypatch):
    import importlib

    simulate_module = importlib.import_module("lpvjax.simulate")  # the module, not the re-exported function
    model = _tiny_model_file(tmp_path / "m.json")
    real = simulate_module.simulate

    def nan_sim(*a, **k):
        sim = real(*a, **k)
        v = np.asarray(sim.voltage_v).copy()
        v[5:] = np.nan
        return type(sim)(**{**{f: getattr(sim, f) for f in sim.__dataclass_fields__}, "voltage_v": v})

    monkeypatch.setattr(simulate_module, "simulate", nan_sim)
    out = tmp_path / "sim.csv"
    assert main(["simulate", str(model), str(camp), "--test", "test.csv", "-o", str(out), "--extrapolate"]) == 1
    assert "not finite from sample 5" in capsys.readouterr().err and not out.exists()


# --------------------------------------------------------------------------
# silent garbage: OCV table


def _ocv_case(tmp_path, values, temps=(25.0,)):
    p = tmp_path / "ocv.csv"
    p.write_text(_ocv_text(np.asarray(values), temps))
    return p


def test_ocv_single_point_outlier(tmp_path):
    v = 3.0 + 0.06 * np.arange(11)
    v[5] -= 0.3
    with pytest.raises(DataError, match=r"ocv.csv, column 'ocv_v', line 7: OCV 3 V at soc 0.5.*240 mV below both.*outlier"):
        read_ocv_csv(_ocv_case(tmp_path, v))


def test_ocv_decreasing_and_mv(tmp_path):
    v = 3.0 + 0.06 * np.arange(11)
    with pytest.raises(DataError, match=r"falls with SoC.*depth of discharge"):
        read_ocv_csv(_ocv_case(tmp_path, v[::-1]))
    with pytest.raises(DataError, match=r"looks like mV. Divide ocv_v by 1000"):
        read_ocv_csv(_ocv_case(tmp_path, 1000 * v))
    with pytest.raises(DataError, match=r"outside \(0, 5\) V"):
        read_ocv_csv(_ocv_case(tmp_path, v + 3))
    w = 3.0 + 0.006 * np.arange(11)
    w[6:] -= 0.03  # a 24 mV step down, not a single point
    with pytest.raises(DataError, match=r"line 8: OCV falls by 24.0 mV from 3.03 V at soc 0.5 to 3.006 V at soc 0.6"):
        read_ocv_csv(_ocv_case(tmp_path, w))


def test_ocv_small_measured_dip_tolerated(tmp_path):
    v = 3.0 + 0.06 * np.arange(11)
    v[4:6] = v[4] - np.array([0.0, 0.002])  # a 2 mV dip as in measured LFP tables
    read_ocv_csv(_ocv_case(tmp_path, v))


def test_plett_ocv_passes(plett_path):
    read_ocv_csv(plett_path / "ocv.csv")


# --------------------------------------------------------------------------
# silent garbage: tests and manifest


def test_time_gap_warns_with_treatment(camp):
    t = np.arange(300.0)
    t[150:] += 3600.0
    lines = (camp / "test.csv").read_text().splitlines()
    lines[1:] = [f"{float(a)!r},{ln.split(',', 1)[1]}" for a, ln in zip(t, lines[1:])]
    (camp / "test.csv").write_text("\n".join(lines) + "\n")
    with pytest.warns(DataWarning, match=r"test.csv, column 'time_s', line 152 \(sample 150\): a gap of 3601 s.*"
                                         r"zero-order hold.*split the test"):
        load_campaign(camp)


def test_duplicated_dataset_refused(camp):
    _write(camp, datasets=[_entry(), _entry(role="validate")])
    with pytest.raises(DataError, match=r"datasets\[1\] \(test.csv\): names the same file as datasets\[0\]"):
        load_campaign(camp)
    (camp / "sub").mkdir()
    _write(camp, datasets=[_entry(), _entry(file="sub/../test.csv")])
    with pytest.raises(DataError, match="counted twice"):
        load_campaign(camp)


@pytest.mark.parametrize("eta, ok", [(1.01, True), (1.05, False), (0.0, False), (True, False)])
def test_coulombic_efficiency(camp, eta, ok):
    _write(camp, manifest={"coulombic_efficiency": eta})
    if ok:
        with pytest.warns(DataWarning, match=r"campaign.json, datasets\[0\] \(test.csv\): coulombic_efficiency = 1.01"):
            assert load_campaign(camp).tests[0].coulombic_efficiency == 1.01
    else:
        with pytest.raises(DataError, match=r"campaign.json: 'coulombic_efficiency'"):
            load_campaign(camp)


@pytest.mark.parametrize("cap, message", [
    (0, r"campaign.json: 'capacity_ah' = 0 is invalid"),
    (-2.3, r"campaign.json: 'capacity_ah' = -2.3 is invalid"),
    (True, r"campaign.json: 'capacity_ah' is true, a boolean"),
    ("2.3", r"campaign.json: 'capacity_ah' is \"2.3\", a string"),
])
def test_bad_capacity_blames_manifest(camp, cap, message):
    _write(camp, manifest={"capacity_ah": cap})
    with pytest.raises(DataError, match=message) as e:
        load_campaign(camp)
    assert "test.csv:" not in str(e.value)


def test_capacity_in_mah_warns(camp):
    _write(camp, manifest={"capacity_ah": 2300})
    with pytest.warns(DataWarning, match=r"campaign.json: capacity_ah = 2300 Ah.*looks like mAh"):
        load_campaign(camp)


def test_dataset_scalar_hints(camp):
    _write(camp, datasets=[_entry(initial_soc=90)])
    with pytest.raises(DataError, match=r"datasets\[0\] \(test.csv\): 'initial_soc' = 90.*percentage: write 0.9"):
        load_campaign(camp)
    _write(camp, datasets=[_entry(temperature_c=298.15)])
    with pytest.raises(DataError, match=r"'temperature_c' = 298.15.*kelvin"):
        load_campaign(camp)
    _write(camp, datasets=[_entry(file=3)])
    with pytest.raises(DataError, match=r"datasets\[0\]: 'file' must be a file name"):
        load_campaign(camp)


def test_time_in_ms_hint(camp):
    (camp / "test.csv").write_text(_csv_text(n=300, dt=1000.0))
    with pytest.raises(DataError, match=r"time_s looks like milliseconds.*Divide time_s by 1000"):
        load_campaign(camp)


def test_time_in_hours_warns(camp):
    (camp / "test.csv").write_text(_csv_text(n=300, dt=1 / 3600))
    with pytest.warns(DataWarning, match=r"test.csv: time_s spans only .*looks like hours"):
        load_campaign(camp)


def test_temperature_labels_swapped_warn():
    from lpvjax.pipeline import check_temperature_labels

    with pytest.warns(DataWarning, match=r"R0 at 50% SoC rises from 10 mOhm at 15 degC to 20 mOhm at 35 degC"):
        check_temperature_labels(_tiny_model(r0=(0.01, 0.02)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_temperature_labels(_tiny_model(r0=(0.02, 0.012)))


# --------------------------------------------------------------------------
# large files: parsed in blocks (memory near the columns' size), with progress


@pytest.mark.parametrize("block", [64, 1000, 1 << 22])
def test_block_parsing_same_values_and_line_numbers(camp, monkeypatch, block):
    import lpvjax.campaign as campaign_module

    monkeypatch.setattr(campaign_module, "_BLOCK_CHARS", block)
    ref = np.loadtxt(camp / "test.csv", delimiter=",", skiprows=1)
    c = load_campaign(camp)
    np.testing.assert_array_equal(np.c_[c.tests[0].time_s, c.tests[0].current_a, c.tests[0].voltage_v], ref)
    lines = (camp / "test.csv").read_text().splitlines()
    for k, bad, message in [
        (250, "249.0,x,3.3", r"column 'current_a', line 251: 'x' is not a number"),
        (200, "", r"line 201: is empty inside the data"),
        (290, "289.0,1.0", r"line 291: has 2 fields"),
    ]:
        edited = lines.copy()
        edited[k] = bad
        (camp / "test.csv").write_text("\n".join(edited) + "\n\n\n")  # trailing blank lines are fine
        with pytest.raises(DataError, match=message):
            load_campaign(camp)


def test_progress_on_large_files(camp, monkeypatch):
    import lpvjax.campaign as campaign_module

    monkeypatch.setattr(campaign_module, "PROGRESS_BYTES", 0)
    monkeypatch.setattr(campaign_module, "_BLOCK_CHARS", 500)
    said = []
    load_campaign(camp, progress=said.append)
    assert said and said[-1].startswith("reading test.csv: 100 %") and "300 data lines" in said[-1]
    assert len(said) <= 11
