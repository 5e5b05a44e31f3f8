"""Residual localisation (lpvjax.localise): breakdowns with known structure, shares, bad input."""

import json
import math

import equinox as eqx
import numpy as np
import pytest

from lpvjax.data import make_test
from lpvjax.errors import DataError, LpvjaxError
from lpvjax.localise import (
    BREAKDOWNS,
    Localisation,
    ResidualRecord,
    localise,
    residual_record,
    time_since_direction_change,
)


def _record(residual, current, soc, *, t=None, source="rec.csv", temperature_c=25.0, capacity_ah=2.0):
    n = len(residual)
    return ResidualRecord(
        source=source,
        temperature_c=temperature_c,
        time_s=np.arange(n, dtype=float) if t is None else t,
        current_a=current,
        soc=soc,
        residual_v=residual,
        capacity_ah=capacity_ah,
    )


def _shares_sum_to_one(loc: Localisation):
    for name, rows in loc.tables.items():
        assert math.isclose(sum(r.share for r in rows), 1.0, rel_tol=0, abs_tol=1e-9), name


@pytest.fixture
def charge_low_soc():
    """5 mV of residual exactly while charging (1.5 A = 0.75C) below 30 % SoC; zero elsewhere."""
    n = 4000
    i = np.zeros(n)
    i[0:1000] = 1.5  # discharge, SoC 0.9 -> 0.5
    i[1500:2500] = -1.5  # charge at SoC 0.05 .. 0.45
    i[3000:3500] = 3.0  # discharge 1.5C
    z = np.empty(n)
    z[:1000] = np.linspace(0.9, 0.5, 1000)
    z[1000:1500] = 0.5
    z[1500:2500] = np.linspace(0.05, 0.45, 1000)
    z[2500:] = 0.45
    r = np.where((i < 0) & (z < 0.3), 5e-3, 0.0)
    return _record(r, i, z), r, i, z


def test_known_structure_charge_at_low_soc(charge_low_soc):
    rec, _, i, z = charge_low_soc
    loc = localise([rec], crosses=(("current", "soc"),))
    assert list(loc.tables)[: len(BREAKDOWNS)] == list(BREAKDOWNS) and "current x soc" in loc.tables
    _shares_sum_to_one(loc)
    hot = (i < 0) & (z < 0.3)
    n_hot = int(hot.sum())
    o = loc.overall
    assert o.n == 4000 and math.isclose(o.rms_mv, 5.0 * math.sqrt(n_hot / 4000), rel_tol=1e-12)
    assert math.isclose(o.mean_mv, 5.0 * n_hot / 4000, rel_tol=1e-12)
    # current: all the error is in "charge 0.5-1C" (1.5 A / 2 Ah), none at rest or on discharge
    cur = {row.label: row for row in loc["current"]}
    assert cur["charge 0.5-1C"].share == pytest.approx(1.0)
    assert cur["charge 0.5-1C"].n == 1000
    assert cur["charge 0.5-1C"].rms_mv == pytest.approx(5.0 * math.sqrt(n_hot / 1000))
    assert cur["rest"].n == 1500 and cur["rest"].rms_mv == 0.0
    assert cur["discharge 0.5-1C"].n == 1000 and cur["discharge 1-2C"].n == 500
    assert cur["discharge 1-2C"].rms_mv == 0.0
    assert cur["charge > 2C"].n == 0 and math.isnan(cur["charge > 2C"].rms_mv) and cur["charge > 2C"].share == 0
    assert "charge (no capacity)" not in cur  # optional rows only when used
    # SoC: only the bands below 30 % carry error; inside them the charge samples are 5 mV
    soc = {row.label: row for row in loc["soc"]}
    assert [lab for lab, row in soc.items() if row.share > 0] == ["SoC 0-10 %", "SoC 10-20 %", "SoC 20-30 %"]
    assert sum(soc[b].share for b in ("SoC 0-10 %", "SoC 10-20 %", "SoC 20-30 %")) == pytest.approx(1.0)
    assert soc["SoC 90-100 %"].n == 1  # z = 0.9 is the band's lower edge
    assert "SoC < 0 %" not in soc and "SoC > 100 %" not in soc
    # the cross table isolates it: exactly 5 mV (RMS and mean) where it lives
    cross = {row.label: row for row in loc["current x soc"]}
    for band in ("SoC 0-10 %", "SoC 10-20 %", "SoC 20-30 %"):
        row = cross[f"charge 0.5-1C at {band}"]
        assert row.rms_mv == pytest.approx(5.0) and row.mean_mv == pytest.approx(5.0)
    assert cross["charge 0.5-1C at SoC 30-40 %"].rms_mv == 0.0
    assert all(row.n > 0 for row in loc["current x soc"])  # cross tables hold non-empty cells only
    # rest vs load
    assert loc.row("rest_load", "rest").share == 0.0 and loc.row("rest_load", "load").share == pytest.approx(1.0)
    # the hotspots name the charge cells first, with the ratio to the overall RMS
    # (below 10 % SoC there is only charge: that band and its cross cell are one place, named once)
    spots = loc.hotspots(3)
    ratio = 5.0 / o.rms_mv
    assert len(spots) == 3
    for spot, band in zip(spots, ("SoC 0-10 %", "SoC 10-20 %", "SoC 20-30 %")):
        assert band in spot and "measured above simulated" in spot
        assert f"RMS 5.00 mV ({ratio:.1f}x the overall {o.rms_mv:.2f} mV)" in spot
    assert sum("SoC 0-10 %" in spot for spot in loc.hotspots(20)) == 1
    assert len(loc.hotspots(1)) == 1 and loc.hotspots(0) == []


