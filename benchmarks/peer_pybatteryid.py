#!/usr/bin/env python3
"""lpvjax beside its closest peer, PyBatteryID (LPV input-output models), on the same campaign.

    python benchmarks/peer_pybatteryid.py ../shared/data/plett_a123 --markdown
    python benchmarks/peer_pybatteryid.py ../shared/data/plett_a123 --temperatures 5,25 --json out.json

Both tools see the same data and are scored the same way:

- **Data.** ``lpvjax.campaign.load_campaign``, the ``fit`` tests.  The OCV is the campaign's table
  (``campaign_ocv``) at the test's temperature, given to PyBatteryID on a 0.001 SoC grid.  The SoC
  is lpvjax's coulomb count (with the test's coulombic efficiency on charge): PyBatteryID's own
  count has no efficiency (about 1-2 % SoC apart by the end of a test), so its ``generate_signals``
  is wrapped to use lpvjax's SoC for ``s`` and everything derived from it (EMF, overpotential,
  hysteresis input).  PyBatteryID's current is positive on charge, so it gets ``-current_a``.
- **Splits.** In-sample: fit on the whole test (PyBatteryID, as its example fits its whole data
  set; ``--peer-trim-knee`` fits it without the end-of-discharge knee, as lpvjax fits) and
  simulate it.  Time split (``lpvjax.holdout.time_split``, fraction 0.6): fit on the first 60 % of
  the test's duration, simulate the whole test open loop and score only the rest.  The knee lies
  below 5 % SoC in every test (checked), so both tools are scored on the same samples.
- **Score.** RMS of simulated minus measured voltage (mV) over the samples whose SoC is in
  [5 %, 95 %]; a simulation that is not finite or whose RMS exceeds 1 V is reported as diverged.
- **lpvjax.** Default ``fit_campaign`` + ``validate_campaign`` (in-sample) and ``time_split(c, 0.6)``:
  one LPV model over all temperatures, as lpvjax's README reports it.

**PyBatteryID settings** (its LFP example, ``examples/2_1_lfp_identification.ipynb`` of
github.com/muizabdul29/PyBatteryID, commit 4365c56, and PyPI ``pybatteryid`` 3.0.2):
``ModelStructure(battery_capacity=Q [C], sampling_period=1)``; ``add_emf_function`` (SoC, OCV);
``add_hysteresis_function`` (SoC, maximum hysteresis voltage); basis functions
``['1/s', 'log[s]', 's', 'exp[0.02*sqrt[|i|]]', 'd[0.01,0.99]']``, hysteresis basis functions
``['d[0.900,1]', 'd[0.995,1.0]', 'd[0.999,1]']``; ``identify_model(..., model_order=1,
nonlinearity_order=1, optimizers=['lasso.cvxopt', 'ridgecv.sklearn'])``; ``simulate_model`` with the
first ``model_order`` measured voltages as initial values (as its validation notebook does).  The
example is one model per (isothermal) data set, so PyBatteryID fits one model per temperature.
Its hysteresis curve comes from a file for its own cell; here it is built the same way from this
campaign's slow tests at the test's temperature: half the gap between the C/30 charge and discharge
curves (voltage corrected by the ohmic step, as ``lpvjax.ocv.extract_ocv`` does), against SoC.
Its sampling period is fixed, so the data must be uniformly sampled (Plett's are, at 1 s).
One substitution: the example's ``'lasso.cvxopt'`` step (cvxopt.org's ``l1regls``) factors an
m x m matrix, m = number of samples, at every interior-point step -- 10 GB and hours per fit for a
36 000-sample test on 2 cores, and more memory than this 23 GB machine has at -25 degC -- so the
same problem, ``min ||A x - b||^2 + ||x||_1``, is solved by cvxopt's QP solver on the n x n Gram
matrix (:func:`l1regls_gram`); ``--check-l1`` shows both give the same solution (to 1e-12) on
3000-sample windows of every test.  Everything else is PyBatteryID's code, unchanged.

**Install.** ``pip install -e .[peers]`` (PyBatteryID adds cvxopt, scikit-learn and rich; it
installs beside lpvjax's dependencies).  Without PyBatteryID or the campaign folder the script says
so and exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
import warnings
from pathlib import Path

from _table import print_table

import numpy as np

ESC_AS_FITTED = {-25: 88.4, -15: 27.1, -5: 23.0, 5: 15.5, 15: 18.3, 25: 22.1, 35: 18.2, 45: 9.2}

#: PyBatteryID's LFP example (examples/2_1_lfp_identification.ipynb).
PEER_BASIS = ["1/s", "log[s]", "s", "exp[0.02*sqrt[|i|]]", "d[0.01,0.99]"]
PEER_HYSTERESIS_BASIS = ["d[0.900,1]", "d[0.995,1.0]", "d[0.999,1]"]
PEER_ORDER = 1
PEER_NONLINEARITY = 1
PEER_OPTIMIZERS = ["lasso.cvxopt", "ridgecv.sklearn"]

DIVERGED_MV = 1000.0


def _rms_mv(err: np.ndarray) -> float:
    return float(1e3 * np.sqrt(np.mean(err**2))) if err.size else float("nan")


def _score(v_sim: np.ndarray, v_meas: np.ndarray, mask: np.ndarray) -> tuple[float, bool]:
    """(RMS mV over ``mask``, diverged?)."""
    v_sim = np.asarray(v_sim, np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        r = _rms_mv(v_sim[mask] - v_meas[mask])
    diverged = not np.all(np.isfinite(v_sim)) or not np.isfinite(r) or r > DIVERGED_MV
    return r, diverged


# --------------------------------------------------------------------------
# PyBatteryID glue


def _install_soc_hook():
    """Make PyBatteryID use a given SoC trajectory (dataset key ``'lpvjax_soc'``) instead of its own count.

    ``generate_signals`` builds s by coulomb counting without coulombic efficiency, then the
    overpotential v = voltage - EMF(s) and the hysteresis input h = H(s).  The wrapper calls it,
    then replaces s by the given SoC and recomputes v and h from it, exactly as it computes them.
    """
    import pybatteryid.identification as pid
    import pybatteryid.simulation as psim
    from pybatteryid import basisfunctions as bf

    original = bf.generate_signals

    def generate_signals(dataset, battery_capacity, sampling_period, emf_function, hysteresis_function):
        signals = original(dataset, battery_capacity, sampling_period, emf_function, hysteresis_function)
        z = dataset.get("lpvjax_soc")
        if z is None:
            return signals
        s = signals.find("s")
        s.trajectory = [float(x) for x in z]
        n_v = len(dataset["voltage_values"])
        emf = [emf_function(x, None) for x in s.trajectory[:n_v]]
        signals.find("v").trajectory = (np.asarray(dataset["voltage_values"]) - np.asarray(emf, float)).tolist()
        if hysteresis_function is not None:
            signals.find("h").trajectory = [hysteresis_function(x) for x in s.trajectory]
        return signals

    pid.generate_signals = generate_signals
    psim.generate_signals = generate_signals


def _install_l1_solver():
    """PyBatteryID's 'lasso.cvxopt' step solved by :func:`l1regls_gram` (same problem, n x n)."""
    import pybatteryid.regression as preg

    preg.l1regls = l1regls_gram


