#!/usr/bin/env python3
"""Joint refinement: accuracy on the synthetic campaign, held-out temperature, scipy peer, real data.

Sections (each prints a table):

1. ``synthetic``: the built-in A123-like campaign (1 mV noise): subspace
   model, then ``lpvjax.refine`` on all fit tests; RMS per test against the
   noise (targets: fit <= 1.1x, validation <= 1.5x), time constants and R0
   against the truth, compile+run time and peak memory.
2. ``holdout``: the same with the 15 degC tests left out of identification
   and refinement; RMS at 15 degC (target <= 2x the noise).
3. ``scipy``: ``scipy.optimize.least_squares`` (method ``trf``, the same
   residual function and the same forward-mode Jacobian) from the same start,
   time and final cost side by side with optimistix in one run.
4. ``speed``: 7 temperatures x 2e4 samples of drive-cycle data, refinement
   compile+run time and peak memory (target: under 60 s on 2 cores).
5. ``plett``: real A123 data (../shared/data/plett_a123, skipped when absent):
   RMS per temperature over SoC 5-95 % and the whole test for the subspace
   and the refined model, beside Plett's ESC model without hysteresis
   (NOTICE.md of that folder).

    python benchmarks/bench_refine.py [--sections synthetic,holdout,scipy,plett]
"""

from __future__ import annotations

import argparse
import resource
import time
import warnings
from pathlib import Path

import numpy as np
from _table import print_table

import lpvjax  # noqa: F401  (float64)
from lpvjax.isothermal import equivalent_circuit
from lpvjax.pipeline import fit_campaign, validate_campaign
from lpvjax.refine import refine
from lpvjax.synthetic import a123_like_params, make_campaign, true_parameters

PLETT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plett_a123"
#: Plett's ESC model with its hysteresis terms set to zero, RMS (mV) over SoC 5-95 % (NOTICE.md).
PLETT_ESC_NO_HYST = {-25: 146.1, -15: 59.7, -5: 43.6, 5: 32.8, 15: 31.5, 25: 33.7, 35: 29.4, 45: 19.1}
PLETT_ESC = {-25: 88.4, -15: 27.1, -5: 23.0, 5: 15.5, 15: 18.3, 25: 22.1, 35: 18.2, 45: 9.2}


def table(rows, header):
    """:func:`_table.print_table` of ``rows`` under ``header``, then a blank line."""
    print_table(header, [[str(x) for x in r] for r in rows])
    print()


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def synthetic(args) -> None:
    noise = 1e-3
    campaign = make_campaign(seed=args.seed, noise_std=noise)
    params = a123_like_params(campaign.temperatures)
    t0 = time.perf_counter()
    fit = fit_campaign(campaign, order=2, block_rows=args.block_rows)
    t_fit = time.perf_counter() - t0
    fit_tests = campaign.select(role="fit")
    rss0 = peak_rss_mb()
    res = refine(fit.model, fit_tests, campaign.ocv, smooth_soc=args.smooth, smooth_temperature=args.smooth,
                 max_steps=args.max_steps)
    n_par = sum(np.size(x) for x in (res.model.log_tau, res.model.r_coef, res.model.r0_coef)) + res.initial_states_v.size
    n_samp = sum(t.n_samples for t in fit_tests)
    print(f"== synthetic A123-like campaign, 1 mV noise: {len(fit_tests)} fit tests, {n_samp} samples, "
          f"{n_par} parameters")
    print(f"subspace identification {t_fit:.1f} s; refinement {res.message} in {res.n_steps} steps, "
          f"{res.seconds:.1f} s compile+run, peak RSS {peak_rss_mb():.0f} MB (before refine {rss0:.0f} MB)\n")
    before = {s.file: s.rms_mv for s in validate_campaign(fit.model, campaign)}
    after = validate_campaign(res.model, campaign)
    rows = []
    for s in after:
        target = (1.1 if s.role == "fit" else 1.5) * 1e3 * noise
        rows.append([s.file, s.role, f"{s.temperature_c:g}", f"{before[s.file]:.3f}", f"{s.rms_mv:.3f}",
                     f"{target:.2f}", "yes" if s.rms_mv <= target else "NO"])
    table(rows, ["test", "role", "T/degC", "subspace RMS/mV", "refined RMS/mV", "target/mV", "met"])
    grid = np.linspace(0.15, 0.85, 15)
    rows = []
    for T in campaign.temperatures:
        truth = true_parameters(params, T, grid)
        r0 = res.model.resistances(grid, T, 1)[0]
        r0c = res.model.resistances(grid, T, 0)[0]
        iso = next(r.model for r in fit.isothermal if r.model.temperature_c == T)
        tau_sub = equivalent_circuit(iso, grid).tau_s
        rows.append([f"{T:g}", ", ".join(f"{x:.1f}" for x in truth.tau_s[:, 0]), ", ".join(f"{x:.1f}" for x in tau_sub),
                     ", ".join(f"{x:.1f}" for x in np.exp(np.asarray(res.model.at_temperature(T)[0]))),
                     f"{100 * np.max(np.abs(np.asarray(r0) / truth.r0_discharge_ohm - 1)):.2f}",
                     f"{100 * np.max(np.abs(np.asarray(r0c) / truth.r0_charge_ohm - 1)):.2f}"])
    table(rows, ["T/degC", "tau true/s", "tau subspace/s", "tau refined/s", "R0 dis err %", "R0 chg err %"])


