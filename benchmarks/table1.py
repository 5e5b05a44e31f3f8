#!/usr/bin/env python3
"""RMS voltage errors in the layout of Hu & Yurkovich's Table 1.

Generates the built-in synthetic A123-like campaign
(``lpvjax.synthetic.make_campaign``, 1 mV noise) or reads a campaign folder,
identifies every temperature (``fit_campaign``), refines all temperatures
jointly (``lpvjax.refine``), validates both models on every fit/validate
test and prints one row per temperature: RMS (mV) on the fit and the
validation data for the subspace-only and the refined model.

    python benchmarks/table1.py                       # synthetic campaign, seed 0
    python benchmarks/table1.py --markdown            # the README's table
    python benchmarks/table1.py --campaign ../shared/data/plett_a123 --order 1 --soc-5-95

Progress and timings go to stderr, the table to stdout.  A ``--campaign``
folder that does not exist is skipped with a message (exit 0), so the
script can run where the real data are not present.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from _table import print_table

import lpvjax  # noqa: F401  (float64)
from lpvjax.campaign import load_campaign
from lpvjax.pipeline import (
    RMS_TABLE_HEADER,
    campaign_ocv,
    fit_campaign,
    rms_table,
    validate_campaign,
)
from lpvjax.refine import refine
from lpvjax.synthetic import make_campaign


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def progress(step: int, cost: float) -> None:
    if step:
        say(f"  step {step:3d}  cost {cost:.6g}")


def format_rows(rows, digits: int) -> list[list[str]]:
    return [[f"{r[0]:g}", *("-" if v is None else f"{v:.{digits}f}" for v in r[1:])] for r in rows]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("--campaign", metavar="FOLDER", help="campaign folder (default: the synthetic campaign)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic campaign (default 0)")
    ap.add_argument("--order", type=int, default=None, help="fix the model order (default: from singular values)")
    ap.add_argument("--max-steps", type=int, default=100, help="Levenberg-Marquardt step budget (default 100)")
    ap.add_argument("--soc-5-95", action="store_true", help="RMS over SoC 5-95 %% only (default: whole test)")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    ap.add_argument("--digits", type=int, default=3, help="decimals in the table (default 3)")
    args = ap.parse_args(argv)
    warnings.showwarning = lambda msg, cat, *a, **k: say(f"table1: warning: {msg}")  # one line each

    stages: list[tuple[str, float]] = []
    t0 = time.perf_counter()
    if args.campaign:
        if not (Path(args.campaign) / "campaign.json").is_file():
            say(f"table1: no campaign at {args.campaign} (no campaign.json); skipped.")
            return 0
        campaign = load_campaign(args.campaign)
        what = f"campaign {args.campaign}"
    else:
        campaign = make_campaign(seed=args.seed)
        what = f"synthetic A123-like campaign (lpvjax.synthetic.make_campaign, seed {args.seed}, 1 mV noise)"
    stages.append(("load / generate campaign", time.perf_counter() - t0))
    say(f"{what}: {len(campaign.tests)} tests at {', '.join(f'{t:g}' for t in campaign.temperatures)} degC")

    t0 = time.perf_counter()
    fit = fit_campaign(campaign, order=args.order, progress=say)
    stages.append(("subspace identification", time.perf_counter() - t0))
    say(f"order {fit.order} (votes per temperature: {', '.join(f'{t:g}: {o}' for t, o in fit.order_votes)})")

    t0 = time.perf_counter()
    tests = campaign.select(role="fit")
    say(f"refining jointly on {len(tests)} fit tests (up to {args.max_steps} steps) ...")
    res = refine(fit.model, tests, campaign_ocv(campaign), max_steps=args.max_steps, progress=progress)
    stages.append(("joint refinement", time.perf_counter() - t0))
    say(f"refinement: {res.message} after {res.n_steps} steps")

    t0 = time.perf_counter()
    before, after = validate_campaign(fit.model, campaign), validate_campaign(res.model, campaign)
    stages.append(("validation (both models)", time.perf_counter() - t0))

    rows = rms_table(before, after, campaign.temperatures, field="rms_mv_soc_5_95" if args.soc_5_95 else "rms_mv")
    span = "over SoC 5-95 %" if args.soc_5_95 else "over the whole test"
    print(f"RMS voltage error in mV {span}, open loop from rest; {what}; order {fit.order}; "
          f"refinement {res.message} ({res.n_steps} steps)")
    print()
    print_table(list(RMS_TABLE_HEADER), format_rows(rows, args.digits), markdown=args.markdown)
    for name, sec in stages:
        say(f"  {name:<28s} {sec:7.1f} s")
    say(f"  {'total':<28s} {sum(s for _, s in stages):7.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