def l1regls_gram(A, b):
    """The problem of PyBatteryID's ``l1regls`` (cvxopt.org), ``min ||A x - b||^2 + ||x||_1``, on ``A'A``.

    cvxopt.org's ``l1regls`` factors an m x m matrix (m = rows) at every interior-point step,
    which is made for m < n; an identification set here has 2e4-5e4 rows and 15-22 columns
    (a 36 000-row test needs a 10 GB matrix and hours per fit on 2 cores; -25 degC does not fit in
    23 GB).  This solves the same convex problem with cvxopt's own QP solver in the variables
    (x, u), -u <= x <= u, with the n x n Gram matrix: same objective, same solution (checked
    against ``l1regls`` with ``--check-l1``).  Takes and returns cvxopt matrices like ``l1regls``.
    """
    from cvxopt import matrix, solvers

    a = np.array(A)
    y = np.array(b).ravel()
    n = a.shape[1]
    gram = a.T @ a
    p = np.zeros((2 * n, 2 * n))
    p[:n, :n] = 2.0 * gram
    q = np.concatenate([-2.0 * a.T @ y, np.ones(n)])
    eye = np.eye(n)
    g = np.block([[eye, -eye], [-eye, -eye]])
    old = solvers.options.get("show_progress", True)
    solvers.options["show_progress"] = False
    try:
        x = solvers.qp(matrix(p), matrix(q), matrix(g), matrix(np.zeros(2 * n)))["x"]
    finally:
        solvers.options["show_progress"] = old
    return matrix(np.array(x)[:n])