def test_sine_lands_in_its_frequency_band_and_dc_row():
    n = 10000
    t = np.arange(n, dtype=float)
    for freq, band in ((0.02, "0.01-0.1 Hz"), (0.003, "0.001-0.01 Hz"), (0.25, "> 0.1 Hz"), (0.0005, "< 0.001 Hz")):
        amp, offset = 4e-3, 2e-3
        r = offset + amp * np.sin(2 * np.pi * freq * t)  # a whole number of periods in 10000 s
        loc = localise([_record(r, np.zeros(n), np.full(n, 0.5))])
        _shares_sum_to_one(loc)
        rows = {row.label: row for row in loc["frequency"]}
        assert list(rows) == ["mean (DC)", "< 0.001 Hz", "0.001-0.01 Hz", "0.01-0.1 Hz", "> 0.1 Hz"]
        total = offset**2 + amp**2 / 2
        assert rows["mean (DC)"].share == pytest.approx(offset**2 / total)
        assert rows["mean (DC)"].mean_mv == pytest.approx(2.0) and rows["mean (DC)"].n == 1
        assert rows[band].share == pytest.approx(amp**2 / 2 / total, rel=1e-9)
        assert rows[band].rms_mv == pytest.approx(4.0 / math.sqrt(2), rel=1e-9)
        assert sum(row.n for lab, row in rows.items() if lab != "mean (DC)") == n // 2
        for lab, row in rows.items():
            if lab not in (band, "mean (DC)"):
                assert row.share < 1e-20
        # Parseval: the band RMS values add up (in squares) to the overall RMS
        assert sum(row.rms_mv**2 for row in rows.values()) == pytest.approx(loc.overall.rms_mv**2)
    assert any("Parseval" in note for note in loc.notes)


def test_frequency_with_non_uniform_time_stamps():
    rng = np.random.default_rng(3)
    n = 6000
    t = np.arange(n, dtype=float) + rng.uniform(-0.3, 0.3, n)
    t[0] = 0.0
    r = 3e-3 * np.sin(2 * np.pi * 0.02 * t)
    rec = _record(r, np.zeros(n), np.full(n, 0.5), t=t, source="jitter.csv")
    with pytest.raises(DataError, match=r"'jitter.csv' \(record 0\): sample \d+ .*median period.*nonuniform"):
        localise([rec], nonuniform="error")
    loc = localise([rec])  # resampled to the median period (window means)
    _shares_sum_to_one(loc)
    assert loc.row("frequency", "0.01-0.1 Hz").share > 0.95
    assert any("resampled to their median period" in note and "jitter.csv" in note for note in loc.notes)
    # a generous tolerance accepts the jitter as uniform
    loose = localise([rec], uniform_tolerance=0.7)
    assert not any("resampled" in note for note in loose.notes)


