#!/usr/bin/env python3
"""Where a fit's time goes: seconds and XLA compilations per pipeline stage, cold and warm.

    python benchmarks/bench_pipeline.py                          # the demo's synthetic campaign
    python benchmarks/bench_pipeline.py --campaign ../shared/data/plett_a123
    python benchmarks/bench_pipeline.py --campaign DFN_FOLDER --refine-steps 10

Runs ``load_campaign`` (or the synthetic generator), ``fit_campaign``,
``validate_campaign`` and optionally ``refine`` twice in one process: the first
pass is cold (empty in-memory compile cache; the persistent cache is turned off
for this script), the second warm.  Each stage is timed by wrapping the function
that implements it, up to the moment its device results are ready (JAX dispatch is
asynchronous); a stage called inside another is counted in both (the table is
inclusive).  Compilations are counted from JAX's
``/jax/core/compile/backend_compile_duration`` events, attributed to the
innermost stage running.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from collections import defaultdict

os.environ.setdefault("LPVJAX_CACHE_DIR", "off")

import jax  # noqa: E402

import lpvjax  # noqa: E402
from lpvjax import campaign, data, isothermal, kinetics, ocv, physical, pipeline, scheduling, subspace, trim  # noqa: E402

#: (label, module, function name): the stages, in pipeline order.
STAGES = [
    ("loading", campaign, "load_campaign"),
    ("resampling", data, "resample"),
    ("OCV evaluation (over-voltage)", ocv, "overvoltage"),
    ("excitation check", scheduling, "check_excitation"),
    ("Gram accumulation", subspace, "_experiment_gram_host"),
    ("factorisation and SVD (projection)", subspace, "_projection"),
    ("A, C for one order", subspace.Projection, "ac"),
    ("B/D/x0 fit (physical, NNLS)", physical, "fit_standard_form"),
    ("RMS simulations (isothermal, batched)", isothermal, "lti_outputs"),
    ("order search (per temperature)", isothermal, "_identify_physical"),
    ("identify one temperature", isothermal, "identify_isothermal"),
    ("knot search", pipeline, "_with_knot_search"),
    ("Butler-Volmer search (kinetics)", pipeline, "identify_kinetics"),
    ("fit_campaign", pipeline, "fit_campaign"),
    ("validate_campaign", pipeline, "validate_campaign"),
]

seconds: dict[str, float] = defaultdict(float)
calls: dict[str, int] = defaultdict(int)
compiles: dict[str, int] = defaultdict(int)
_stack: list[str] = []


def _on_event(name, *args, **kwargs):
    if name == "/jax/core/compile/backend_compile_duration":
        compiles[_stack[-1] if _stack else "(outside the stages)"] += 1


jax.monitoring.register_event_duration_secs_listener(_on_event)


def _wrap(label, owner, name):
    fn = getattr(owner, name)

    def timed(*a, **k):
        _stack.append(label)
        t0 = time.perf_counter()
        try:
            # wait for the stage's device results: JAX dispatch is asynchronous, and otherwise
            # a stage that only dispatches (the Gram) would show its compute in the next one
            return jax.block_until_ready(fn(*a, **k))
        finally:
            seconds[label] += time.perf_counter() - t0
            calls[label] += 1
            _stack.pop()

    setattr(owner, name, timed)
    # modules that imported the function by name get the wrapper too
    for mod in (pipeline, isothermal, campaign, data, ocv, subspace, trim, kinetics):
        if getattr(mod, name, None) is fn:
            setattr(mod, name, timed)


for label, owner, name in STAGES:
    if hasattr(owner, name):  # an older checkout (run against it for a side-by-side) may lack a stage
        _wrap(label, owner, name)


def one_pass(args):
    seconds.clear(), calls.clear(), compiles.clear()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if args.campaign:
            c = campaign.load_campaign(args.campaign)
        else:
            c = lpvjax.synthetic.make_campaign()
        fit = pipeline.fit_campaign(c)
        pipeline.validate_campaign(fit.model, c)
        if args.refine_steps:
            _stack.append("refine")
            t1 = time.perf_counter()
            lpvjax.refine(fit.model, c.select(role="fit"), c.ocv, max_steps=args.refine_steps)
            seconds["refine"] += time.perf_counter() - t1
            calls["refine"] += 1
            _stack.pop()
    return time.perf_counter() - t0


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give a whole number >= 1")
    return value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--campaign", help="campaign folder (default: the synthetic demo campaign)")
    ap.add_argument("--refine-steps", type=int, default=0, help="also refine, this many LM steps")
    ap.add_argument("--warm-repeats", type=_positive, default=1,
                    help="warm passes (the table shows the fastest, by total; with more than one, "
                         "fit_campaign's min and median are printed too)")
    args = ap.parse_args(argv)
    rows = {}
    warm = []
    for which in ["cold"] + ["warm"] * args.warm_repeats:
        total = one_pass(args)
        row = (total, dict(seconds), dict(calls), dict(compiles))
        if which == "cold":
            rows["cold"] = row
        else:
            warm.append(row)
    rows["warm"] = min(warm, key=lambda r: r[0])
    labels = [s[0] for s in STAGES] + (["refine"] if args.refine_steps else []) + ["(outside the stages)"]
    print(f"{'stage':38s} {'calls':>5s} {'cold s':>8s} {'cold compiles':>13s} {'warm s':>8s} {'warm compiles':>13s}")
    for lab in labels:
        c_s, c_c = rows["cold"][1].get(lab, 0.0), rows["cold"][3].get(lab, 0)
        w_s, w_c = rows["warm"][1].get(lab, 0.0), rows["warm"][3].get(lab, 0)
        n = rows["cold"][2].get(lab, 0)
        if n or c_c or w_c:
            print(f"{lab:38s} {n:5d} {c_s:8.2f} {c_c:13d} {w_s:8.2f} {w_c:13d}")
    print(f"{'total (inclusive stages overlap)':38s} {'':5s} {rows['cold'][0]:8.2f} {sum(rows['cold'][3].values()):13d} "
          f"{rows['warm'][0]:8.2f} {sum(rows['warm'][3].values()):13d}")
    if len(warm) > 1:
        fits = sorted(r[1].get("fit_campaign", 0.0) for r in warm)
        print(f"fit_campaign over {len(warm)} warm passes: min {fits[0]:.2f} s, median {statistics.median(fits):.2f} s")
    print(f"load average: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
