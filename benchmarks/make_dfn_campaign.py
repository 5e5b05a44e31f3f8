#!/usr/bin/env python3
"""Write a physics-based (PyBaMM) campaign folder for the benchmarks (``pip install -e ".[pybamm]"``).

    python benchmarks/make_dfn_campaign.py OUT                      # paper protocol, Prada2013 LFP, DFN
    python benchmarks/make_dfn_campaign.py OUT --variant hysteresis # LFP one-state hysteresis OCP
    python benchmarks/make_dfn_campaign.py OUT --variant entropic   # dU/dT, OCV measured at 25 degC only
    python benchmarks/make_dfn_campaign.py OUT --cell Chen2020      # NMC811 (LG M50)
    python benchmarks/make_dfn_campaign.py OUT --protocol hppc,drive --temperatures 10,25,40
    python benchmarks/make_dfn_campaign.py OUT --protocol hppc:fit,drive   # fit on HPPC tests, drive cycles held out

The paper's protocol (step tests 90 -> 10 %% SoC for fitting, capped at 1 C at or below
0 degC; 2-3 C pulses 90 -> 50 %% at 15-45 degC for validation), 1 mV / 5 mA noise, 1 s
sampling, the OCV from C/50 discharge and charge at 25 degC.  About 20 s of DFN time per
test on one core; the README's tables used seed 7.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

from lpvjax.synthetic.dfn import PROTOCOLS, Protocol, paper_protocol, write_physics_campaign


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", help="campaign folder to write")
    ap.add_argument("--cell", default="Prada2013", help="PyBaMM parameter set (default Prada2013)")
    ap.add_argument("--variant", choices=("hysteresis", "entropic"), default=None)
    ap.add_argument("--model", default="DFN", choices=("DFN", "SPMe", "SPM"))
    ap.add_argument("--temperatures", default="-5,0,5,15,25,35,45", help="degC, comma-separated")
    ap.add_argument("--protocol", default="paper",
                    help=f"'paper' or a comma-separated list of {sorted(PROTOCOLS)}, each with an optional "
                         "':fit' or ':validate' that overrides its default role (step: fit, the others: "
                         "validate), e.g. 'hppc:fit,drive' (default paper)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--dt", type=float, default=1.0, help="sampling period (s)")
    ap.add_argument("--start-soc", type=float, default=None,
                    help="SoC the step/pulse/HPPC tests start at (default 0.9; an NMC cell charged at 0.9 "
                         "meets its 4.2 V cut-off at once)")
    args = ap.parse_args(argv)
    temps = tuple(float(t) for t in args.temperatures.split(","))
    if args.protocol == "paper":
        protocols = paper_protocol(temps)
    else:
        protocols = []
        for item in args.protocol.split(","):
            kind, _, role = item.strip().partition(":")  # 'hppc:fit' overrides the default role
            if role and role not in ("fit", "validate"):
                ap.error(f"--protocol {item.strip()!r}: the role after ':' is 'fit' or 'validate'")
            protocols.append(Protocol(kind, temps, role or None))
        protocols = tuple(protocols)
    if args.start_soc is not None:
        protocols = tuple(
            Protocol(p.kind, p.temperatures_c, p.role, {**p.options, "start_soc": args.start_soc}
                     if p.kind != "drive" else p.options, p.cold_c_rate, p.cold_below_c) for p in protocols)
    t0 = time.time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        path = write_physics_campaign(
            args.out, parameter_set=args.cell, protocols=protocols, variant=args.variant, model=args.model,
            seed=args.seed, dt_s=args.dt, initial_soc=0.9 if args.start_soc is None else args.start_soc, progress=lambda m: print(f"{time.time() - t0:7.1f} s  {m}", file=sys.stderr),
        )
    print(f"wrote {path} in {time.time() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
