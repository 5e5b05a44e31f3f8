"""Command line: ``lpvjax demo | fit | validate | plot``.

Exit codes scripts can rely on: 0 success, 1 a fit or computation failed,
2 bad input (a file, column, option or value that must be fixed).  Errors
print one message without a traceback unless ``--debug`` is given.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _knots(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--soc-knots {text!r}: give comma-separated SoC fractions, e.g. 0.1,0.2,0.5,0.9"
        ) from None


def _print_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(r[c])) for r in [header, *rows]) for c in range(len(header))]
    for r in [header, ["-" * w for w in widths], *rows]:
        print("  ".join(str(x).rjust(w) for x, w in zip(r, widths)))


# --------------------------------------------------------------------------
# fit / validate


def _print_fit(fit) -> None:
    from .isothermal import equivalent_circuit

    rows = []
    for r in fit.isothermal:
        m = r.model
        try:
            ec = equivalent_circuit(m, np.array([0.5]))
            taus = ", ".join(f"{t:.4g}" for t in ec.tau_s)
            r0 = f"{1e3 * ec.r0_ohm[1, 0]:.3f} / {1e3 * ec.r0_ohm[0, 0]:.3f}"
        except Exception as e:  # no RC reading: say why in the table
            taus, r0 = f"({m.form})", str(e)[:40]
        rows.append([f"{m.temperature_c:g}", str(m.order), taus, r0, ", ".join(f"{x:.2f}" for x in r.rms_mv)])
    _print_table(rows, ["T/degC", "order", "tau_k/s", "R0(50%) dis/chg mOhm", "fit RMS/mV"])


def cmd_fit(args) -> int:
    from .campaign import load_campaign
    from .pipeline import fit_campaign
    from .serialization import save_model

    campaign = load_campaign(args.campaign)
    t0 = time.perf_counter()
    fit = fit_campaign(
        campaign,
        order=args.order,
        max_order=args.max_order,
        soc_knots=args.soc_knots,
        block_rows=args.block_rows,
        method=args.method,
        period_s=args.period,
        order_rule=args.order_rule,
        progress=_say,
    )
    _print_fit(fit)
    model, kind, status = fit.model, "subspace", None
    if args.refine:
        model, kind, status = _refine_step(fit.model, campaign, args.max_steps)
    meta = {
        "kind": kind,
        "refinement_status": status,
        "cell": campaign.cell,
        "campaign": str(args.campaign),
        "order": fit.order,
        "order_votes": [list(v) for v in fit.order_votes],
        "singular_values": {f"{r.model.temperature_c:g}": np.asarray(r.model.singular_values).tolist() for r in fit.isothermal},
        "fit_rms_mv": {f"{r.model.temperature_c:g}": r.rms_mv.tolist() for r in fit.isothermal},
        "notes": [n for r in fit.isothermal for n in r.model.notes],
    }
    save_model(model, args.output, meta)
    _say(f"identified {len(fit.isothermal)} temperatures in {time.perf_counter() - t0:.1f} s; wrote {args.output}")
    if status is not None and status.startswith(("failed", "no-improvement")):
        _say(f"lpvjax fit: refinement {status}; {args.output} holds the unrefined subspace model")
        return EXIT_FAILED
    return EXIT_OK


def _refine_step(model, campaign, max_steps: int):
    """Joint refinement on the campaign's fit tests; prints RMS before/after per test.

    Returns ``(model, kind, status)``; on a failed solve the model is the
    starting one (``refine`` never loses it) and ``kind`` stays "subspace".
    """
    from .pipeline import campaign_ocv
    from .refine import refine

    tests = campaign.select(role="fit")
    _say(f"refining jointly on {len(tests)} fit tests (Levenberg-Marquardt, up to {max_steps} steps) ...")
    res = refine(model, tests, campaign_ocv(campaign), max_steps=max_steps, progress=_progress_line)
    _say("")
    _print_table(
        [[s.rsplit("/", 1)[-1], f"{b:.3f}", f"{a:.3f}"] for s, b, a in zip(res.sources, res.rms_before_mv, res.rms_after_mv)],
        ["test", "RMS before/mV", "RMS after/mV"],
    )
    _say(f"refinement: {res.status} after {res.n_steps} steps, cost {res.cost_before:.5g} -> {res.cost_after:.5g}, "
         f"{res.seconds:.1f} s")
    if res.status.startswith(("failed", "no-improvement")):
        return model, "subspace", res.status
    return res.model, "refined", res.status


def _progress_line(step: int, cost: float) -> None:
    if step == 0:  # nothing evaluated yet
        return
    end = "" if sys.stderr.isatty() else "\n"
    print(f"\r  step {step:3d}  cost {cost:.6g}", end=end, file=sys.stderr, flush=True)


def cmd_validate(args) -> int:
    from .campaign import load_campaign
    from .pipeline import validate_campaign
    from .serialization import load_model

    model, _ = load_model(args.model)
    campaign = load_campaign(args.campaign)
    scores = validate_campaign(model, campaign, extrapolate=args.extrapolate)
    if args.json:
        print(json.dumps({"tests": [s.as_dict() for s in scores]}, indent=1))
    else:
        _print_table(
            [[s.file, s.role, f"{s.temperature_c:g}", f"{s.rms_mv:.2f}", f"{s.rms_mv_soc_5_95:.2f}"] for s in scores],
            ["file", "role", "T/degC", "RMS/mV", "RMS 5-95% SoC/mV"],
        )
    return EXIT_OK


def cmd_plot(args) -> int:
    from . import plots
    from .campaign import load_campaign
    from .pipeline import validate_campaign
    from .serialization import load_model

    model, _ = load_model(args.model)
    campaign = load_campaign(args.campaign)
    temps = [t for t in campaign.temperatures if model.temperature_range[0] <= t <= model.temperature_range[1]]
    figures = {"time_constants": plots.time_constants(model), "rms": plots.rms_table_figure(validate_campaign(model, campaign))}
    if len(np.asarray(model.temperatures_c)) > 1:
        figures.update({"r0_surface_charge": plots.r0_surface(model, 0), "r0_surface_discharge": plots.r0_surface(model, 1)})
    for temp in temps:
        figures[f"r0_vs_soc_{temp:g}C"] = plots.r0_vs_soc(model, temp)
    for test in campaign.tests:
        if test.role in ("fit", "validate") and test.temperature_c in temps:
            figures[f"voltage_{Path(test.source).stem}"] = plots.voltage_fit(model, test, campaign.ocv)
    paths = plots.save_all(figures, args.output)
    print("\n".join(str(p) for p in paths))
    return EXIT_OK


# --------------------------------------------------------------------------
# demo


def cmd_demo(args) -> int:
    from .campaign import load_campaign
    from .pipeline import fit_campaign, validate_campaign
    from .serialization import save_model
    from .synthetic import write_campaign

    out = Path(args.output)
    stages: list[tuple[str, float]] = []
    t0 = time.perf_counter()
    folder = write_campaign(out / "campaign", seed=args.seed)
    campaign = load_campaign(folder)
    stages.append(("generate + load synthetic A123-like campaign", time.perf_counter() - t0))
    print(f"synthetic campaign (known truth, 1 mV noise): {len(campaign.tests)} tests at "
          f"{', '.join(f'{t:g}' for t in campaign.temperatures)} degC -> {folder}")

    t0 = time.perf_counter()
    fit = fit_campaign(campaign, order=args.order, progress=_say)
    stages.append(("subspace identification, all temperatures", time.perf_counter() - t0))
    print("\norder chosen per temperature (singular values above the noise floor): "
          + ", ".join(f"{t:g}: {o}" for t, o in fit.order_votes) + f" -> common order {fit.order}")
    _print_fit(fit)
    save_model(fit.model, out / "model_subspace.json", {"kind": "subspace"})

    t0 = time.perf_counter()
    refined, _, _ = _refine_step(fit.model, campaign, args.max_steps)
    stages.append(("joint refinement over all temperatures", time.perf_counter() - t0))
    save_model(refined, out / "model_refined.json", {"kind": "refined"})

    t0 = time.perf_counter()
    before, after = validate_campaign(fit.model, campaign), validate_campaign(refined, campaign)
    stages.append(("validation simulation (both models)", time.perf_counter() - t0))
    print("\nopen-loop RMS voltage error in mV (Hu & Yurkovich Table 1 layout; noise level 1 mV):")
    rows = []
    for temp in campaign.temperatures:
        cell = []
        for role in ("fit", "validate"):
            for scores in (before, after):
                v = [x.rms_mv for x in scores if x.temperature_c == temp and x.role == role]
                cell.append(f"{v[0]:.3f}" if v else "-")
        rows.append([f"{temp:g}", *cell])
    _print_table(rows, ["T/degC", "fit: subspace", "fit: refined", "validation: subspace", "validation: refined"])

    t0 = time.perf_counter()
    from . import plots

    ocv = campaign.ocv
    show = next((t for t in campaign.select(role="validate", temperature_c=25.0)), campaign.tests[-1])
    figures = {
        "singular_values": plots.singular_values(fit),
        "voltage_fit_refined": plots.voltage_fit(refined, show, ocv),
        "r0_vs_soc_25C": plots.r0_vs_soc(refined, 25.0),
        "r0_surface_discharge": plots.r0_surface(refined, 1),
        "r0_surface_charge": plots.r0_surface(refined, 0),
        "time_constants": plots.time_constants(refined),
        "rms": plots.rms_table_figure(before, after),
    }
    paths = plots.save_all(figures, out / "figures")
    stages.append(("figures", time.perf_counter() - t0))
    print(f"\n{len(paths)} figures in {out / 'figures'}/: {', '.join(p.name for p in paths)}")
    print("\nnot yet in this version: discrepancy diagnosis and repair.")
    print("\nstage timings:")
    for name, sec in stages:
        print(f"  {name:<48s} {sec:6.2f} s")
    print(f"  {'total':<48s} {sum(s for _, s in stages):6.2f} s")
    print(f"outputs in {out}/")
    return EXIT_OK


# --------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lpvjax", description="LPV battery models from cycler data.")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser(
        "demo", help="run the method end to end on the built-in synthetic campaign",
        description="Generate the built-in synthetic A123-like campaign, identify every temperature, "
        "refine jointly, and validate both models.",
        epilog="example: lpvjax demo -o lpvjax-demo",
    )
    d.add_argument("-o", "--output", default="lpvjax-demo", help="folder for the campaign, models and figures")
    d.add_argument("--seed", type=int, default=0, help="seed of the synthetic campaign")
    d.add_argument("--order", type=int, default=None, help="fix the model order (default: from singular values)")
    d.add_argument("--max-steps", type=int, default=100, help="Levenberg-Marquardt step budget of the refinement")
    d.set_defaults(func=cmd_demo)

    f = sub.add_parser(
        "fit", help="identify every temperature of a campaign", description="Subspace identification of "
        "every temperature of a campaign (datasets with role 'fit'), interpolated over temperature.",
        epilog="example: lpvjax fit data/my_cell --max-order 4 --soc-knots 0.1,0.3,0.5,0.7,0.9 -o model.json",
    )
    f.add_argument("campaign", help="campaign folder (with campaign.json)")
    g = f.add_mutually_exclusive_group()
    g.add_argument("--order", type=int, help="model order (number of RC branches)")
    g.add_argument("--max-order", type=int, default=6, help="largest order the singular-value gap may choose")
    f.add_argument("--soc-knots", type=_knots, default=None, help="comma-separated SoC knots (default: every 10%%)")
    f.add_argument("--order-rule", choices=("noise-floor", "gap", "threshold"), default="noise-floor",
                   help="how --max-order picks the order from the singular values (default noise-floor)")
    f.add_argument("--period", type=float, default=1.0, help="identification sampling period in s (default 1)")
    f.add_argument("--block-rows", type=int, default=40, help="subspace block rows i (default 40)")
    f.add_argument("--method", choices=("n4sid", "moesp"), default="n4sid")
    f.add_argument("--refine", action="store_true", help="refine all temperatures jointly after identification")
    f.add_argument("--max-steps", type=int, default=100, help="Levenberg-Marquardt step budget for --refine")
    f.add_argument("-o", "--output", required=True, help="model file to write (JSON)")
    f.set_defaults(func=cmd_fit)

    v = sub.add_parser(
        "validate", help="RMS error of a model on every test of a campaign",
        description="Simulate every fit/validate test of a campaign from its initial SoC and a zero state.",
        epilog="example: lpvjax validate model.json data/my_cell --json",
    )
    v.add_argument("model", help="model file written by lpvjax fit")
    v.add_argument("campaign", help="campaign folder")
    v.add_argument("--json", action="store_true", help="print JSON instead of a table")
    v.add_argument("--extrapolate", action="store_true", help="allow temperatures outside the model's range")
    v.set_defaults(func=cmd_validate)

    pl = sub.add_parser(
        "plot", help="figures of a model on a campaign",
        description="Write PNG figures: time constants and R0 surfaces of the model, R0 vs SoC per "
        "temperature, measured vs simulated voltage of every fit/validate test, RMS per test.",
        epilog="example: lpvjax plot model.json data/my_cell -o figures/",
    )
    pl.add_argument("model", help="model file written by lpvjax fit")
    pl.add_argument("campaign", help="campaign folder")
    pl.add_argument("-o", "--output", default="figures", help="folder for the PNG files (default: figures)")
    pl.set_defaults(func=cmd_plot)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .errors import LpvjaxError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            if not args.debug:  # one line per warning, without the source line
                warnings.showwarning = lambda msg, cat, *a, **k: _say(f"lpvjax: warning: {msg}")
            return int(args.func(args))
    except (LpvjaxError, FileNotFoundError) as e:
        if args.debug:
            traceback.print_exc()
        _say(f"lpvjax {args.command}: error: {e}")
        return EXIT_BAD_INPUT
    except Exception as e:  # noqa: BLE001 - report, exit 1; --debug shows the traceback
        if args.debug:
            traceback.print_exc()
        _say(f"lpvjax {args.command}: failed: {type(e).__name__}: {e} (rerun with --debug for the traceback)")
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