def holdout(args) -> None:
    noise = 1e-3
    campaign = make_campaign(seed=args.seed, noise_std=noise)
    keep = tuple(t for t in campaign.tests if t.temperature_c != 15.0)
    import equinox as eqx

    train = eqx.tree_at(lambda c: c.tests, campaign, keep)
    fit = fit_campaign(train, order=2, block_rows=args.block_rows)
    res = refine(fit.model, train.select(role="fit"), train.ocv, smooth_soc=args.smooth,
                 smooth_temperature=args.smooth, max_steps=args.max_steps)
    print(f"== 15 degC held out: model grid {np.asarray(res.model.temperatures_c).tolist()} degC; "
          f"refinement {res.message} in {res.n_steps} steps")
    held = [t for t in campaign.tests if t.temperature_c == 15.0]
    from lpvjax.pipeline import rms_errors

    rows = []
    for t in held:
        b, a = rms_errors(fit.model, t, campaign.ocv), rms_errors(res.model, t, campaign.ocv)
        rows.append([b.file, b.role, f"{b.rms_mv:.3f}", f"{a.rms_mv:.3f}", f"{2e3 * noise:.2f}",
                     "yes" if a.rms_mv <= 2e3 * noise else "NO"])
    table(rows, ["held-out test", "role", "interpolated subspace RMS/mV", "refined RMS/mV", "target/mV", "met"])


def scipy_peer(args) -> None:
    import jax
    from jax.flatten_util import ravel_pytree
    from scipy.optimize import least_squares

    from lpvjax._response import make_batch, make_problem, problem_residuals, to_params

    campaign = make_campaign(seed=args.seed, noise_std=1e-3)
    fit = fit_campaign(campaign, order=2, block_rows=args.block_rows)
    tests = campaign.select(role="fit")
    # optimistix, through the public API
    res = refine(fit.model, tests, campaign.ocv, smooth_soc=args.smooth, smooth_temperature=args.smooth,
                 max_steps=args.max_steps)
    # scipy on the same residual function and Jacobian
    p0 = to_params(fit.model, len(tests))
    flat0, unravel = ravel_pytree(p0)
    _, prob = make_problem(p0, make_batch(tests, campaign.ocv, None, False, fit.model), campaign.ocv,
                           smooth_soc=args.smooth, smooth_temperature=args.smooth)
    fun = jax.jit(lambda v: problem_residuals(unravel(v), prob))
    jac = jax.jit(jax.jacfwd(lambda v: problem_residuals(unravel(v), prob)))
    t0 = time.perf_counter()
    sp = least_squares(lambda v: np.asarray(fun(v)), np.asarray(flat0), jac=lambda v: np.asarray(jac(v)),
                       method="trf", x_scale="jac", max_nfev=args.max_steps)
    t_sp = time.perf_counter() - t0
    print("== lpvjax refine (optimistix Levenberg-Marquardt, per-test normal equations) vs "
          "scipy.optimize.least_squares (trf, dense jitted Jacobian), same residuals, one run")
    table([
        ["lpvjax refine (optimistix LM)", f"{res.seconds:.1f}", str(res.n_steps), f"{res.cost_after:.6f}", res.message],
        ["scipy least_squares trf", f"{t_sp:.1f}", f"{sp.nfev} fev / {sp.njev} jev", f"{float(np.sum(sp.fun ** 2)):.6f}",
         sp.message[:50]],
    ], ["solver", "time/s (compile incl.)", "steps", "final cost", "status"])
    print(f"time ratio scipy / lpvjax: {t_sp / res.seconds:.2f}\n")