def test_shares_sum_to_one_on_many_records(rng):
    recs = []
    for j, temp in enumerate((-5.0, 25.0, 25.0, 45.0)):
        n = 3000 + 500 * j
        i = np.repeat(rng.normal(0.0, 3.0, n // 50), 50)[:n]
        i[rng.random(n) < 0.2] = 0.0
        z = np.clip(0.9 - np.cumsum(i) / 3600 / 2.0, -0.05, 1.05)
        recs.append(_record(rng.normal(0.0, 2e-3, n) + 1e-3 * (i < 0), i, z, temperature_c=temp,
                            source=f"t{j}.csv", capacity_ah=None if j == 3 else 2.0))
    loc = localise(recs, crosses=(("current", "temperature"), ("soc", "since_direction_change")))
    _shares_sum_to_one(loc)
    assert sum(row.n for row in loc["test"]) == loc.overall.n == sum(r.n_samples for r in recs)
    for name, rows in loc.tables.items():
        if name != "frequency":
            assert sum(row.n for row in rows) == loc.overall.n, name
    assert [row.label for row in loc["temperature"]] == ["-5 degC", "25 degC", "45 degC"]
    assert loc.row("temperature", "25 degC").n == recs[1].n_samples + recs[2].n_samples
    per_test = loc.per_test_rms_mv
    for rec in recs:
        assert per_test[rec.source] == pytest.approx(1e3 * np.sqrt(np.mean(rec.residual_v**2)))
    labels = [row.label for row in loc["current"]]
    assert "charge (no capacity)" in labels and "discharge (no capacity)" in labels
    assert any("without capacity" in note for note in loc.notes)
    json.dumps(loc.to_dict(), allow_nan=False)


def test_c_rate_bins_rest_threshold_and_soc_edges():
    i = np.array([-5.0, -3.0, -1.5, -0.5, -1e-3, 0.0, 1e-3, 0.5, 1.0, 1.99, 4.0, 4.1])
    z = np.array([-0.01, 0.0, 0.05, 0.1, 0.35, 0.5, 0.75, 0.95, 0.99999, 1.0, 1.0, 1.02])
    loc = localise([_record(np.full(i.size, 1e-3), i, z, capacity_ah=2.0)])
    cur = {row.label: row.n for row in loc["current"]}
    assert cur == {"rest": 3, "charge < 0.5C": 1, "charge 0.5-1C": 1, "charge 1-2C": 1, "charge > 2C": 1,
                   "discharge < 0.5C": 1, "discharge 0.5-1C": 2, "discharge 1-2C": 0, "discharge > 2C": 2}
    soc = {row.label: row.n for row in loc["soc"]}
    assert soc["SoC < 0 %"] == 1 and soc["SoC > 100 %"] == 1 and soc["SoC 90-100 %"] == 4
    assert soc["SoC 0-10 %"] == 2 and soc["SoC 10-20 %"] == 1
    # explicit SoC edges and another C-rate grid
    loc2 = localise([_record(np.full(i.size, 1e-3), i, z)], soc_bands=(0.0, 0.5, 1.0), c_rate_edges=(1.0,))
    assert [row.label for row in loc2["soc"]] == ["SoC < 0 %", "SoC 0-50 %", "SoC 50-100 %", "SoC > 100 %"]
    assert [row.label for row in loc2["current"]] == ["rest", "charge < 1C", "charge > 1C", "discharge < 1C",
                                                     "discharge > 1C"]
    assert [row.label for row in localise([_record(np.ones(3), np.ones(3), np.full(3, 0.5))],
                                          soc_bands=0.25)["soc"]] == [
        "SoC 0-25 %", "SoC 25-50 %", "SoC 50-75 %", "SoC 75-100 %"]


def test_time_since_direction_change_by_hand():
    t = np.array([0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 20.0, 21.0, 50.0, 60.0, 2000.0])
    i = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, -1.0, -1.0, 0.0, 1.0, 0.0])
    rest = np.abs(i) < 1e-3
    since = time_since_direction_change(t, i, rest)
    # before any load: NaN; discharge from t=2 (rest at 8, 16 still counts from 2); charge from t=20; discharge at 60
    expect = [np.nan, np.nan, 0.0, 2.0, 6.0, 14.0, 0.0, 1.0, 30.0, 0.0, 1940.0]
    np.testing.assert_array_equal(since, expect)
    # a record that starts under load counts from its first sample
    np.testing.assert_array_equal(time_since_direction_change([0.0, 5.0, 20.0], [-1.0, -2.0, 0.0], [False] * 2 + [True]),
                                  [0.0, 5.0, 20.0])
    # the same through localise (rest threshold 1e-3 C of a 1 Ah cell)
    loc = localise([_record(np.full(t.size, 1e-3), i, np.full(t.size, 0.5), t=t, capacity_ah=1.0)])
    rows = {row.label: row.n for row in loc["since_direction_change"]}
    assert rows == {"< 10 s": 6, "10-100 s": 2, "100-1000 s": 0, "> 1000 s": 1, "before first load": 2}
    _shares_sum_to_one(loc)
    # no initial rest: no "before first load" row
    loc2 = localise([_record(np.ones(4), np.array([1.0, 0.0, -1.0, 0.0]), np.full(4, 0.5))])
    assert [row.label for row in loc2["since_direction_change"]] == ["< 10 s", "10-100 s", "100-1000 s", "> 1000 s"]