def hysteresis_curve(campaign, temperature_c: float, grid: np.ndarray) -> np.ndarray:
    """Maximum hysteresis voltage H(z) >= 0: half the C/30 charge-discharge gap at ``temperature_c``.

    The slow segments and the ohmic correction are those of :func:`lpvjax.ocv.extract_ocv`.
    Where only one curve exists, the nearest value where both exist is held.
    """
    from lpvjax.data import soc
    from lpvjax.ocv import _curve_on_grid, _slow_segments, _step_resistances

    tests = [t for t in campaign.tests if t.role == "ocv-test" and abs(t.temperature_c - temperature_c) < 1e-9]
    pieces, resist = [], []
    for t in tests:
        z = soc(t, check=False)
        for seg in _slow_segments(t, 1.0 / 15.0, 1800.0):
            pieces.append((t, seg, z[seg]))
            resist += _step_resistances(t, seg)
    if not pieces:
        raise RuntimeError(f"no slow ocv-test segments at {temperature_c:g} degC for the hysteresis curve")
    r = min(resist) if resist else 0.0
    curves = {1: [], -1: []}
    for t, seg, z in pieces:
        curves[int(np.sign(t.current_a[seg.start]))].append((z, t.voltage_v[seg] + r * t.current_a[seg]))
    vd, vc = (_curve_on_grid(np.concatenate([z for z, _ in curves[s]]), np.concatenate([v for _, v in curves[s]]), grid)
              for s in (1, -1))
    h = 0.5 * (vc - vd)
    ok = np.isfinite(h)
    return np.interp(grid, grid[ok], h[ok])


class Peer:
    """PyBatteryID at one temperature, set up as its LFP example."""

    def __init__(self, campaign, ocv, temperature_c: float, capacity_ah: float):
        from pybatteryid import ModelStructure

        grid = np.linspace(0.0, 1.0, 1001)
        self.ms = ModelStructure(battery_capacity=capacity_ah * 3600.0, sampling_period=1)
        self.ms.add_emf_function({"soc_values": grid,
                                  "voltage_values": np.asarray(ocv(grid, np.full_like(grid, temperature_c)))})
        self.ms.add_hysteresis_function({"soc_values": grid,
                                         "voltage_values": hysteresis_curve(campaign, temperature_c, grid)})
        self.ms.add_basis_functions(PEER_BASIS, PEER_HYSTERESIS_BASIS)

    @staticmethod
    def _dataset(test, voltage):
        from lpvjax.data import soc

        dt = np.diff(test.time_s)
        if dt.size and np.max(np.abs(dt - 1.0)) > 1e-6:
            raise RuntimeError(f"{test.source}: PyBatteryID needs uniform 1 s sampling here")
        return {"initial_soc": float(test.initial_soc), "time_values": test.time_s,
                "current_values": -np.asarray(test.current_a, np.float64),
                "voltage_values": np.asarray(voltage, np.float64), "lpvjax_soc": soc(test, check=False)}

    def fit(self, test):
        from pybatteryid.identification import identify_model

        with contextlib.redirect_stdout(io.StringIO()):
            return identify_model(self._dataset(test, test.voltage_v), self.ms, model_order=PEER_ORDER,
                                  nonlinearity_order=PEER_NONLINEARITY, optimizers=PEER_OPTIMIZERS)

    def simulate(self, model, test) -> np.ndarray:
        from pybatteryid.simulation import simulate_model

        with contextlib.redirect_stdout(io.StringIO()), np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.asarray(simulate_model(model, self._dataset(test, test.voltage_v[:model.model_order])), float)


def check_l1(campaign, rows: int = 3000) -> None:
    """Compare :func:`l1regls_gram` with PyBatteryID's own ``l1regls`` on ``rows``-sample windows."""
    from cvxopt import matrix
    from pybatteryid.identification import setup_regression_problems
    from pybatteryid.l1regls import l1regls

    from lpvjax.pipeline import campaign_ocv

    _install_soc_hook()
    ocv = campaign_ocv(campaign)
    for t in campaign.select(role="fit"):
        peer = Peer(campaign, ocv, t.temperature_c, t.capacity_ah)
        a = t.n_samples // 3
        ds = {k: (v[a:a + rows] if isinstance(v, np.ndarray) else v) for k, v in peer._dataset(t, t.voltage_v).items()}
        ds["initial_soc"] = float(ds["lpvjax_soc"][0])
        with contextlib.redirect_stdout(io.StringIO()):
            (A, y), = setup_regression_problems([ds], peer.ms, PEER_ORDER, PEER_NONLINEARITY)[0]
            x1 = np.array(l1regls(matrix(A), matrix(y))).ravel()
        x2 = np.array(l1regls_gram(matrix(A), matrix(y))).ravel()
        c1, c2 = (float(np.sum((A @ x - y) ** 2) + np.abs(x).sum()) for x in (x1, x2))
        print(f"{t.temperature_c:g} degC, {A.shape[0]} x {A.shape[1]}: cost l1regls {c1:.10g}, "
              f"Gram QP {c2:.10g}, max |dx| {np.max(np.abs(x1 - x2)):.2e}, same terms kept: "
              f"{np.array_equal(np.abs(x1) > 1e-5, np.abs(x2) > 1e-5)}")