def speed(args) -> None:
    """7 temperatures x 2e4 samples (drive-cycle tests), ~300+ parameters: compile + run time, memory."""
    from lpvjax.data import make_test
    from lpvjax.synthetic import drive_cycle_profile, simulate_cell

    temps = (-5.0, 0.0, 5.0, 15.0, 25.0, 35.0, 45.0)
    params = a123_like_params(temps)
    tests = []
    for k, temp in enumerate(temps):
        t, i = drive_cycle_profile(params.capacity_ah, seed=100 + k, duration_s=20000 - 600, peak_c_rate=1.0,
                                   regen_c_rate=0.5)
        v, _ = simulate_cell(params, t, i, temperature_c=temp, initial_soc=0.9, noise_std=1e-3, seed=k)
        tests.append(make_test(t, i, v, temperature_c=temp, initial_soc=0.9, capacity_ah=params.capacity_ah,
                               coulombic_efficiency=params.coulombic_efficiency, source=f"drive_{temp:g}C"))
    campaign = make_campaign(seed=args.seed, noise_std=1e-3)
    fit = fit_campaign(campaign, order=2, block_rows=args.block_rows)
    rss0 = peak_rss_mb()
    res = refine(fit.model, tests, campaign.ocv, max_steps=args.max_steps)
    n_par = sum(np.size(x) for x in (res.model.log_tau, res.model.r_coef, res.model.r0_coef))
    print(f"== speed: {len(tests)} tests x {tests[0].n_samples} samples, {n_par} parameters")
    table([[res.message, str(res.n_steps), f"{res.seconds:.1f}", f"{peak_rss_mb():.0f}", f"{rss0:.0f}",
            ", ".join(f"{x:.3f}" for x in res.rms_after_mv)]],
          ["status", "steps", "compile+run/s", "peak RSS/MB", "RSS before/MB", "RMS after/mV (noise 1 mV)"])


def plett(args) -> None:
    if not (PLETT / "campaign.json").is_file():
        print(f"== real A123 data: skipped ({PLETT} absent)\n")
        return
    from lpvjax.campaign import load_campaign

    campaign = load_campaign(PLETT)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_campaign(campaign, max_order=args.plett_max_order, block_rows=args.block_rows)
    t_fit = time.perf_counter() - t0
    res = refine(fit.model, campaign.select(role="fit"), campaign.ocv, smooth_soc=args.smooth,
                 smooth_temperature=args.smooth, max_steps=args.plett_max_steps)
    sub = {s.temperature_c: s for s in validate_campaign(fit.model, campaign)}
    ref = {s.temperature_c: s for s in validate_campaign(res.model, campaign)}
    print(f"== real A123 (Plett) dynamic tests: order votes {fit.order_votes} -> order {fit.order}; "
          f"identification {t_fit:.1f} s; refinement {res.message}, {res.n_steps} steps, {res.seconds:.1f} s")
    rows = []
    for r in fit.isothermal:
        T = r.model.temperature_c
        try:
            taus = ", ".join(f"{x:.1f}" for x in equivalent_circuit(r.model, np.array([0.5])).tau_s)
        except Exception as e:  # noqa: BLE001
            taus = f"({e})"[:30]
        rows.append([f"{T:g}", taus, ", ".join(f"{x:.1f}" for x in np.exp(np.asarray(res.model.at_temperature(T)[0]))),
                     f"{sub[T].rms_mv_soc_5_95:.1f}", f"{ref[T].rms_mv_soc_5_95:.1f}", f"{PLETT_ESC_NO_HYST[int(T)]:.1f}",
                     f"{PLETT_ESC[int(T)]:.1f}", f"{sub[T].rms_mv:.1f}", f"{ref[T].rms_mv:.1f}"])
    table(rows, ["T/degC", "tau subspace/s", "tau refined/s", "sub 5-95%", "ref 5-95%", "ESC no-hyst 5-95%",
                 "ESC 5-95%", "sub whole", "ref whole"])
    print("RMS in mV. ESC columns: Plett's published model (NOTICE.md), with and without its hysteresis terms.\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sections", default="synthetic,holdout,scipy,speed,plett")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--block-rows", type=int, default=40)
    ap.add_argument("--smooth", type=float, default=1e-3, help="smoothness weight (SoC and temperature)")
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--plett-max-order", type=int, default=4)
    ap.add_argument("--plett-max-steps", type=int, default=40)
    a = ap.parse_args(argv)
    for name in a.sections.split(","):
        {"synthetic": synthetic, "holdout": holdout, "scipy": scipy_peer, "speed": speed,
         "plett": plett}[name.strip()](a)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