def test_residual_record_from_test():
    n = 600
    t = np.arange(n, dtype=float)
    i = np.where((t > 100) & (t < 400), 2.0, 0.0)
    v = 3.3 - 0.05 * (i > 0) - 1e-4 * np.cumsum(i) / 3.6
    test = make_test(t, i, v, temperature_c=10.0, initial_soc=0.8, capacity_ah=2.3, source="cell/pulse.csv")
    sim = v + 1e-3
    rec = residual_record(test, sim)
    assert rec.source == "cell/pulse.csv" and rec.temperature_c == 10.0 and rec.capacity_ah == 2.3
    np.testing.assert_allclose(rec.residual_v, -1e-3)  # measured - simulated
    assert rec.soc[0] == pytest.approx(0.8) and rec.soc[-1] < 0.8  # coulomb counted
    # a Simulation-like object: its voltage and its SoC
    class Sim(eqx.Module):
        voltage_v: np.ndarray
        soc: np.ndarray

    rec2 = residual_record(test, Sim(sim, np.full(n, 0.42)))
    np.testing.assert_allclose(rec2.soc, 0.42)
    rec3 = residual_record(test, sim, np.full(n, 0.3), source="renamed")
    assert rec3.source == "renamed" and np.all(rec3.soc == 0.3)
    with pytest.raises(DataError, match=r"'cell/pulse.csv'.*sample 599 has no partner"):
        residual_record(test, sim[:-1])
    loc = localise([rec])
    assert loc.overall.rms_mv == pytest.approx(1.0) and loc.overall.mean_mv == pytest.approx(-1.0)
    assert loc.row("temperature", "10 degC").n == n


def test_bad_input_names_source_and_sample():
    n = 20
    ok = {"time_s": np.arange(n, dtype=float), "current_a": np.zeros(n), "soc": np.full(n, 0.5),
          "residual_v": np.zeros(n)}
    with pytest.raises(DataError, match=r"'a.csv': 'soc' has 19 samples but 'time_s' has 20, so sample 19"):
        ResidualRecord(source="a.csv", temperature_c=25.0, **dict(ok, soc=np.full(n - 1, 0.5)))
    bad = np.zeros(n)
    bad[7] = np.nan
    bad[11] = np.inf
    with pytest.raises(DataError, match=r"'b.csv': 'residual_v' sample 7 \(t = 7.0 s\) is nan \(2 non-finite"):
        ResidualRecord(source="b.csv", temperature_c=25.0, **dict(ok, residual_v=bad))
    with pytest.raises(DataError, match=r"'c.csv': has no samples"):
        ResidualRecord(source="c.csv", temperature_c=25.0, time_s=[], current_a=[], soc=[], residual_v=[])
    t = np.arange(n, dtype=float)
    t[5] = t[4]
    with pytest.raises(DataError, match=r"'d.csv': 'time_s' sample 5 .* strictly increasing"):
        ResidualRecord(source="d.csv", temperature_c=25.0, **dict(ok, time_s=t))
    with pytest.raises(DataError, match=r"'e.csv': capacity_ah"):
        ResidualRecord(source="e.csv", temperature_c=25.0, capacity_ah=-1.0, **ok)
    with pytest.raises(DataError, match=r"'f.csv': temperature_c"):
        ResidualRecord(source="f.csv", temperature_c=float("nan"), **ok)
    # records changed after construction are checked again by localise, which names the record
    good = ResidualRecord(source="g.csv", temperature_c=25.0, **ok)
    broken = eqx.tree_at(lambda r: r.residual_v, good, bad)
    with pytest.raises(DataError, match=r"'g.csv' \(record 1\): 'residual_v' sample 7"):
        localise([good, broken])
    short = eqx.tree_at(lambda r: r.current_a, good, np.zeros(n + 3))
    with pytest.raises(DataError, match=r"'g.csv' \(record 0\): 'current_a' has 23 samples .* sample 20"):
        localise([short])
    with pytest.raises(LpvjaxError, match="no records"):
        localise([])
    with pytest.raises(LpvjaxError, match="record 0 is a dict"):
        localise([ok])
    for kwargs, what in (({"soc_bands": 0.0}, "soc_bands"), ({"soc_bands": (0.5, 0.2)}, "soc_bands"),
                         ({"c_rate_edges": (1.0, 0.5)}, "c_rate_edges"), ({"since_edges_s": ()}, "since_edges_s"),
                         ({"frequency_edges_hz": (-1.0,)}, "frequency_edges_hz"),
                         ({"nonuniform": "drop"}, "nonuniform"), ({"rest_c_rate": -1.0}, "rest_c_rate"),
                         ({"crosses": (("current", "current"),)}, "cross"),
                         ({"crosses": (("current", "frequency"),)}, "cross")):
        with pytest.raises(LpvjaxError, match=what):
            localise([good], **kwargs)