def run_peer(campaign, fraction: float, temperatures, progress, trim_knee: bool = False) -> dict[float, dict]:
    """PyBatteryID per temperature: in-sample (fit on the whole test, as its example fits its whole
    data set; ``trim_knee`` fits without the end-of-discharge knee instead) and the time split
    (fit on the first ``fraction``, knee-trimmed as lpvjax trims it).  Scores over SoC 5-95 %."""
    from lpvjax.data import soc
    from lpvjax.holdout import _head
    from lpvjax.pipeline import campaign_ocv
    from lpvjax.trim import knee, trim

    _install_soc_hook()
    _install_l1_solver()
    ocv = campaign_ocv(campaign)
    out = {}
    for t in campaign.select(role="fit"):
        temp = t.temperature_c
        if temperatures is not None and not any(abs(temp - x) < 1e-9 for x in temperatures):
            continue
        t0 = time.perf_counter()
        peer = Peer(campaign, ocv, temp, t.capacity_ah)
        at = knee(t, ocv)
        if at is not None and float(np.min(soc(trim(t, at), check=False))) > 0.05:
            raise RuntimeError(f"{t.source}: the knee trim reaches into SoC 5-95 %; the score sets would differ")
        whole = t  # simulated whole: the knee lies below 5 % SoC, so the scored samples are lpvjax's
        z = soc(whole, check=False)
        mid = (z >= 0.05) & (z <= 0.95)
        row = {"file": t.source.rsplit("/", 1)[-1], "knee_trimmed_fit": trim_knee}
        try:
            m_in = peer.fit(trim(t, at) if trim_knee else whole)
            row["in_sample_mv"], row["in_sample_diverged"] = _score(peer.simulate(m_in, whole), whole.voltage_v, mid)
            row["in_sample_terms"] = len(m_in.model_terms)
        except Exception as exc:  # noqa: BLE001 - a peer failure is a result, reported as such
            row["in_sample_mv"], row["in_sample_diverged"], row["in_sample_error"] = float("nan"), True, repr(exc)
        head = _head(t, fraction)
        hh = trim(head, knee(head, ocv))
        tail = whole.time_s >= head.time_s[-1]
        try:
            m_ts = peer.fit(hh)
            v = peer.simulate(m_ts, whole)
            row["heldout_mv"], row["heldout_diverged"] = _score(v, whole.voltage_v, tail & mid)
            n = hh.n_samples
            row["split_fit_part_mv"], _ = _score(v[:n], whole.voltage_v[:n], mid[:n])
            row["split_terms"] = len(m_ts.model_terms)
        except Exception as exc:  # noqa: BLE001
            row["heldout_mv"], row["heldout_diverged"], row["heldout_error"] = float("nan"), True, repr(exc)
        row["seconds"] = time.perf_counter() - t0
        out[temp] = row
        if progress:
            progress(f"PyBatteryID {temp:g} degC: in-sample {row['in_sample_mv']:.1f} mV, held-out "
                     f"{row['heldout_mv']:.4g} mV{' (diverged)' if row['heldout_diverged'] else ''}, "
                     f"{row['seconds']:.0f} s")
    return out


def run_lpvjax(campaign, fraction: float, progress) -> tuple[dict[float, dict], float, float]:
    from lpvjax.holdout import time_split
    from lpvjax.pipeline import fit_campaign, validate_campaign

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        fit = fit_campaign(campaign)
        scores = validate_campaign(fit.model, campaign)
        t_in = time.perf_counter() - t0
        if progress:
            progress(f"lpvjax default fit + validate: {t_in:.0f} s")
        t0 = time.perf_counter()
        rows, _ = time_split(campaign, fraction)
        t_split = time.perf_counter() - t0
        if progress:
            progress(f"lpvjax time split {fraction:g}: {t_split:.0f} s")
    out: dict[float, dict] = {}
    for s in scores:
        if s.role == "fit":
            r = float(s.rms_mv_soc_5_95)
            out.setdefault(float(s.temperature_c), {})["in_sample_mv"] = r
            out[float(s.temperature_c)]["in_sample_diverged"] = not np.isfinite(r) or r > DIVERGED_MV
    for r in rows:
        h = float(r.heldout_rms_mv_soc_5_95)
        d = out.setdefault(float(r.temperature_c), {})
        d["heldout_mv"], d["heldout_diverged"] = h, not np.isfinite(h) or h > DIVERGED_MV
        d["split_fit_part_mv"] = float(r.fit_rms_mv)
    return out, t_in, t_split


