#!/usr/bin/env python3
"""Held-out checks on a campaign: time split and leave-one-temperature-out (lpvjax.holdout).

    python benchmarks/holdout.py ../shared/data/plett_a123                 # time split 0.6, subspace only
    python benchmarks/holdout.py ../shared/data/plett_a123 --refine-steps 30
    python benchmarks/holdout.py ../shared/data/plett_a123 --add-effect hysteresis   # "after repair"
    python benchmarks/holdout.py CAMPAIGN --loto                           # leave one temperature out

Prints one row per test: RMS (mV) on the fitted first part and on the held-out rest
(whole and SoC 5-95 %), and whether the held-out part leaves the identified SoC range.
With ``--plett`` the ESC reference of that folder's NOTICE.md is printed beside it.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from _table import print_table

from lpvjax.campaign import load_campaign
from lpvjax.holdout import leave_one_temperature_out, time_split

#: Plett's ESC model on his dynamic tests (NOTICE.md of shared/data/plett_a123), RMS mV over SoC 5-95 %.
ESC_AS_FITTED = {-25: 88.4, -15: 27.1, -5: 23.0, 5: 15.5, 15: 18.3, 25: 22.1, 35: 18.2, 45: 9.2}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("campaign")
    ap.add_argument("--fraction", type=float, default=0.6, help="fitted share of each test (default 0.6)")
    ap.add_argument("--refine-steps", type=int, default=0, help="refine on the fitted parts (default 0: subspace only)")
    ap.add_argument("--add-effect", action="append", default=[], metavar="EFFECT",
                    help="time split: add this effect (e.g. hysteresis) by a joint refit on the fitted parts")
    ap.add_argument("--loto", action="store_true", help="leave one temperature out instead of the time split")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    if not (Path(args.campaign) / "campaign.json").is_file():
        print(f"{args.campaign}: no campaign.json; skipped", file=sys.stderr)
        return 0
    c = load_campaign(args.campaign)
    t0 = time.time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if args.loto:
            rows = leave_one_temperature_out(c, progress=lambda m: print(m, file=sys.stderr))
        else:
            rows, _ = time_split(c, args.fraction, refine_steps=args.refine_steps, add_effects=args.add_effect,
                                 progress=lambda m: print(m, file=sys.stderr))
    print(f"{'loto' if args.loto else f'time split {args.fraction:g}'} in {time.time() - t0:.0f} s", file=sys.stderr)
    esc = "plett" in str(args.campaign).lower()
    head = ["file", "T/degC", "fit RMS/mV", "held-out RMS/mV", "held-out 5-95 %/mV", "SoC extrapolated"]
    if esc:
        head.append("ESC as fitted (5-95 %)/mV")
    lines = []
    for r in rows:
        cells = [r.file, f"{r.temperature_c:g}", f"{r.fit_rms_mv:.1f}", f"{r.heldout_rms_mv:.1f}",
                 f"{r.heldout_rms_mv_soc_5_95:.1f}", "yes" if r.extrapolated_soc else "no"]
        if esc:
            cells.append(f"{ESC_AS_FITTED.get(int(round(r.temperature_c)), float('nan')):.1f}")
        lines.append(cells)
    print_table(head, lines, markdown=args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