def test_format_to_dict_and_zero_residual(charge_low_soc):
    rec = charge_low_soc[0]
    loc = localise(rec)  # one record is accepted as is
    text = loc.format()
    for header in ("RMS (mV)", "mean (mV)", "share of SE (%)", "samples", "bins"):
        assert header in text
    for title in loc.titles.values():
        assert title in text
    assert "hotspots" in text and "charge 0.5-1C" in text
    lines = text.splitlines()
    k = lines.index("by current direction and C-rate")
    assert len({len(line) for line in lines[k + 1 : k + 4]}) == 1  # header, rule and rows are aligned
    d = loc.to_dict()
    s = json.dumps(d, allow_nan=False)
    assert json.loads(s)["overall"]["n"] == 4000
    assert d["tables"]["frequency"]["count"] == "bins"
    assert d["tables"]["current"]["rows"][4]["rms_mv"] is None  # empty bin: no RMS, not NaN
    assert d["hotspots"] == loc.hotspots()
    assert set(d["settings"]) >= {"soc_edges", "c_rate_edges", "since_edges_s", "frequency_edges_hz"}
    # the whole is never a hotspot (one test, one temperature), and a zero residual has none
    assert not any(s.startswith(("test ", "at 25 degC")) for s in loc.hotspots(10))
    zero = localise([eqx.tree_at(lambda r: r.residual_v, rec, np.zeros(rec.n_samples))])
    assert zero.hotspots() == [] and zero.overall.rms_mv == 0.0
    assert all(math.isnan(row.share) for row in zero["soc"])
    json.dumps(zero.to_dict(), allow_nan=False)
    assert "none: no part of the data stands out" in zero.format()


def test_a_cyclers_current_noise_at_rest_is_rest():
    """5 mA of current noise at rest on a 2.3 Ah cell (0.002 C, as the DFN campaigns have) is rest.

    At the former default threshold of 1e-3 C two thirds of those samples counted as load, and their
    noise restarted the time since the last direction change at nearly every sample."""
    rng = np.random.default_rng(3)
    cap, n_rest, n_load = 2.3, 600, 300
    i = np.concatenate([np.full(n_load, 2.3), np.zeros(n_rest), np.full(n_load, -2.3), np.zeros(n_rest)])
    i = i + 5e-3 * rng.standard_normal(i.size)
    loc = localise([_record(np.full(i.size, 1e-3), i, np.full(i.size, 0.5), capacity_ah=cap)])
    assert loc.row("rest_load", "rest").n == 2 * n_rest
    since = {row.label: row.n for row in loc["since_direction_change"]}
    # every rest sample keeps the direction of the load before it: 0 ... 899 s after each change
    assert since == {"< 10 s": 20, "10-100 s": 180, "100-1000 s": 1600, "> 1000 s": 0}
    old = localise([_record(np.full(i.size, 1e-3), i, np.full(i.size, 0.5), capacity_ah=cap)], rest_c_rate=1e-3)
    assert old.row("rest_load", "rest").n < 0.5 * 2 * n_rest  # the threshold the default replaced
