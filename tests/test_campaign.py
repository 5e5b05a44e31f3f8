"""Campaign folders: round trip and every bad-input error, with file/column/line."""

import json

import numpy as np
import pytest

from lpvjax.campaign import Campaign, load_campaign, save_campaign
from lpvjax.data import make_test
from lpvjax.errors import DataError, DataWarning
from lpvjax.ocv import make_ocv_table


def _campaign(rng):
    grid = np.linspace(0, 1, 11)
    ocv = make_ocv_table(grid, [0.0, 25.0], np.vstack([3.0 + 0.5 * grid, 3.01 + 0.5 * grid]))
    tests = []
    for k, (temp, role) in enumerate([(0.0, "fit"), (25.0, "fit"), (25.0, "validate")]):
        t = np.cumsum(rng.uniform(0.5, 1.5, 500))
        i = rng.uniform(-1, 2, 500)
        v = 3.3 - 0.01 * i + 1e-4 * rng.standard_normal(500)
        tests.append(
            make_test(t, i, v, temperature_c=temp, initial_soc=0.8, capacity_ah=2.3,
                      coulombic_efficiency=0.99, role=role, source=f"t{k}.csv",
                      measured_temperature_c=temp + rng.uniform(0, 1, 500) if k == 2 else None,
                      extra=(("note", json.dumps("hello")),))
        )
    return Campaign(cell="test cell", capacity_ah=2.3, coulombic_efficiency=0.99, ocv=ocv,
                    tests=tuple(tests), source="unit test", license="CC0",
                    extra=(("notes", json.dumps(["a", "b"])),))


def test_round_trip(tmp_path, rng):
    c = _campaign(rng)
    save_campaign(c, tmp_path / "camp")
    d = load_campaign(tmp_path / "camp")
    assert d.cell == c.cell and d.license == c.license and dict(d.extra) == dict(c.extra)
    assert len(d.tests) == 3
    for a, b in zip(c.tests, d.tests):
        for f in ("time_s", "current_a", "voltage_v"):
            np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-12, atol=0)
        assert (a.temperature_c, a.initial_soc, a.capacity_ah, a.coulombic_efficiency, a.role) == (
            b.temperature_c, b.initial_soc, b.capacity_ah, b.coulombic_efficiency, b.role)
        assert dict(b.extra) == dict(a.extra)
        assert (a.measured_temperature_c is None) == (b.measured_temperature_c is None)
    np.testing.assert_allclose(d.tests[2].measured_temperature_c, c.tests[2].measured_temperature_c, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(d.ocv.ocv_v), np.asarray(c.ocv.ocv_v), rtol=1e-12)
    assert d.select(role="validate")[0].temperature_c == 25.0
    assert d.temperatures == (0.0, 25.0)


@pytest.fixture
def folder(tmp_path, rng):
    return save_campaign(_campaign(rng), tmp_path / "camp")


def _edit_csv(path, line, new):
    lines = path.read_text().splitlines()
    lines[line - 1] = new
    path.write_text("\n".join(lines) + "\n")


def _edit_manifest(folder, fn):
    m = json.loads((folder / "campaign.json").read_text())
    fn(m)
    (folder / "campaign.json").write_text(json.dumps(m))


def test_missing_manifest(tmp_path):
    with pytest.raises(DataError, match="campaign.json: not found"):
        load_campaign(tmp_path)


def test_misspelt_header(folder):
    _edit_csv(folder / "t1.csv", 1, "time_s,curent_a,voltage_v")
    with pytest.raises(DataError, match=r"t1.csv, line 1: required column 'current_a' is missing \(found 'curent_a'"):
        load_campaign(folder)


def test_missing_header(folder):
    _edit_csv(folder / "t1.csv", 1, "time_s,current_a")
    with pytest.raises(DataError, match=r"t1.csv, line 1: required column 'voltage_v' is missing"):
        load_campaign(folder)


def test_non_numeric_cell(folder):
    _edit_csv(folder / "t0.csv", 7, "6.0,abc,3.3")
    with pytest.raises(DataError, match=r"t0.csv, column 'current_a', line 7: 'abc' is not a number"):
        load_campaign(folder)


def test_nan_cell(folder):
    _edit_csv(folder / "t0.csv", 9, "100.0,nan,3.3")
    with pytest.raises(DataError, match=r"t0.csv, column 'current_a', line 9 \(sample 7\).*not finite"):
        load_campaign(folder)


def test_time_not_increasing(folder):
    _edit_csv(folder / "t2.csv", 4, "0.0,0.0,3.3,25.0")
    with pytest.raises(DataError, match=r"t2.csv, column 'time_s', line 4 \(sample 2\).*strictly increasing"):
        load_campaign(folder)


def test_voltage_out_of_range(folder):
    lines = (folder / "t0.csv").read_text().splitlines()
    t = lines[5].split(",")[0]
    _edit_csv(folder / "t0.csv", 6, f"{t},0.0,3300")
    with pytest.raises(DataError, match=r"t0.csv, column 'voltage_v', line 6.*outside"):
        load_campaign(folder)


def test_short_row(folder):
    _edit_csv(folder / "t0.csv", 5, "1.0,2.0")
    with pytest.raises(DataError, match=r"t0.csv, line 5: has 2 fields"):
        load_campaign(folder)


def test_unknown_role(folder):
    _edit_manifest(folder, lambda m: m["datasets"][1].update(role="training"))
    with pytest.raises(DataError, match=r"datasets\[1\] \(t1.csv\): unknown role 'training'"):
        load_campaign(folder)


def test_missing_dataset_file(folder):
    _edit_manifest(folder, lambda m: m["datasets"][0].update(file="nope.csv"))
    with pytest.raises(DataError, match=r"nope.csv does not exist"):
        load_campaign(folder)


def test_missing_required_key(folder):
    _edit_manifest(folder, lambda m: m["datasets"][0].pop("initial_soc"))
    with pytest.raises(DataError, match=r"datasets\[0\].*'initial_soc' is missing"):
        load_campaign(folder)
    _edit_manifest(folder, lambda m: m.pop("capacity_ah"))
    with pytest.raises(DataError, match=r"'capacity_ah' is missing"):
        load_campaign(folder)


def test_bad_json(folder):
    (folder / "campaign.json").write_text("{ not json")
    with pytest.raises(DataError, match="invalid JSON"):
        load_campaign(folder)


def test_ocv_table_incomplete_grid(folder):
    lines = (folder / "ocv.csv").read_text().splitlines()
    (folder / "ocv.csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataError, match=r"ocv.csv: no row for soc 1 at temperature 25"):
        load_campaign(folder)


def test_ocv_table_percent_soc(folder):
    _edit_csv(folder / "ocv.csv", 3, "10,0,3.05")
    with pytest.raises(DataError, match=r"ocv.csv, column 'soc', line 3.*fraction, not a percentage"):
        load_campaign(folder)


def test_soc_leaving_range_in_file(folder):
    _edit_manifest(folder, lambda m: m["datasets"][0].update(capacity_ah=0.001))
    with pytest.warns(DataWarning, match="mA"), pytest.raises(
        DataError, match=r"t0.csv, column 'current_a', line \d+ \(sample \d+\): coulomb-counted SoC"
    ):
        load_campaign(folder)


def test_plett_campaign_loads(plett_path):
    c = load_campaign(plett_path)
    assert len(c.select(role="fit")) == 8 and len(c.select(role="ocv-test")) == 32
    assert c.temperatures[0] == -25.0 and c.temperatures[-1] == 45.0
    t25 = c.select(role="fit", temperature_c=25.0)[0]
    assert t25.capacity_ah == pytest.approx(2.049514)
