#!/usr/bin/env python3
"""The discrepancy workflow on synthetic campaigns that each hide one effect (and a pair, and none).

For every hidden effect of lpvjax.synthetic (default magnitude): the campaign (fit step tests and
held-out pulse tests at the temperatures given), the plain LPV model (subspace, order 2, then
joint refinement), then ``find_effects``; prints what it names, the parameters it fits, the
held-out RMS before and after, and the time.  ``--plett`` runs it on the real A123 data instead
(order 1; no held-out tests there, so significance and RMS are on the fit tests).

    python benchmarks/bench_diagnose.py                 # 5 and 45 degC, 2 s sampling, 0.1 mV noise
    python benchmarks/bench_diagnose.py --temperatures 5,25,45 --dt 1 --markdown
    python benchmarks/bench_diagnose.py --plett ../shared/data/plett_a123
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings
from pathlib import Path

import numpy as np
from _table import print_table

import lpvjax
from lpvjax import synthetic as S
from lpvjax.diagnose import find_effects
from lpvjax.pipeline import rms_errors

HIDDEN = {
    "(none)": (),
    "hysteresis": ("hysteresis",),
    "ocv_temperature": ("ocv_temperature",),
    "current_dependent_resistance": ("current_dependent_resistance",),
    "missing_slow_branch": ("missing_slow_branch",),
    "soc_dependent_time_constants": ("soc_dependent_time_constants",),
    "self_heating": ("self_heating",),
    "soc_drift": ("soc_drift",),
    "hysteresis + current_dependent_resistance": ("hysteresis", "current_dependent_resistance"),
}


def _fmt(params: dict) -> str:
    out = []
    for k, v in params.items():
        if isinstance(v, list):
            v = "[" + ", ".join(f"{x:.3g}" for x in v[:3]) + (", ..." if len(v) > 3 else "") + "]"
        elif isinstance(v, float):
            v = f"{v:.4g}"
        out.append(f"{k}={v}")
    return ", ".join(out)


def synthetic(args) -> None:
    temps = tuple(float(x) for x in args.temperatures.split(","))
    rows = []
    for label, hidden in HIDDEN.items():
        t0 = time.perf_counter()
        c = S.make_campaign(temperatures=temps, validate_temperatures=temps, effects=S.Effects.only(*hidden),
                            dt_s=args.dt, noise_std=args.noise, seed=args.seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = lpvjax.fit_campaign(c, order=2, stabilise=True, kinetics=False)  # plain LPV
            plain = lpvjax.refine(fit.model, c.select(role="fit"), c.ocv, max_steps=30).model
        t1 = time.perf_counter()
        wf = find_effects(plain, [t for t in c.tests if t.role in ("fit", "validate")], c.ocv,
                          max_rounds=len(hidden) + 1)
        t2 = time.perf_counter()
        d0 = wf.diagnoses[0]
        names = " -> ".join(e["name"] for e in wf.effects) or "none"
        rms = " -> ".join([f"{d0.held_rms_mv:.3f}"] + [f"{e['rms_after_mv']:.3f}" for e in wf.effects])
        params = "; ".join(_fmt(e["parameters"]) for e in wf.effects)
        rows.append([label, names, rms, params, f"{t1 - t0:.0f} + {t2 - t1:.0f}"])
        print(f"  {label}: {names} ({rms} mV) [{wf.stopped}]", flush=True)
    head = ["hidden effect", "named (in order)", "held-out RMS / mV", "fitted parameters", "time / s (plain + workflow)"]
    print_table(head, rows, markdown=args.markdown)


def plett(args) -> None:
    folder = Path(args.plett)
    if not (folder / "campaign.json").exists():
        print(f"{folder}: not found; skipped")
        return
    campaign = lpvjax.load_campaign(folder)
    temps = [float(x) for x in args.plett_temperatures.split(",")] if args.plett_temperatures else campaign.temperatures
    rows = []
    for temp in temps:
        # the samples below 5 % SoC (the last minutes to the cut-off voltage, hundreds of mV off any
        # linear model) would dominate every fit: trim there, as Plett's comparison (5-95 %) does
        tests = [_trim(t, 0.05) for t in campaign.select(role="fit", temperature_c=temp)]
        sub = dataclasses.replace(campaign, tests=tuple(tests))
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = lpvjax.fit_campaign(sub, order=1, kinetics=False)
            plain = lpvjax.refine(fit.model, tests, campaign.ocv, max_steps=args.max_steps).model
        wf = find_effects(plain, tests, campaign.ocv, max_rounds=args.rounds, max_steps=args.max_steps)
        names = " -> ".join(e["name"] for e in wf.effects) or "none"
        full = campaign.select(role="fit", temperature_c=temp)
        r595 = [np.mean([rms_errors(m, t, campaign.ocv, extrapolate=True).rms_mv_soc_5_95 for t in full])
                for m in (plain, *[r.model for r in wf.repairs])]
        rms = " -> ".join(f"{x:.1f}" for x in r595)
        rows.append([f"{temp:g}", names, rms, "; ".join(_fmt(e["parameters"]) for e in wf.effects),
                     f"{time.perf_counter() - t0:.0f}"])
        print(f"  {temp:g} degC: {names} ({rms} mV) [{wf.stopped}]", flush=True)
    print_table(["T / degC", "named (in order)", "RMS 5-95 % SoC / mV", "fitted parameters", "time / s"], rows,
                markdown=args.markdown)


def _trim(test, soc_min: float):
    """The test up to the first sample whose SoC is below ``soc_min``."""
    z = lpvjax.soc(test)
    n = int(np.argmax(z < soc_min)) if np.any(z < soc_min) else z.size
    return lpvjax.make_test(test.time_s[:n], test.current_a[:n], test.voltage_v[:n], temperature_c=test.temperature_c,
                            initial_soc=test.initial_soc, capacity_ah=test.capacity_ah,
                            coulombic_efficiency=test.coulombic_efficiency, role=test.role, source=test.source)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--temperatures", default="5,45")
    p.add_argument("--dt", type=float, default=2.0)
    p.add_argument("--noise", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--markdown", action="store_true")
    p.add_argument("--plett", metavar="FOLDER", help="run on the real A123 campaign folder instead")
    p.add_argument("--plett-temperatures", default=None, help="comma-separated subset (default all)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=40)
    args = p.parse_args()
    if args.plett:
        plett(args)
    else:
        synthetic(args)


if __name__ == "__main__":
    main()
