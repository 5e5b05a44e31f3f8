#!/usr/bin/env python3
"""lpvjax ``refine`` beside PyBOP fitting PyBaMM's Thevenin ECM, same data, same score, one run.

    python benchmarks/peer_pybop.py                      # CMA-ES (PyBOP's ECM example) and SciPy L-BFGS-B
    python benchmarks/peer_pybop.py --optimisers cmaes --pybop-iterations 100 --json out.json

**Data.** The built-in synthetic campaign at one temperature,
``lpvjax.synthetic.make_campaign(temperatures=(25.0,), seed=0)``: fit test ``step_25C.csv``
(90 % -> 10 % SoC, 1 s sampling, 1 mV noise) and validation test ``pulse_25C.csv``.  The cell
(``lpvjax.synthetic.true_parameters``) is a 2-RC ECM whose resistances depend on SoC and on the
current's direction, with coulombic efficiency 0.995 on charge.

**lpvjax.** ``fit_campaign(campaign, order=2)`` (subspace), then
``refine(model, campaign.select(role="fit"), campaign.ocv, max_steps=...)`` with its defaults
(Levenberg-Marquardt, SoC-dependent and direction-dependent R0/R1/R2 on the SoC knots, tau per
branch).  Timed cold (compile included) and again warm (same call, already compiled).

**PyBOP.** ``pybamm.equivalent_circuit.Thevenin(options={"number of rc elements": 2})`` with the
campaign's OCV table at 25 degC (``pybamm.Interpolant``, linear, on the same 201-point SoC grid),
the campaign's capacity, the test's initial SoC, the campaign's coulombic efficiency on charge
(one edit of the model's SoC equation, so that both tools coulomb-count alike; ``--pybamm-soc``
leaves PyBaMM's efficiency-free count, 0.24 % SoC apart by the end of the fit test), zero initial
RC voltages, wide voltage cut-offs (so that no event stops a simulation), PyBOP's solver
tolerances (IDAKLU, rtol = atol = 1e-6) with the step capped at the 1 s sampling period
(``dt_max``; see the caveat below) and the measured current as the protocol (PyBaMM's ECM is
discharge-positive, as lpvjax is: ``V = OCV - I R0 - sum V_k``; the sign check printed below
simulates the negated current too).  Fitted: ``R0 [Ohm], R1 [Ohm], R2 [Ohm], C1 [F], C2 [F]``, constant over SoC and
direction, as in PyBOP's ECM example (``examples/scripts/battery_parameterisation/simple_ecm.py``
of github.com/pybop-team/PyBOP: ``pybop.Parameter(pybop.Gaussian(mean, std, truncated_at=...))``,
``pybop.pybamm.Simulator(model, parameter_values, protocol=dataset)``,
``pybop.SumSquaredError(dataset)``, ``pybop.Problem``, ``pybop.CMAES`` with
``PintsOptions(max_iterations=100)``).  The start is lpvjax's subspace model (not its refined one)
at SoC 0.5, mean of the two directions, ``C_k = tau_k / R_k``: priors ``Gaussian(x0, 0.5 x0)``
truncated to ``[x0/10, 10 x0]``, ``initial_value=x0`` (the example's prior has std = mean/2; its
own start values, R0 1 mOhm, R1 0.2 mOhm, are for a different cell and would bound R1 below this
cell's ~3 mOhm).  CMA-ES starts at the prior's mean (the truncation shifts it +4 %), SciPy at
``initial_value``.  One departure from the example: every parameter is searched through
``pybop.LogTransformation``.  Without it (``--no-log``) PINTS' CMA-ES takes the smallest of the
per-parameter step sizes (~1e-3, an R's) for all, so C1 and C2 (~1e4 F) never move: measured, it
stopped after 30 iterations (241 evaluations, 120 s) with both C's at their start values.
``scipy`` is ``pybop.SciPyMinimize`` with ``method="L-BFGS-B"`` (what SciPy picks for PyBOP's
default ``method=None`` on a bounded problem; gradients from PyBaMM's forward sensitivities) from
the same start.  The CMA-ES seed is ``np.random.seed(--seed)``.
Timed cold (simulator and problem built inside the timer); ``--peer-warm`` adds a second run of
the same optimiser on the already-built problem, same seed (PyBOP compiles nothing, so it takes
about the cold time).

**Score.** RMS (mV) of the open-loop simulation minus the measured voltage over the whole test
(``lpvjax.pipeline.validate_campaign`` for lpvjax; the same samples for PyBOP -- neither test has
an end-of-discharge knee, checked).  The noise floor is 1 mV.

**Solver caveat (measured).** PyBOP's ``RecommendedSolver`` (IDAKLU, rtol = atol = 1e-6, no step
cap, output times interpolated) does not follow these 1 s-sampled currents: on the pulse test it
steps over pulses (28.5 mV RMS for a parameter set that scores 1.5 mV; rtol = atol = 1e-9 gives
the same 28.5 mV, so it is not a tolerance matter), and on the fit test its SoC drifts up to 1.9 %
from the coulomb count, depending on the parameter values (7.6 instead of 2.0 mV RMS at one CMA-ES
candidate).  Capping the step at the sampling period (``dt_max`` = 1 s) removes both; as a check,
every fitted PyBOP model is also simulated by an exact discrete-time recursion (numpy; the current
held over each sample, as the synthetic cell and lpvjax do; PyBaMM interpolates it linearly) and
both RMS values are printed.  ``--pybop-solver recommended`` runs PyBOP's solver as is.

Without PyBOP installed the script says so and exits 0 (``pip install -e .[pybop]``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import numpy as np

import lpvjax
from lpvjax.pipeline import campaign_ocv, fit_campaign, validate_campaign
from lpvjax.refine import refine
from lpvjax.synthetic import make_campaign
from lpvjax.synthetic.dfn import add_parameters
from lpvjax.trim import knee

TEMPERATURE = 25.0
NAMES = ("R0 [Ohm]", "R1 [Ohm]", "R2 [Ohm]", "C1 [F]", "C2 [F]")


def table(rows, header) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(out)


def run_lpvjax(campaign, max_steps: int) -> dict:
    t0 = time.perf_counter()
    fit = fit_campaign(campaign, order=2)
    t_sub = time.perf_counter() - t0
    tests = campaign.select(role="fit")
    t0 = time.perf_counter()
    res = refine(fit.model, tests, campaign.ocv, max_steps=max_steps)
    t_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    res2 = refine(fit.model, tests, campaign.ocv, max_steps=max_steps)
    t_warm = time.perf_counter() - t0
    before = {s.role: s.rms_mv for s in validate_campaign(fit.model, campaign)}
    after = {s.role: s.rms_mv for s in validate_campaign(res.model, campaign)}
    n_par = sum(np.size(x) for x in (res.model.log_tau, res.model.r_coef, res.model.r0_coef))
    return {"model": fit.model, "t_subspace": t_sub, "t_cold": t_cold, "t_warm": t_warm, "status": res.status,
            "n_steps": int(res.n_steps), "n_steps_warm": int(res2.n_steps), "n_par": int(n_par),
            "rms_fit_before": before["fit"], "rms_val_before": before["validate"],
            "rms_fit": after["fit"], "rms_val": after["validate"]}


def subspace_start(model) -> dict:
    z = np.array([0.5])
    r0, r, tau = [], [], None
    for d in (0, 1):
        a, b, c = model.resistances(z, TEMPERATURE, d)
        r0.append(float(np.asarray(a)[0]))
        r.append(np.asarray(b)[0])
        tau = np.asarray(c)
    r0, r = float(np.mean(r0)), np.mean(r, axis=0)
    return {"R0 [Ohm]": r0, "R1 [Ohm]": float(r[0]), "R2 [Ohm]": float(r[1]),
            "C1 [F]": float(tau[0] / r[0]), "C2 [F]": float(tau[1] / r[1])}


class PyBOPFit:
    def __init__(self, campaign, *, same_soc: bool = True, solver: str = "dt_max", log: bool = True):
        import pybamm

        self.pybamm = pybamm
        self.solver = self.make_solver(solver)
        self.same_soc = same_soc
        self.log = log
        ocv = campaign_ocv(campaign)
        zg = np.asarray(ocv.soc)
        vg = np.asarray(ocv(zg, TEMPERATURE))
        self.model = pybamm.equivalent_circuit.Thevenin(options={"number of rc elements": 2})
        if same_soc:
            # PyBaMM's ECM counts charge without a coulombic efficiency (dSoC/dt = -I / 3600 Q);
            # lpvjax's count (and the synthetic cell's) applies it on charge.  Same SoC for both:
            soc = self.model.variables["SoC"]
            i = self.model.variables["Current [A]"]
            eta = float(campaign.coulombic_efficiency)
            self.model.rhs[soc] = -i * (1.0 - (1.0 - eta) * (i < 0)) / self.model.param.cell_capacity / 3600
        pv = self.model.default_parameter_values
        add_parameters(pv, {
            "Open-circuit voltage [V]": lambda soc: pybamm.Interpolant(zg, vg, soc, name="OCV", interpolator="linear",
                                                                       extrapolate=True),
            "Cell capacity [A.h]": campaign.capacity_ah,
            "Nominal cell capacity [A.h]": campaign.capacity_ah,
            "Upper voltage cut-off [V]": 10.0,
            "Lower voltage cut-off [V]": 0.0,
            "Initial temperature [K]": TEMPERATURE + 273.15,
            "Ambient temperature [K]": TEMPERATURE + 273.15,
            "Element-1 initial overpotential [V]": 0.0,
            "Element-2 initial overpotential [V]": 0.0,
        })
        self.base = pv

    def reference_rms_mv(self, values: dict, test, ocv) -> float:
        """The same constant-parameter Thevenin, exact discrete-time recursion (zero-order-hold current)."""
        from scipy.signal import lfilter

        from lpvjax.data import soc

        i = test.current_a
        v = np.asarray(ocv(soc(test) if self.same_soc else self._soc_no_eta(test), TEMPERATURE)) - values["R0 [Ohm]"] * i
        for k in (1, 2):
            r, c = values[f"R{k} [Ohm]"], values[f"C{k} [F]"]
            lam = np.exp(-1.0 / (r * c))  # 1 s sampling (checked in main)
            v = v - lfilter([0.0, r * (1.0 - lam)], [1.0, -lam], i)
        return float(1e3 * np.sqrt(np.mean((v - test.voltage_v) ** 2)))

    @staticmethod
    def _soc_no_eta(test):
        return test.initial_soc - np.concatenate([[0.0], np.cumsum(test.current_a[:-1])]) / (3600.0 * test.capacity_ah)

    @staticmethod
    def make_solver(kind: str):
        import pybamm

        if kind == "recommended":
            return None  # pybop.pybamm.RecommendedSolver
        if kind == "tight":
            return pybamm.IDAKLUSolver(rtol=1e-9, atol=1e-9)
        return pybamm.IDAKLUSolver(rtol=1e-6, atol=1e-6, on_failure="ignore", options={"dt_max": 1.0})

    @staticmethod
    def dataset(test):
        import pybop

        return pybop.Dataset({"Time [s]": test.time_s, "Current [A]": test.current_a, "Voltage [V]": test.voltage_v})

    def rms_mv(self, values: dict, test, *, current_sign: float = 1.0, initial_soc: float | None = None,
               solver=None) -> float:
        import pybop

        pv = self.base.copy()
        pv.update({**values, "Initial SoC": test.initial_soc if initial_soc is None else initial_soc})
        ds = pybop.Dataset({"Time [s]": test.time_s, "Current [A]": current_sign * test.current_a,
                            "Voltage [V]": test.voltage_v})
        sol = pybop.pybamm.Simulator(self.model, parameter_values=pv, protocol=ds,
                                   solver=self.solver if solver is None else solver).solve()
        v = np.asarray(sol["Voltage [V]"].data)
        if v.shape != test.voltage_v.shape or not np.all(np.isfinite(v)):
            return float("nan")
        return float(1e3 * np.sqrt(np.mean((v - test.voltage_v) ** 2)))

    def build(self, test, start: dict):
        import pybop

        pv = self.base.copy()
        pv.update({"Initial SoC": test.initial_soc})
        pv.update({k: pybop.Parameter(pybop.Gaussian(x, 0.5 * x, truncated_at=[x / 10, 10 * x]), initial_value=x,
                                      transformation=pybop.LogTransformation() if self.log else None)
                   for k, x in start.items()})
        ds = self.dataset(test)
        sim = pybop.pybamm.Simulator(self.model, parameter_values=pv, protocol=ds, solver=self.solver)
        return pybop.Problem(sim, pybop.SumSquaredError(ds))

    def optimiser(self, problem, which: str, iterations: int):
        import pybop

        if which == "cmaes":
            return pybop.CMAES(problem, options=pybop.PintsOptions(max_iterations=iterations))
        return pybop.SciPyMinimize(problem, options=pybop.SciPyMinimizeOptions(method="L-BFGS-B", maxiter=iterations))

    def fit(self, test, start: dict, which: str, iterations: int, seed: int, warm: bool) -> dict:
        np.random.seed(seed)
        t0 = time.perf_counter()
        problem = self.build(test, start)
        t_build = time.perf_counter() - t0
        result = self.optimiser(problem, which, iterations).run()
        t_cold = time.perf_counter() - t0
        t_warm, n_eval_warm = float("nan"), -1
        if warm:
            np.random.seed(seed)
            t0 = time.perf_counter()
            result2 = self.optimiser(problem, which, iterations).run()
            t_warm, n_eval_warm = time.perf_counter() - t0, int(result2.n_evaluations)
        best = {k: float(np.asarray(v).ravel()[0]) for k, v in result.best_inputs.items()}
        return {"values": best, "t_build": t_build, "t_cold": t_cold, "t_warm": t_warm,
                "n_iter": int(result.n_iterations), "n_eval": int(result.n_evaluations), "n_eval_warm": n_eval_warm,
                "message": str(result.message)[:60], "x0": [float(x) for x in np.asarray(result.x0).ravel()]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-steps", type=int, default=100, help="lpvjax refine max_steps")
    ap.add_argument("--pybop-iterations", type=int, default=100, help="CMA-ES iterations / L-BFGS-B maxiter")
    ap.add_argument("--optimisers", default="cmaes,scipy", help="comma list of cmaes, scipy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pybamm-soc", action="store_true",
                    help="leave PyBaMM's SoC equation as it is (no coulombic efficiency on charge)")
    ap.add_argument("--pybop-solver", choices=("dt_max", "recommended", "tight"), default="dt_max",
                    help="IDAKLU 1e-6 with dt_max = 1 s (default), PyBOP's RecommendedSolver, or IDAKLU 1e-9")
    ap.add_argument("--no-log", action="store_true",
                    help="search R and C directly (PyBOP's ECM example) instead of through pybop.LogTransformation")
    ap.add_argument("--peer-warm", action="store_true",
                    help="run each PyBOP fit a second time on the built problem (nothing to compile: about the cold time)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    try:
        import pybop
    except ImportError:
        print("peer_pybop: pybop is not installed (pip install -e .[pybop]); nothing to compare.")
        return 0
    import pybamm

    print(f"lpvjax {lpvjax.__file__}; pybop {pybop.__version__}; pybamm {pybamm.__version__}; "
          f"load average before {os.getloadavg()}")
    campaign = make_campaign(temperatures=(TEMPERATURE,), seed=0)
    ocv = campaign_ocv(campaign)
    fit_test = campaign.select(role="fit")[0]
    val_test = next(t for t in campaign.tests if t.role == "validate")
    for t in (fit_test, val_test):
        if not np.allclose(np.diff(t.time_s), 1.0):
            raise SystemExit(f"{t.source}: not sampled at 1 s")
        if knee(t, ocv) is not None:
            raise SystemExit(f"{t.source}: has an end-of-discharge knee; the PyBOP score would need trimming")
    print(f"fit {fit_test.source}: {fit_test.n_samples} samples; validation {val_test.source}: {val_test.n_samples}")

    lj = run_lpvjax(campaign, a.max_steps)
    print(f"lpvjax: subspace {lj['t_subspace']:.1f} s; refine {lj['status']}, {lj['n_steps']} steps "
          f"(warm {lj['n_steps_warm']}), cold {lj['t_cold']:.1f} s, warm {lj['t_warm']:.1f} s; "
          f"RMS fit {lj['rms_fit_before']:.3f} -> {lj['rms_fit']:.3f} mV, "
          f"validation {lj['rms_val_before']:.3f} -> {lj['rms_val']:.3f} mV")

    peer = PyBOPFit(campaign, same_soc=not a.pybamm_soc, solver=a.pybop_solver, log=not a.no_log)
    start = subspace_start(lj["model"])
    rms0_fit, rms0_val = peer.rms_mv(start, fit_test), peer.rms_mv(start, val_test)
    flipped = peer.rms_mv(start, fit_test, current_sign=-1.0, initial_soc=0.1)  # charge-positive reading
    print(f"PyBOP start (lpvjax subspace model at SoC 0.5): {', '.join(f'{k} {v:.4g}' for k, v in start.items())}; "
          f"RMS at start: fit {rms0_fit:.3f} mV, validation {rms0_val:.3f} mV "
          f"(sign check: current negated, from SoC 0.1: {flipped:.1f} mV)")
    rows = [["lpvjax refine (LM)", "2-RC LPV: R0, R1, R2 per SoC knot and direction, tau1, tau2",
             f"{lj['n_par']}", f"{lj['t_cold']:.1f}", f"{lj['t_warm']:.1f}", f"{lj['n_steps']} LM steps",
             f"{lj['rms_fit']:.3f}", f"{lj['rms_val']:.3f}"]]
    out = {"lpvjax": {k: v for k, v in lj.items() if k != "model"}, "start": start,
           "same_soc": not a.pybamm_soc, "log_transformation": not a.no_log, "pybop_solver": a.pybop_solver,
           "pybop_start_rms": [rms0_fit, rms0_val]}
    for which in [w.strip() for w in a.optimisers.split(",") if w.strip()]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = peer.fit(fit_test, start, which, a.pybop_iterations, a.seed, a.peer_warm)
        r["rms_fit"], r["rms_val"] = peer.rms_mv(r["values"], fit_test), peer.rms_mv(r["values"], val_test)
        r["rms_fit_ref"] = peer.reference_rms_mv(r["values"], fit_test, ocv)
        r["rms_val_ref"] = peer.reference_rms_mv(r["values"], val_test, ocv)
        print(f"PyBOP {which}: {r['n_iter']} iterations, {r['n_eval']} evaluations, cold {r['t_cold']:.1f} s "
              f"(model build {r['t_build']:.2f} s), warm {r['t_warm']:.1f} s ({r['n_eval_warm']} evaluations); "
              f"{r['message']}; fitted "
              f"{', '.join(f'{k} {v:.4g}' for k, v in r['values'].items())}; "
              f"tau {r['values']['R1 [Ohm]'] * r['values']['C1 [F]']:.1f}, "
              f"{r['values']['R2 [Ohm]'] * r['values']['C2 [F]']:.1f} s; same model by the exact recursion: RMS "
              f"fit {r['rms_fit_ref']:.3f}, validation {r['rms_val_ref']:.3f} mV")
        label = {"cmaes": "PyBOP CMAES (its ECM example)", "scipy": "PyBOP SciPyMinimize L-BFGS-B"}[which]
        rows.append([label, "2-RC Thevenin: R0, R1, R2, C1, C2 constant", "5", f"{r['t_cold']:.1f}",
                     f"{r['t_warm']:.1f}" if a.peer_warm else "not run", f"{r['n_eval']} cost evals ({r['n_iter']} iter)",
                     f"{r['rms_fit']:.3f}", f"{r['rms_val']:.3f}"])
        out[which] = r
    print()
    print(table(rows, ["tool", "model class", "params", "wall cold/s", "wall warm/s", "evaluations / steps",
                       "RMS fit/mV", "RMS validation/mV"]))
    print()
    for which in ("cmaes", "scipy"):
        if which in out:
            print(f"time ratio PyBOP {which} / lpvjax refine: cold/cold {out[which]['t_cold'] / lj['t_cold']:.1f}x, "
                  f"cold/(subspace + cold refine) {out[which]['t_cold'] / (lj['t_subspace'] + lj['t_cold']):.1f}x, "
                  f"PyBOP cold / lpvjax warm {out[which]['t_cold'] / lj['t_warm']:.0f}x")
    load = os.getloadavg()
    print(f"load average after: {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f} ({os.cpu_count()} cores)")
    out["load_after"] = load
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