def _cell(row: dict | None, key: str) -> str:
    if row is None or key not in row:
        return "-"
    x = row[key]
    if row.get(key.replace("_mv", "_diverged")):
        return "diverged" if not np.isfinite(x) else f"diverged ({x:.3g})"
    return f"{x:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("campaign")
    ap.add_argument("--fraction", type=float, default=0.6, help="fitted share of each test in the time split")
    ap.add_argument("--temperatures", help="comma-separated subset of temperatures for PyBatteryID (default all)")
    ap.add_argument("--peer-trim-knee", action="store_true",
                    help="fit PyBatteryID in-sample without the end-of-discharge knee (lpvjax's trim)")
    ap.add_argument("--skip-lpvjax", action="store_true", help="run PyBatteryID only")
    ap.add_argument("--check-l1", action="store_true",
                    help="only compare the Gram-form LASSO with PyBatteryID's l1regls on 3000-row windows")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--json", help="write all numbers to this file")
    args = ap.parse_args(argv)
    if not (Path(args.campaign) / "campaign.json").is_file():
        print(f"{args.campaign}: no campaign.json; skipped (get the data folder first)", file=sys.stderr)
        return 0
    try:
        import pybatteryid  # noqa: F401
    except ImportError:
        print("pybatteryid is not installed (pip install -e .[peers]); skipped", file=sys.stderr)
        return 0
    from importlib.metadata import version

    from lpvjax.campaign import load_campaign

    def say(m: str) -> None:
        print(m, file=sys.stderr, flush=True)

    c = load_campaign(args.campaign)
    if args.check_l1:
        check_l1(c)
        return 0
    temps = None if not args.temperatures else [float(x) for x in args.temperatures.split(",")]
    lpv, t_in, t_split = ({}, float("nan"), float("nan")) if args.skip_lpvjax else run_lpvjax(c, args.fraction, say)
    t0 = time.perf_counter()
    peer = run_peer(c, args.fraction, temps, say, trim_knee=args.peer_trim_knee)
    t_peer = time.perf_counter() - t0
    say(f"wall time: lpvjax fit+validate {t_in:.0f} s, lpvjax time split {t_split:.0f} s, "
        f"PyBatteryID {version('pybatteryid')} (in-sample + time split, {len(peer)} temperatures) {t_peer:.0f} s")

    esc = "plett" in str(args.campaign).lower()
    head = ["T/degC", "lpvjax in-sample", "PyBatteryID in-sample", "lpvjax held-out", "PyBatteryID held-out"]
    if esc:
        head.append("ESC as fitted (in-sample)")
    lines = []
    for temp in sorted(set(lpv) | set(peer)):
        cells = [f"{temp:g}", _cell(lpv.get(temp), "in_sample_mv"), _cell(peer.get(temp), "in_sample_mv"),
                 _cell(lpv.get(temp), "heldout_mv"), _cell(peer.get(temp), "heldout_mv")]
        if esc:
            cells.append(f"{ESC_AS_FITTED.get(round(temp), float('nan')):.1f}")
        lines.append(cells)
    print(f"RMS (mV) over SoC 5-95 %; held-out = last {1 - args.fraction:.0%} of each test after fitting on the "
          f"first {args.fraction:.0%}; diverged = not finite or > {DIVERGED_MV:g} mV")
    print_table(head, lines, markdown=args.markdown)
    n_div = sum(bool(r.get("heldout_diverged")) for r in peer.values())
    print(f"PyBatteryID held-out diverged at {n_div} of {len(peer)} temperatures; "
          f"wall time lpvjax {t_in:.0f} s (fit+validate) + {t_split:.0f} s (time split), PyBatteryID {t_peer:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "lpvjax": {f"{k:g}": v for k, v in lpv.items()}, "pybatteryid": {f"{k:g}": v for k, v in peer.items()},
            "seconds": {"lpvjax_fit_validate": t_in, "lpvjax_time_split": t_split, "pybatteryid": t_peer},
            "pybatteryid_version": version("pybatteryid"), "fraction": args.fraction,
        }, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
