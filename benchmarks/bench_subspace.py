#!/usr/bin/env python3
"""Accuracy of the subspace identification on the built-in synthetic campaign.

Identifies every temperature of the synthetic A123-like campaign (known
truth, 1 mV noise) at a fixed order 2 and prints, per temperature, the true
and identified time constants, the worst R0(z, dir) error over the SoC range
the step tests cover, and the open-loop RMS on the fit and validation tests
against the noise level.  Targets (issue 3): tau within 5 %, R0 within 3 %,
validation RMS within 1.5x the noise.

For speed against SLICOT / nfoursid see ``bench_subspace_speed.py``.

    python benchmarks/bench_subspace.py [--order 2] [--seed 0] [--noise 1e-3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import lpvjax  # noqa: F401  (float64)
from lpvjax.isothermal import equivalent_circuit
from lpvjax.pipeline import fit_campaign, validate_campaign
from lpvjax.synthetic import a123_like_params, make_campaign, true_parameters


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--order", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--block-rows", type=int, default=None, help="subspace block rows (default: lpvjax's)")
    ap.add_argument("--noise", type=float, default=1e-3, help="voltage noise std (V)")
    ap.add_argument("--soc-lo", type=float, default=0.1, help="SoC range for the R0 comparison")
    ap.add_argument("--soc-hi", type=float, default=0.9)
    a = ap.parse_args(argv)

    campaign = make_campaign(seed=a.seed, noise_std=a.noise)
    params = a123_like_params(campaign.temperatures)
    t0 = time.perf_counter()
    kw = {} if a.block_rows is None else {"block_rows": a.block_rows}
    fit = fit_campaign(campaign, order=a.order, **kw)
    t_fit = time.perf_counter() - t0
    scores = validate_campaign(fit.model, campaign)
    grid = np.linspace(a.soc_lo, a.soc_hi, 81)
    inner = (grid >= a.soc_lo + 0.05 - 1e-9) & (grid <= a.soc_hi - 0.05 + 1e-9)

    print(f"synthetic A123-like campaign, seed {a.seed}, noise {1e3 * a.noise:g} mV, order {a.order}, "
          f"block rows {fit.isothermal[0].subspace.block_rows}; "
          f"identification of {len(fit.isothermal)} temperatures took {t_fit:.2f} s\n")
    hdr = ["T/degC", "tau true/s", "tau ident/s", "max tau err %", "max R0 err % dis/chg",
           f"same, SoC {a.soc_lo + 0.05:g}-{a.soc_hi - 0.05:g}", "fit RMS/mV", "val RMS/mV"]
    rows, ok = [], True
    for r in fit.isothermal:
        T = r.model.temperature_c
        truth = true_parameters(params, T, grid)
        ec = equivalent_circuit(r.model, grid)
        tau_true = truth.tau_s[:, 0]
        tau_err = 100 * np.max(np.abs(ec.tau_s - tau_true) / tau_true)
        rel_dis = np.abs(ec.r0_ohm[1] - truth.r0_discharge_ohm) / truth.r0_discharge_ohm
        rel_chg = np.abs(ec.r0_ohm[0] - truth.r0_charge_ohm) / truth.r0_charge_ohm
        e_dis, e_chg = 100 * rel_dis.max(), 100 * rel_chg.max()
        i_dis, i_chg = 100 * rel_dis[inner].max(), 100 * rel_chg[inner].max()
        fit_rms = [s.rms_mv for s in scores if s.temperature_c == T and s.role == "fit"]
        val_rms = [s.rms_mv for s in scores if s.temperature_c == T and s.role == "validate"]
        ok &= tau_err < 5 and max(e_dis, e_chg) < 3 and all(v < 1.5e3 * a.noise for v in val_rms)
        rows.append([
            f"{T:g}", ", ".join(f"{x:.2f}" for x in tau_true), ", ".join(f"{x:.2f}" for x in ec.tau_s),
            f"{tau_err:.2f}", f"{e_dis:.2f} / {e_chg:.2f}", f"{i_dis:.2f} / {i_chg:.2f}", ", ".join(f"{x:.3f}" for x in fit_rms),
            ", ".join(f"{x:.3f}" for x in val_rms) or "-",
        ])
    widths = [max(len(x[c]) for x in [hdr, *rows]) for c in range(len(hdr))]
    for row in [hdr, ["-" * w for w in widths], *rows]:
        print("  ".join(x.rjust(w) for x, w in zip(row, widths)))
    print(f"\ntargets: tau < 5 %, R0 < 3 % on SoC {a.soc_lo:g}-{a.soc_hi:g}, validation RMS < "
          f"{1.5e3 * a.noise:.2f} mV: {'all met' if ok else 'NOT all met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
