"""Command line: ``lpvjax demo | fit | validate | simulate | diagnose | plot``.

Exit codes scripts can rely on: 0 success, 1 a fit or computation failed,
2 bad input (a file, column, option or value that must be fixed), 130
interrupted (Ctrl-C).  Errors print one message without a traceback unless
``--debug`` is given.  Output paths (``-o``, ``--figures``) are checked before
any work starts, and every file is written atomically (a temporary file
renamed over the target), so a failed or interrupted run never leaves a
half-written file.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
import traceback
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .campaign import PROFILE_COLUMNS as PROFILE_COLUMNS
from .errors import EXIT_BAD_INPUT as EXIT_BAD_INPUT
from .errors import EXIT_FAILED as EXIT_FAILED
from .errors import EXIT_INTERRUPTED as EXIT_INTERRUPTED
from .errors import EXIT_OK as EXIT_OK
from ._effect_names import FIT_EFFECTS
from ._io import clip
from .errors import DataError, FitError, LpvjaxError, exit_code


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _knots(text: str) -> list[float]:
    """``--soc-knots`` as strictly increasing SoC fractions inside (0, 1); anything else is a usage error."""
    usage = "give comma-separated SoC fractions inside (0, 1), increasing, e.g. 0.1,0.2,0.5,0.9"
    parts = [x.strip() for x in text.split(",") if x.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"{text!r} holds no knot; {usage}")
    try:
        knots = [float(x) for x in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of numbers; {usage}") from None
    if not all(np.isfinite(knots)):
        raise argparse.ArgumentTypeError(f"{text!r} holds a value that is not finite; {usage}")
    if any(k <= 0 or k >= 1 for k in knots):
        pct = all(1 < k < 100 for k in knots)
        hint = f" ({text} looks like percentages: write {','.join(f'{k / 100:g}' for k in knots)})" if pct else ""
        raise argparse.ArgumentTypeError(f"{text!r}: every knot must lie strictly inside (0, 1){hint}; {usage}")
    if any(b <= a for a, b in zip(knots, knots[1:])):
        raise argparse.ArgumentTypeError(f"{text!r} is not strictly increasing; {usage}")
    return knots


def _at_least(low: int):
    """argparse type: an integer >= ``low``."""
    def parse(text: str) -> int:
        try:
            val = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if val < low:
            raise argparse.ArgumentTypeError(f"{val} must be at least {low}")
        return val
    parse.__name__ = "integer"
    return parse


def _positive_float(text: str) -> float:
    try:
        val = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (np.isfinite(val) and val > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number")
    return val


# --------------------------------------------------------------------------
# output paths: checked before any work


def _writable_folder(folder: Path, option: str, what: str) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise _bad_input(f"{option} {what}: folder {folder} is not writable; choose another place.")


def _bad_input(msg: str) -> DataError:
    return DataError(msg)


def check_output_file(path: str | os.PathLike, option: str = "-o") -> Path:
    """An output *file* path: its folder must exist and be writable, and it must not be a folder."""
    path = Path(path)
    if path.is_dir():
        raise _bad_input(f"{option} {path}: is a folder; give a file name (e.g. {path / 'model.json'}).")
    parent = path.parent
    if not parent.exists():
        raise _bad_input(f"{option} {path}: folder {parent} does not exist; create it first (mkdir -p {parent}).")
    if not parent.is_dir():
        raise _bad_input(f"{option} {path}: {parent} is not a folder.")
    _writable_folder(parent, option, str(path))
    if path.exists() and not os.access(path, os.W_OK):
        raise _bad_input(f"{option} {path}: the file is read-only; choose another name or make it writable.")
    return path


def check_output_folder(path: str | os.PathLike, option: str = "-o") -> Path:
    """An output *folder* path: an existing writable folder, or creatable (its nearest existing parent
    is a writable folder); an existing file is refused."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise _bad_input(f"{option} {path}: is an existing file, but a folder is expected; give a folder name.")
        _writable_folder(path, option, str(path))
        return path
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise _bad_input(f"{option} {path}: {parent} is a file, so the folder cannot be created there.")
    _writable_folder(parent, option, str(path))
    return path


def _print_table(rows: list[list[str]], header: list[str], file=None) -> None:
    widths = [max(len(str(r[c])) for r in [header, *rows]) for c in range(len(header))]
    for r in [header, ["-" * w for w in widths], *rows]:
        print("  ".join(str(x).rjust(w) for x, w in zip(r, widths)), file=file)


def _format_rms_rows(rows, digits: int = 3) -> list[list[str]]:
    """:func:`lpvjax.pipeline.rms_table` rows as text ("-" where a model has no test)."""
    return [[f"{r[0]:g}", *("-" if v is None else f"{v:.{digits}f}" for v in r[1:])] for r in rows]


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
        except Exception as e:  # noqa: BLE001 - no RC reading: say why in the table
            taus, r0 = f"({m.form})", str(e)[:40]
        rows.append([f"{m.temperature_c:g}", str(m.order), taus, r0, ", ".join(f"{x:.2f}" for x in r.rms_mv)])
    _print_table(rows, ["T/degC", "order", "tau_k/s", "R0(50%) dis/chg mOhm", "fit RMS/mV"])


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with a message saying what was kept (printed as one line; exit code 130)."""


def _fit_context(campaign, temperature: float | None, e: Exception) -> str:
    """An identification error with the temperature and the files it concerns, unless it names them."""
    msg = str(e)
    if temperature is None:
        return msg
    files = [Path(t.source).name for t in campaign.select(role="fit", temperature_c=temperature)]
    if any(f in msg for f in files):
        return msg
    return f"at {temperature:g} degC ({', '.join(files)}): {msg}"


def cmd_fit(args) -> int:
    from .campaign import load_campaign
    from .pipeline import c_rate_reach, fit_campaign
    from .serialization import save_model

    out = check_output_file(args.output)
    campaign = load_campaign(args.campaign, allow_outside=args.allow_outside, progress=_say)
    t0 = time.perf_counter()
    current: list[float | None] = [None]

    def progress(msg: str) -> None:
        m = re.match(r"identifying (\S+) degC", msg)
        if m:
            try:
                current[0] = float(m.group(1))
            except ValueError:
                current[0] = None
        _say(msg)

    try:
        fit = fit_campaign(
            campaign,
            order=args.order,
            max_order=args.max_order,
            soc_knots=args.soc_knots,
            block_rows=args.block_rows,
            method=args.method,
            period_s=args.period,
            order_rule=args.order_rule,
            progress=progress,
            stabilise=args.stabilise,
            kinetics=not args.linear_current,
            knot_search=not args.fixed_knots,
        )
    except LpvjaxError as e:
        msg = _fit_context(campaign, current[0], e)
        try:
            err = type(e)(msg)
        except Exception:  # noqa: BLE001 - a subclass with another signature: keep its kind (exit code)
            err = FitError(msg) if isinstance(e, FitError) else DataError(msg)
        raise err from e
    _print_fit(fit)

    def metadata(kind: str, status: str | None) -> dict:
        return {
            "kind": kind,
            "refinement_status": status,
            "cell": campaign.cell,
            "capacity_ah": campaign.capacity_ah,
            "campaign": str(args.campaign),
            "order": fit.order,
            "order_votes": [list(v) for v in fit.order_votes],
            "singular_values": {f"{r.model.temperature_c:g}": np.asarray(r.model.singular_values).tolist()
                                for r in fit.isothermal},
            "fit_rms_mv": {f"{r.model.temperature_c:g}": r.rms_mv.tolist() for r in fit.isothermal},
            "notes": [n for r in fit.isothermal for n in r.model.notes],
            "kinetics": fit.kinetics,
            "borrowed_time_constants": list(fit.borrowed),
            "knot_search": list(fit.knot_search),
            "fit_c_rate_max": c_rate_reach(campaign.select(role="fit")),
        }

    model, kind, status, message = fit.model, "subspace", None, None
    if args.refine:
        # the subspace model is kept on disk first: an interrupted or crashed refinement does not lose it
        save_model(fit.model, out, metadata("subspace", "not finished: refinement was running or interrupted"))
        _say(f"wrote the subspace model to {out}; it is replaced by the refined one when refinement ends")
        try:
            model, kind, status, message = _refine_step(fit.model, campaign, args.max_steps)
        except KeyboardInterrupt:
            save_model(fit.model, out, metadata("subspace", "interrupted"))
            raise Interrupted(f"interrupted during refinement; {out} holds the unrefined subspace model") from None
        if args.effects and status.improved:
            # the refined model is kept on disk first: an interrupted effect search does not lose it
            save_model(model, out, metadata(kind, f"{message}; the effect search was running or interrupted"))
            try:
                from .pipeline import campaign_ocv

                model = _add_effects(model, campaign.select(role="fit"), campaign_ocv(campaign), args.effects)
            except KeyboardInterrupt:
                save_model(model, out, metadata(kind, f"{message}; the effect search was interrupted"))
                raise Interrupted(f"interrupted during the effect search; {out} holds the refined model "
                                  "without the effects") from None
            except LpvjaxError as e:  # e.g. an effect these tests cannot identify: the refined model stands
                _say(f"lpvjax fit: the effect search stopped: {e} The refined model is kept without the effects.")
                message = f"{message}; the effect search stopped: {clip(str(e), 200)}"
    meta = metadata(kind, message)
    added = [n for n in getattr(model, "effect_names", ()) if n not in getattr(fit.model, "effect_names", ())]
    if added:
        meta["effects_added"] = added
    save_model(model, out, meta)
    _say(f"identified {len(fit.isothermal)} temperatures in {time.perf_counter() - t0:.1f} s; wrote {out}")
    if status is not None and not status.improved:
        _say(f"lpvjax fit: refinement {message}; {out} holds the unrefined subspace model")
        return EXIT_FAILED
    return EXIT_OK


def _refine_step(model, campaign, max_steps: int):
    """Joint refinement on the campaign's fit tests; prints RMS before/after per test.

    Returns ``(model, kind, status, message)`` (a :class:`~lpvjax.refine.Status` and its text); on
    a failed solve the model is the starting one (``refine`` never loses it) and ``kind`` stays
    "subspace".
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
    _say(f"refinement: {res.message} after {res.n_steps} steps, cost {res.cost_before:.5g} -> {res.cost_after:.5g}, "
         f"{res.seconds:.1f} s")
    if res.at_tau_cap:
        _say(f"note: {res.at_tau_cap} of the refined time constants ended at the cap of {res.tau_cap_s:.4g} s")
    if not res.status.improved:
        return model, "subspace", res.status, res.message
    return res.model, "refined", res.status, res.message


def _add_effects(model, tests, ocv, effects: Sequence[str]):
    """``model`` with each of ``effects`` that the discrepancy workflow finds significant on the fit
    ``tests`` (:func:`lpvjax.diagnose.find_effects`, judged on those tests: the held-out tests stay
    held out), each refitted jointly with the model; prints what was added and why not."""
    if not effects:
        return model
    from .diagnose import find_effects

    _say(f"trying {', '.join(effects)} on the fit tests (kept only where significant) ...")
    wf = find_effects(model, tests, ocv, max_rounds=len(effects), candidates=list(effects))
    for r in wf.repairs:
        _say(r.format())
    for d in wf.diagnoses:
        for c in d.candidates:
            if c.name in effects and not c.significant and c.name not in [r.effect for r in wf.repairs]:
                why = c.implausible or c.skipped or (
                    f"after its joint refit the fit RMS falls by {c.refit_score:+.1%}, the information criterion "
                    f"gains {c.refit_bic_gain:.1f} and the ablation {c.ablation_gain:+.1%}: not significant "
                    "(lpvjax.diagnose's criteria)")
                _say(f"not added {c.name}: {why}")
    return wf.model


def _progress_line(step: int, cost: float) -> None:
    if step == 0:  # nothing evaluated yet
        return
    end = "" if sys.stderr.isatty() else "\n"
    print(f"\r  step {step:3d}  cost {cost:.6g}", end=end, file=sys.stderr, flush=True)


def _warn_capacity(meta: dict, campaign, model_path) -> None:
    """Warn when the model file records another capacity than the campaign's (it may be another cell)."""
    cap = meta.get("capacity_ah")
    if isinstance(cap, (int, float)) and not isinstance(cap, bool) and campaign.capacity_ah > 0:
        if abs(float(cap) - campaign.capacity_ah) > 0.05 * campaign.capacity_ah:
            from .errors import DataWarning

            warnings.warn(
                f"{model_path} was fitted with capacity {float(cap):g} Ah, but {campaign.path}/campaign.json says "
                f"{campaign.capacity_ah:g} Ah; is it the same cell? (Refit the model for this campaign if not.)",
                DataWarning,
                stacklevel=2,
            )


def _fit_reach(meta: dict, model_path) -> dict | None:
    """The model file's ``fit_c_rate_max`` (:func:`lpvjax.pipeline.c_rate_reach` of its fit tests), or
    None when it has none or it is malformed (then the campaign's own fit tests stand in, and a
    malformed record is a warning)."""
    reach = meta.get("fit_c_rate_max")
    if reach is None:
        return None

    def rate(v) -> bool:
        return not isinstance(v, bool) and isinstance(v, (int, float)) and 0.0 <= float(v) < math.inf

    if (isinstance(reach, dict) and reach and all(isinstance(temp, str) and isinstance(d, dict)
                                                  and all(rate(d.get(k)) for k in ("charge", "discharge"))
                                                  for temp, d in reach.items())):
        return reach
    from .errors import DataWarning

    warnings.warn(f"{model_path}: metadata 'fit_c_rate_max' is not a table of C-rates >= 0 per temperature "
                  "({\"25\": {\"charge\": ..., \"discharge\": ...}}); the campaign's fit tests stand in for the "
                  "C-rates the model was fitted on. Refit the model to record them.", DataWarning, stacklevel=2)
    return None


#: Why a score can be null in ``validate --json``.
_SCORE_REASONS = {
    "rms_mv": "the simulated voltage is not finite (NaN or inf)",
    "rms_mv_soc_5_95": "no sample of the test has SoC in 5..95 %, or the simulated voltage is not finite",
}


def _fraction(text: str) -> float:
    """argparse type: the fitted share of each test for --time-split, in [0.05, 0.95]."""
    try:
        x = float(text)
    except ValueError:
        x = float("nan")
    if not 0.05 <= x <= 0.95:
        raise argparse.ArgumentTypeError(f"{text[:20]!r}: give the fitted share of each test, in [0.05, 0.95] (e.g. 0.6)")
    return x


def _cmd_holdout(args) -> int:
    """``validate --time-split F`` / ``--leave-one-temperature-out``: fit here, score held-out data."""
    from .campaign import load_campaign
    from .holdout import leave_one_temperature_out, time_split
    from .serialization import json_safe

    if args.campaign is not None:
        raise DataError(
            f"lpvjax validate: with --time-split or --leave-one-temperature-out give only the campaign folder (the "
            f"model is fitted on the kept data here), not {args.model!r} and {args.campaign!r}."
        )
    if args.extrapolate:
        raise DataError("lpvjax validate: held-out scoring always simulates the held-out data as they come "
                          "(extrapolation is flagged per test); drop --extrapolate.")
    campaign = load_campaign(args.model, allow_outside=args.allow_outside, progress=_say)
    if args.leave_one_temperature_out:
        what = "leave one temperature out"
        rows = leave_one_temperature_out(campaign, progress=_say)
    else:
        what = f"time split {args.time_split:g}"
        if args.add_effect:
            what += f", {' + '.join(args.add_effect)} added on the fitted parts"
        rows, _ = time_split(campaign, args.time_split, refine_steps=args.refine_steps, add_effects=args.add_effect,
                             progress=_say)
    if args.json:
        doc = json_safe({"holdout": what, "tests": [r.as_dict() for r in rows]}, _HOLDOUT_REASONS)
        print(json.dumps(doc, indent=1, allow_nan=False))
    else:
        def mv(x: float) -> str:
            return f"{x:.2f}" if np.isfinite(x) else "-"

        _say(f"{what}: " + ("each interior temperature's tests scored by a model fitted without that temperature"
                            if args.leave_one_temperature_out else
                            f"fitted on the first {args.time_split:.0%} of each fit test, scored on the rest"))
        _print_table(
            [[r.file, f"{r.temperature_c:g}", mv(r.fit_rms_mv), mv(r.heldout_rms_mv), mv(r.heldout_rms_mv_soc_5_95),
              "yes" if r.extrapolated_soc else "no"] for r in rows],
            ["file", "T/degC", "fit RMS/mV", "held-out RMS/mV", "held-out 5-95% SoC/mV", "SoC outside fit"],
        )
    bad = [r.file for r in rows if not np.isfinite(r.heldout_rms_mv)]
    if bad:
        _say(f"lpvjax validate: failed: the held-out simulation of {', '.join(bad)} is not finite.")
        return EXIT_FAILED
    return EXIT_OK


#: Why a held-out score can be null in ``validate --time-split --json``.
_HOLDOUT_REASONS = {
    "fit_rms_mv": "no fitted part (leave-one-temperature-out), or the simulated voltage is not finite",
    "heldout_rms_mv": "the simulated voltage is not finite",
    "heldout_rms_mv_soc_5_95": "no held-out sample has SoC in 5..95 %, or the simulated voltage is not finite",
}


def cmd_validate(args) -> int:
    from .campaign import load_campaign
    from .pipeline import validate_campaign
    from .serialization import json_safe, load_model

    if (args.refine_steps or args.add_effect) and args.time_split is None:
        raise DataError("lpvjax validate: --refine-steps and --add-effect apply only with --time-split (the parts a "
                        "model is refined on); drop them or add --time-split F.")
    if args.add_effect:
        from .effects import effect_class

        for name in args.add_effect:  # an unknown name is a bad-input error before the campaign is read
            try:
                effect_class(name)
            except LpvjaxError as e:
                raise DataError(f"lpvjax validate: --add-effect: {e}") from None
        if len(set(args.add_effect)) < len(args.add_effect):
            raise DataError("lpvjax validate: --add-effect names an effect more than once; give each effect once.")
    if args.time_split is not None or args.leave_one_temperature_out:
        return _cmd_holdout(args)
    if args.campaign is None:
        raise DataError("lpvjax validate: give a model file and a campaign folder (or only a campaign folder "
                          "with --time-split F or --leave-one-temperature-out).")
    model, meta = load_model(args.model)
    campaign = load_campaign(args.campaign, allow_outside=args.allow_outside, progress=_say)
    _warn_capacity(meta, campaign, args.model)
    _say(f"simulating {sum(t.role in ('fit', 'validate') for t in campaign.tests)} fit/validate tests ...")
    scores = validate_campaign(model, campaign, extrapolate=args.extrapolate, fit_reach=_fit_reach(meta, args.model))
    if args.json:
        doc = json_safe({"tests": [s.as_dict() for s in scores]}, _SCORE_REASONS)
        print(json.dumps(doc, indent=1, allow_nan=False))
    else:
        def mv(x: float) -> str:
            return f"{x:.2f}" if np.isfinite(x) else "-"

        _print_table(
            [[s.file, s.role, f"{s.temperature_c:g}", mv(s.rms_mv), mv(s.rms_mv_soc_5_95)] for s in scores],
            ["file", "role", "T/degC", "RMS/mV", "RMS 5-95% SoC/mV"],
        )
    bad = [s.file for s in scores if not np.isfinite(s.rms_mv)]
    if bad:
        _say(f"lpvjax validate: failed: the simulated voltage of {', '.join(bad)} is not finite; the model does "
             "not describe these tests (refit it, or check the model file).")
        return EXIT_FAILED
    return EXIT_OK


def cmd_plot(args) -> int:
    from . import plots
    from .campaign import load_campaign
    from .pipeline import validate_campaign
    from .serialization import load_model

    check_output_folder(args.output)
    model, meta = load_model(args.model)
    campaign = load_campaign(args.campaign, allow_outside=args.allow_outside, progress=_say)
    _warn_capacity(meta, campaign, args.model)
    temps = [t for t in campaign.temperatures if model.temperature_range[0] <= t <= model.temperature_range[1]]
    _say(f"drawing figures for {len(temps)} temperatures into {args.output}/ ...")
    scores = validate_campaign(model, campaign, fit_reach=_fit_reach(meta, args.model))
    figures = {"time_constants": plots.time_constants(model), "rms": plots.rms_table_figure(scores)}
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
# simulate



def _test_name(test) -> str:
    return Path(test.source).name


def _pick_tests(campaign, name: str | None):
    """The campaign tests to simulate: the one named ``name`` (file or stem), or every fit/validate test."""
    if name is None:
        tests = [t for t in campaign.tests if t.role in ("fit", "validate")]
        if not tests:
            raise DataError(f"{campaign.path}: has no test with role 'fit' or 'validate'; name one with --test.")
        return tests
    hits = [t for t in campaign.tests if name in (_test_name(t), Path(_test_name(t)).stem)]
    if not hits:
        names = ", ".join(_test_name(t) for t in campaign.tests)
        raise DataError(f"{campaign.path}: no test named {name!r}; the campaign has: {names}.")
    return hits[:1]


def _read_profile(args):
    """A current-profile CSV as a :class:`~lpvjax.data.Test`, the OCV table, and whether it has measured voltage."""
    from .campaign import load_campaign, read_ocv_csv, read_profile_csv
    path = Path(args.source)
    if args.ocv is None:
        raise DataError(f"{path}: a profile CSV needs an OCV table: give --ocv ocv.csv (or a campaign folder).")
    ocv_path = Path(args.ocv)
    capacity, eta = args.capacity, args.coulombic_efficiency
    if ocv_path.is_dir() or ocv_path.suffix == ".json":  # a campaign: its OCV table, capacity and efficiency
        camp = load_campaign(ocv_path, allow_outside=args.allow_outside, progress=_say)
        if camp.ocv is None:
            raise DataError(f"{ocv_path}: campaign has no OCV table ('ocv' in campaign.json); give --ocv ocv.csv.")
        ocv = camp.ocv
        capacity = camp.capacity_ah if capacity is None else capacity
        eta = camp.coulombic_efficiency if eta is None else eta
    else:
        ocv = read_ocv_csv(ocv_path)
    missing = [what for what, val in (
        ("--initial-soc (the SoC at its first sample, 0..1)", args.initial_soc),
        ("--capacity (Ah; or --ocv CAMPAIGN to take the campaign's)", capacity)) if val is None]
    if missing:
        raise DataError(f"{path}: a profile CSV needs {' and '.join(missing)}.")
    if args.temperature is None and not args.use_measured_temperature:
        raise DataError(f"{path}: give --temperature (degC) for the profile, or --use-measured-temperature "
                        "with a 'temperature_c' column in the CSV.")
    test, has_v = read_profile_csv(path, temperature_c=args.temperature, initial_soc=args.initial_soc,
                                   capacity_ah=capacity, coulombic_efficiency=1.0 if eta is None else eta)
    return test, ocv, has_v


def cmd_simulate(args) -> int:
    from .campaign import load_campaign, write_simulation_csv
    from .pipeline import campaign_ocv
    from .serialization import load_model
    from .simulate import simulate
    from .trim import knee, trim

    model, meta = load_model(args.model)
    src = Path(args.source)
    is_campaign = src.is_dir() or src.suffix == ".json"
    if not is_campaign and not src.is_file():
        raise DataError(f"{src}: not found; give a campaign folder (with campaign.json) or a profile CSV.")
    if is_campaign:
        given = [o for o, v in (("--temperature", args.temperature), ("--initial-soc", args.initial_soc),
                                ("--capacity", args.capacity), ("--ocv", args.ocv),
                                ("--coulombic-efficiency", args.coulombic_efficiency)) if v is not None]
        if given:
            raise DataError(f"{', '.join(given)}: only for a profile CSV; a campaign's tests carry their own.")
        campaign = load_campaign(src, allow_outside=args.allow_outside, progress=_say)
        _warn_capacity(meta, campaign, args.model)
        ocv = campaign_ocv(campaign)
        runs = []
        for t in _pick_tests(campaign, args.test):
            at = None if args.no_trim else knee(t, ocv)
            if at is not None:
                _say(at.describe() + " (as in fit and validate; --no-trim simulates the whole test)")
            runs.append((trim(t, at), True))
    else:
        if args.test is not None:
            raise DataError(f"--test: only for a campaign folder; {src} is a single profile.")
        test, ocv, has_v = _read_profile(args)
        runs = [(test, has_v)]
    out = Path(args.output) if args.output else None
    if out is None and not any(m for _, m in runs):
        raise DataError(f"{src}: has no measured voltage_v to compare with, so give -o out.csv for the simulation.")
    if out is not None and len(runs) > 1 and out.suffix == ".csv":
        raise DataError(f"-o {out}: {len(runs)} tests give one CSV each; name a folder, or pick one with --test.")
    if out is not None:
        (check_output_folder if len(runs) > 1 or out.is_dir() else check_output_file)(out)
    targets = [None] * len(runs) if out is None else [
        out / _test_name(t) if len(runs) > 1 or out.is_dir() else out for t, _ in runs]
    for (test, _), path in zip(runs, targets):
        if path is not None and path.resolve() == Path(test.source).resolve():
            raise DataError(f"-o {out}: would overwrite the input {test.source}; write elsewhere.")
    rows = []
    for (test, measured), path in zip(runs, targets):
        _say(f"simulating {_test_name(test)} ({test.n_samples} samples, {test.temperature_c:g} degC) ...")
        sim = simulate(model, test, ocv, use_measured_temperature=args.use_measured_temperature,
                       extrapolate=args.extrapolate)
        nonfinite = np.flatnonzero(~np.isfinite(np.asarray(sim.voltage_v)))
        if nonfinite.size:
            _say(f"lpvjax simulate: failed: the simulated voltage of {_test_name(test)} is not finite from sample "
                 f"{int(nonfinite[0])} on ({nonfinite.size} samples); nothing written for it. Check the model file.")
            return EXIT_FAILED
        if path is not None:
            write_simulation_csv(path, test, sim, measured=measured,
                                 measured_temperature=args.use_measured_temperature)
            _say(f"wrote {path}")
        if measured:
            err = np.asarray(sim.voltage_v) - test.voltage_v
            mid = (sim.soc >= 0.05) & (sim.soc <= 0.95)
            rms_mid = f"{1e3 * np.sqrt(np.mean(err[mid] ** 2)):.2f}" if mid.any() else "-"
            rows.append([_test_name(test), f"{test.temperature_c:g}", f"{1e3 * np.sqrt(np.mean(err ** 2)):.2f}",
                         rms_mid, f"{1e3 * np.max(np.abs(err)):.2f}"])
    if rows:
        _print_table(rows, ["file", "T/degC", "RMS/mV", "RMS 5-95% SoC/mV", "max |error|/mV"])
    return EXIT_OK


# --------------------------------------------------------------------------
# diagnose


def _check_model_matches(meta: dict, campaign, model_path) -> None:
    """The model file's cell and capacity (written by lpvjax fit) against the campaign's."""
    cell = meta.get("cell")
    if cell is not None and campaign.cell is not None and str(cell) != str(campaign.cell):
        raise DataError(
            f"{model_path} was fitted to cell {cell!r}, but {campaign.path} is cell {campaign.cell!r}; diagnose a "
            "model with the campaign of its own cell (or fit one to this campaign with lpvjax fit)."
        )
    cap = meta.get("capacity_ah")
    if cap is not None and abs(float(cap) - campaign.capacity_ah) > 0.05 * campaign.capacity_ah:
        raise DataError(
            f"{model_path} was fitted with capacity {float(cap):g} Ah, but {campaign.path} says "
            f"{campaign.capacity_ah:g} Ah; these are different cells or the capacity changed (refit the model)."
        )


def cmd_diagnose(args) -> int:
    from .campaign import load_campaign
    from .diagnose import diagnose, find_effects
    from .pipeline import campaign_ocv
    from .serialization import json_safe, load_model, save_model

    if args.output and not args.repair:
        raise DataError("-o/--output writes the repaired model; add --repair (or drop -o).")
    if args.output:
        check_output_file(args.output)
    if args.figures:
        check_output_folder(args.figures, "--figures")
    model, meta = load_model(args.model)
    campaign = load_campaign(args.campaign, allow_outside=args.allow_outside, progress=_say)
    _check_model_matches(meta, campaign, args.model)
    if meta.get("kind") == "refined":
        _say(f"note: {args.model} is a refined model (lpvjax fit --refine). Its slowest branch may have "
             "absorbed part of a missing effect (an entropic offset, hysteresis' switching) on the fit tests; "
             "if nothing is named, diagnose the subspace model (lpvjax fit without --refine).")
    ocv = campaign_ocv(campaign)
    tests = [t for t in campaign.tests if t.role in ("fit", "validate")]
    candidates = args.candidates
    figures = {}
    if args.repair:
        wf = find_effects(model, tests, ocv, max_rounds=args.rounds, candidates=candidates, progress=_say,
                          max_steps=args.max_steps)
        effects = wf.effects
        report = wf.format()
        diagnoses = wf.diagnoses
        if args.output:
            save_model(wf.model, args.output, {**meta, "kind": "repaired", "effects_added": [e["name"] for e in effects],
                                               "repaired_from": str(args.model)})
            _say(f"wrote {args.output}")
        for k, r in enumerate(wf.repairs):
            figures[f"residual_round{k + 1}_{r.effect}"] = r.figure()
        stopped = wf.stopped
    else:
        _say(f"diagnosing {len(tests)} tests ...")
        d = diagnose(model, tests, ocv, candidates=candidates)
        diagnoses = (d,)
        report = d.format()
        effects = []
        if d.best != "none":
            c, r = d.candidate(d.best), d.repair_of(d.best)
            effects.append({"name": c.name, "score": c.refit_score, "linearised_score": c.score,
                            "bic_gain": c.bic_gain, "rms_before_mv": r.rms_before_mv, "rms_after_mv": r.rms_after_mv,
                            "parameters": r.parameters, "status": r.message,
                            "note": "one round; --repair adds it and looks for more"})
        stopped = None
    if args.figures:
        from . import plots

        for k, d in enumerate(diagnoses):
            figures[f"discrepancy_round{k + 1}"] = d.figure()
        paths = plots.save_all(figures, args.figures)
        _say(f"{len(paths)} figures in {args.figures}")
    if args.json:
        out = {"effects": effects, "diagnoses": [d.to_dict() for d in diagnoses]}
        if stopped is not None:
            out["stopped"] = stopped
        print(json.dumps(json_safe(out), indent=1, default=_json_default, allow_nan=False))
    else:
        print(report)
    return EXIT_OK


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def _effect_names(text: str) -> list[str]:
    """``--effects``: library effect names (comma separated), or ``none``."""
    from .effects import EFFECTS

    names = _names(text)
    if names == ["none"]:
        return []
    bad = [n for n in names if n not in EFFECTS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown effect {clip(repr(bad[0]) if bad else repr(text), 60)}; give 'none' or names from "
            f"{', '.join(EFFECTS)}")
    return names


# --------------------------------------------------------------------------
# demo


def _demo_diagnosis(out: Path, seed: int) -> tuple[list[str], list[tuple[str, float]]]:
    """The discrepancy workflow on a twin campaign that hides LFP hysteresis.

    Returns the report lines and the stage timings (it runs in a thread beside the main demo,
    so it prints nothing itself)."""
    from . import plots
    from .diagnose import find_effects
    from .pipeline import fit_campaign
    from .refine import refine
    from .serialization import save_model
    from .synthetic import Effects, make_campaign

    lines, stages = [], []
    t0 = time.perf_counter()
    temps = (25.0,)
    twin = make_campaign(temperatures=temps, validate_temperatures=temps, effects=Effects.only("hysteresis"),
                         seed=seed, dt_s=2.0, noise_std=1e-4)
    lines.append("--- discrepancy workflow: a twin campaign (25 degC, 0.1 mV noise) whose cell has LFP "
                 "hysteresis (M = 15 mV, M0 = 3 mV, gamma = 40), which the plain LPV model lacks")
    plain = refine(fit_campaign(twin, order=2, kinetics=False).model, twin.select(role="fit"), twin.ocv, max_steps=30).model
    stages.append(("twin campaign: plain LPV model (subspace + refine)", time.perf_counter() - t0))
    t0 = time.perf_counter()
    # the effects lpvjax fit --refine tries itself (solid_diffusion) are left to it, as after fit --refine
    wf = find_effects(plain, [t for t in twin.tests if t.role in ("fit", "validate")], twin.ocv, max_rounds=1,
                      skip=FIT_EFFECTS)
    stages.append(("twin campaign: diagnosis + repair", time.perf_counter() - t0))
    lines.append(f"({', '.join(FIT_EFFECTS)}, which lpvjax fit --refine tries itself, is left to it)")
    d = wf.diagnoses[0]
    lines.append("where the residual lives (largest RMS):")
    lines += [f"  - {line}" for line in d.localisation.hotspots(3)]
    lines.append(d.format().split("\n\n")[-1])
    for r in wf.repairs:
        lines.append(r.format())
        save_model(r.model, out / "model_repaired.json", {"kind": "repaired", "effects_added": [r.effect]})
    figs = {"discrepancy_report": d.figure()}
    if wf.repairs:
        figs["residual_before_after"] = wf.repairs[0].figure()
    paths = plots.save_all(figs, out / "figures")
    lines.append(f"figures: {', '.join(p.name for p in paths)}")
    return lines, stages


def cmd_demo(args) -> int:
    from .campaign import load_campaign
    from .pipeline import RMS_TABLE_HEADER, fit_campaign, rms_table, validate_campaign
    from .serialization import save_model
    from .synthetic import write_campaign

    out = check_output_folder(args.output)
    stages: list[tuple[str, float]] = []
    t_start = t0 = time.perf_counter()
    twin = None
    if not args.no_diagnosis:
        # the discrepancy stage runs on the second core, beside the main stages, in its own
        # process: tracing and compiling are Python work, and two threads would share one GIL
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        twin = pool.submit(_demo_diagnosis, out, args.seed)
        pool.shutdown(wait=False)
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
    refined, _, _, _ = _refine_step(fit.model, campaign, args.max_steps)
    stages.append(("joint refinement over all temperatures", time.perf_counter() - t0))
    save_model(refined, out / "model_refined.json", {"kind": "refined"})

    t0 = time.perf_counter()
    before, after = validate_campaign(fit.model, campaign), validate_campaign(refined, campaign)
    stages.append(("validation simulation (both models)", time.perf_counter() - t0))
    print("\nopen-loop RMS voltage error in mV (Hu & Yurkovich Table 1 layout; noise level 1 mV):")
    _print_table(_format_rms_rows(rms_table(before, after, campaign.temperatures)), list(RMS_TABLE_HEADER))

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

    side: list[tuple[str, float]] = []
    if not args.no_diagnosis:
        t0 = time.perf_counter()
        lines, side = twin.result()  # an error in the twin stage is raised here, after the main stages
        stages.append(("waiting for the discrepancy stage", time.perf_counter() - t0))
        print("\n" + "\n".join(lines))
    print("\nstage timings:")
    for name, sec in stages:
        print(f"  {name:<52s} {sec:6.2f} s")
    for name, sec in side:
        print(f"  {name:<52s} {sec:6.2f} s  (in parallel, second core)")
    print(f"  {'total (wall clock)':<52s} {time.perf_counter() - t_start:6.2f} s")
    print(f"outputs in {out}/")
    return EXIT_OK


# --------------------------------------------------------------------------


EXIT_CODES = ("exit codes: 0 success, 1 a fit or computation failed, 2 bad input (a file,\n"
              "column, option or value to fix), 130 interrupted (Ctrl-C). Errors print one\n"
              "line; --debug shows the traceback.")


def _allow_outside(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--allow-outside", action="store_true",
                        help="let campaign.json name data or OCV files outside the campaign folder "
                             "(refused by default)")


def _epilog(*examples: str) -> str:
    """Help epilog: the examples (``# comment`` lines allowed), then the exit codes."""
    return "examples:\n" + "\n".join(f"  {e}" for e in examples) + "\n\n" + EXIT_CODES


def build_parser() -> argparse.ArgumentParser:
    raw = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="lpvjax", formatter_class=raw,
        description="LPV battery models from cycler data (Hu & Yurkovich 2011): subspace\n"
        "identification per temperature, interpolation over temperature, joint\n"
        "refinement, validation and simulation. 'lpvjax COMMAND --help' shows each\n"
        "command's options and examples.",
        epilog=_epilog("lpvjax demo", "lpvjax fit data/my_cell -o model.json",
                       "lpvjax --debug validate model.json data/my_cell"),
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    # --debug is accepted after the command too; SUPPRESS keeps an absent one from overriding the global flag
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, help: str, description: str, *examples: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, description=description, epilog=_epilog(*examples),
                              formatter_class=raw, parents=[common])

    d = command(
        "demo", "run the method end to end on the built-in synthetic campaign",
        "Generate the built-in synthetic A123-like campaign (known truth, 1 mV noise),\n"
        "identify every temperature, refine jointly, validate both models and print a\n"
        "table in the layout of the paper's Table 1; then run the discrepancy workflow on\n"
        "a twin campaign whose cell hides LFP hysteresis (diagnose, name, repair). The\n"
        "campaign, the models and the figures go to the output folder.",
        "lpvjax demo                          # writes ./lpvjax-demo/",
        "lpvjax demo -o /tmp/demo --order 2   # fix the order instead of choosing it",
    )
    d.add_argument("-o", "--output", metavar="FOLDER", default="lpvjax-demo",
                   help="folder for the campaign, models and figures (default lpvjax-demo)")
    d.add_argument("--seed", type=int, default=0, help="seed of the synthetic campaign (default 0)")
    d.add_argument("--order", type=_at_least(1), default=None, help="fix the model order (default: from singular values)")
    d.add_argument("--max-steps", type=_at_least(1), default=100, help="Levenberg-Marquardt step budget of the refinement")
    d.add_argument("--no-diagnosis", action="store_true", help="skip the discrepancy workflow stage")
    d.set_defaults(func=cmd_demo)

    f = command(
        "fit", "identify every temperature of a campaign",
        "Subspace identification of every temperature of a campaign (datasets with role\n"
        "'fit') with one common order, interpolated over temperature into one model file.\n"
        "Progress goes to stderr; the per-temperature table (order, time constants, R0,\n"
        "RMS) goes to stdout.",
        "lpvjax fit data/my_cell -o model.json",
        "lpvjax fit data/my_cell --max-order 4 --soc-knots 0.1,0.3,0.5,0.7,0.9 \\",
        "    -o model.json",
        "lpvjax fit data/my_cell --order 2 --refine -o refined.json   # + joint refinement",
    )
    f.add_argument("campaign", help="campaign folder (with campaign.json)")
    g = f.add_mutually_exclusive_group()
    g.add_argument("--order", type=_at_least(1), help="model order (number of RC branches)")
    g.add_argument("--max-order", type=_at_least(1), default=6,
                   help="largest order the singular values may choose (default 6)")
    f.add_argument("--soc-knots", type=_knots, default=None,
                   help="comma-separated SoC knots, fractions in (0, 1) (default: every 10%% that the data "
                        "identify, plus the midpoints the knot search adds; see --fixed-knots)")
    f.add_argument("--order-rule", choices=("noise-floor", "gap", "threshold"), default="noise-floor",
                   help="how --max-order picks the order from the singular values (default noise-floor)")
    f.add_argument("--period", type=_positive_float, default=1.0, help="identification sampling period in s (default 1)")
    f.add_argument("--block-rows", type=_at_least(1), default=40, help="subspace block rows i (default 40)")
    f.add_argument("--method", choices=("n4sid", "moesp"), default="n4sid", help="subspace method (default n4sid)")
    f.add_argument("--stabilise", action="store_true",
                   help="kept for scripts: the default identification already bounds every mode to time "
                        "constants in [period/5, a quarter of the longest test] and keeps resistances positive "
                        "(lpvjax.physical), so this adds nothing")
    f.add_argument("--linear-current", action="store_true",
                   help="skip the Butler-Volmer search (lpvjax.kinetics): the model stays linear in current, "
                        "as in the paper")
    f.add_argument("--fixed-knots", action="store_true",
                   help="keep the knots every 10 %% SoC: skip the search for added knots (lpvjax.knot_search), "
                        "which adds a midpoint knot only where it lowers the fit error by more than its gains "
                        "cost in Akaike's criterion (--soc-knots also skips it)")
    f.add_argument("--refine", action="store_true", help="refine all temperatures jointly after identification, then add the --effects that "
                        "are significant on the fit tests")
    f.add_argument("--max-steps", type=_at_least(1), default=100, help="Levenberg-Marquardt step budget for --refine")
    f.add_argument("--effects", type=_effect_names, default=",".join(FIT_EFFECTS), metavar="A,B|none",
                   help="with --refine: library effects added after the refinement where they are significant on "
                        "the fit tests (the discrepancy workflow's criteria); default %(default)s, 'none' for the "
                        "plain LPV model")
    f.add_argument("-o", "--output", metavar="MODEL_JSON", required=True,
                   help="model file to write (JSON); with --refine it holds the subspace model while refinement runs")
    _allow_outside(f)
    f.set_defaults(func=cmd_fit)

    v = command(
        "validate", "RMS error of a model on every test of a campaign",
        "Simulate every fit/validate test of a campaign from its initial SoC and a zero\n"
        "state, and print the RMS voltage error of each, over the whole test and over\n"
        "SoC 5-95 %.",
        "lpvjax validate model.json data/my_cell",
        "lpvjax validate model.json data/my_cell --json > scores.json",
        "lpvjax validate --time-split 0.6 data/my_cell       # fit on 60 %% of each test, score the rest",
        "lpvjax validate --leave-one-temperature-out data/my_cell",
    )
    v.add_argument("model", help="model file written by lpvjax fit (with --time-split or "
                                 "--leave-one-temperature-out: the campaign folder, fitted here)")
    v.add_argument("campaign", nargs="?", help="campaign folder")
    h = v.add_mutually_exclusive_group()
    h.add_argument("--time-split", type=_fraction, metavar="F", default=None,
                   help="held-out check: fit (default identification) on the first share F of every fit test and "
                        "score each test's rest, open loop from the state at the split")
    h.add_argument("--leave-one-temperature-out", action="store_true",
                   help="held-out check: for each interior temperature, fit on the others and score its tests")
    v.add_argument("--refine-steps", type=_at_least(0), default=0,
                   help="with --time-split: refine on the fitted parts for up to this many steps (default 0)")
    v.add_argument("--add-effect", action="append", default=[], metavar="EFFECT",
                   help="with --time-split: add this library effect (e.g. hysteresis; repeatable) by a joint refit "
                        "on the fitted parts (diagnose's repair) before scoring the rest")
    v.add_argument("--json", action="store_true", help="print JSON instead of a table")
    v.add_argument("--extrapolate", action="store_true",
                   help="allow temperatures and SoC outside the model's identified range")
    _allow_outside(v)
    v.set_defaults(func=cmd_validate)

    s = command(
        "simulate", "simulate a model on a campaign test or a current profile, write the voltage",
        "Simulate a saved model from a zero state and write a CSV with time_s, current_a,\n"
        "voltage_v (simulated), overvoltage_v and soc; where the data have a measured\n"
        "voltage, also measured_voltage_v and error_v (simulated - measured), and print\n"
        "the RMS error.\n\n"
        "CAMPAIGN_OR_CSV is either\n"
        "  a campaign folder: the test named by --test, or every fit/validate test (then\n"
        "    -o names a folder that gets one CSV per test), or\n"
        "  a current-profile CSV with columns time_s, current_a and optionally voltage_v\n"
        "    and temperature_c (DATA_FORMAT.md); it needs --ocv, --initial-soc,\n"
        "    --temperature (or --use-measured-temperature) and --capacity (unless --ocv\n"
        "    names a campaign, whose capacity is then used).",
        "lpvjax simulate model.json data/my_cell --test pulse_25C.csv -o sim.csv",
        "lpvjax simulate model.json data/my_cell -o sims/            # every fit/validate test",
        "lpvjax simulate model.json profile.csv --ocv data/my_cell \\",
        "    --temperature 25 --initial-soc 0.9 -o sim.csv",
        "lpvjax simulate model.json profile.csv --ocv ocv.csv --capacity 2.3 \\",
        "    --initial-soc 0.8 --use-measured-temperature -o sim.csv",
    )
    s.add_argument("model", help="model file written by lpvjax fit")
    s.add_argument("source", metavar="CAMPAIGN_OR_CSV", help="campaign folder, or a current-profile CSV")
    s.add_argument("--test", metavar="FILE", help="the campaign test to simulate (file name, e.g. pulse_25C.csv)")
    s.add_argument("-o", "--output", metavar="CSV_OR_FOLDER",
                   help="CSV to write (a folder when several tests are simulated)")
    s.add_argument("--extrapolate", action="store_true",
                   help="allow temperatures and SoC outside the model's identified range")
    s.add_argument("--no-trim", action="store_true",
                   help="simulate a campaign test whole, with its end-of-discharge knee (by default the knee, "
                        "which fit and validate leave out, is trimmed and reported)")
    s.add_argument("--use-measured-temperature", action="store_true",
                   help="evaluate the model at the measured temperature_c column instead of the soak temperature")
    pg = s.add_argument_group("profile CSV only")
    pg.add_argument("--ocv", metavar="CSV_OR_CAMPAIGN",
                    help="OCV table (ocv.csv), or a campaign folder to take its OCV table and capacity")
    pg.add_argument("--temperature", type=float, metavar="DEGC", help="temperature of the profile (degC)")
    pg.add_argument("--initial-soc", type=float, metavar="Z", help="SoC at the first sample (fraction, 0..1)")
    pg.add_argument("--capacity", type=_positive_float, metavar="AH", help="capacity for coulomb counting (Ah)")
    pg.add_argument("--coulombic-efficiency", type=float, metavar="ETA", help="charging efficiency (default 1, or the campaign's)")
    _allow_outside(s)
    s.set_defaults(func=cmd_simulate)

    dg = command(
        "diagnose", "find where a model and a campaign disagree and name the missing effect",
        "Simulate the model on the campaign's fit and validate tests, say where the\n"
        "residual lives (temperature, SoC band, direction and C-rate, rest/load, time\n"
        "since the last direction change, frequency band) and score every candidate\n"
        "effect (hysteresis, ocv_temperature, current_dependent_resistance,\n"
        "missing_slow_branch, soc_dependent_time_constants, self_heating, soc_drift,\n"
        "solid_diffusion) on\n"
        "the fit tests, judged on the held-out validate tests. It names the best\n"
        "significant one, or 'none'. With --repair it adds the effect, refits jointly and\n"
        "repeats until nothing significant is left.\n\n"
        "--json prints {\"effects\": [{\"name\", \"score\", \"rms_before_mv\",\n"
        "\"rms_after_mv\", ...}], \"diagnoses\": [...]}: effects in the order found, [] when\n"
        "none (RMS on the held-out tests, or the fit tests when there are none).",
        "lpvjax diagnose model.json data/my_cell",
        "lpvjax diagnose model.json data/my_cell --repair -o repaired.json --json",
        "lpvjax diagnose model.json data/my_cell --candidates hysteresis,soc_drift --figures figs/",
    )
    dg.add_argument("model", help="model file written by lpvjax fit")
    dg.add_argument("campaign", help="campaign folder of the same cell")
    dg.add_argument("--repair", action="store_true", help="add the named effects and refit (diagnose -> repair loop)")
    dg.add_argument("-o", "--output", metavar="MODEL_JSON", help="with --repair: write the repaired model here")
    dg.add_argument("--json", action="store_true", help="print JSON instead of the text report")
    dg.add_argument("--rounds", type=_at_least(1), default=3, help="with --repair: at most this many effects (default 3)")
    dg.add_argument("--candidates", type=_names, default=None, metavar="A,B",
                    help="comma-separated effects to score (default: all of the library)")
    dg.add_argument("--max-steps", type=_at_least(1), default=60, help="Levenberg-Marquardt steps of each joint refit")
    dg.add_argument("--figures", metavar="FOLDER", help="write the discrepancy and before/after figures here")
    _allow_outside(dg)
    dg.set_defaults(func=cmd_diagnose)

    pl = command(
        "plot", "figures of a model on a campaign",
        "Write PNG figures: time constants and R0 surfaces of the model, R0 vs SoC per\n"
        "temperature, measured vs simulated voltage of every fit/validate test, RMS per\n"
        "test. The paths written are printed, one a line.",
        "lpvjax plot model.json data/my_cell -o figures/",
    )
    pl.add_argument("model", help="model file written by lpvjax fit")
    pl.add_argument("campaign", help="campaign folder")
    pl.add_argument("-o", "--output", metavar="FOLDER", default="figures", help="folder for the PNG files (default figures)")
    _allow_outside(pl)
    pl.set_defaults(func=cmd_plot)
    return p


def _attach_negative_values(argv: list[str]) -> list[str]:
    """``--soc-knots -0.2,0.7`` -> ``--soc-knots=-0.2,0.7``: argparse would take the value for an option
    (it is refused with a clear message by the knots check instead of a parse error)."""
    out, k = [], 0
    while k < len(argv):
        a = argv[k]
        if a == "--soc-knots" and k + 1 < len(argv) and re.match(r"^-[\d.]", argv[k + 1]):
            out.append(f"{a}={argv[k + 1]}")
            k += 2
            continue
        out.append(a)
        k += 1
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_attach_negative_values(list(sys.argv[1:] if argv is None else argv)))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            if not args.debug:  # one line per warning, without the source line
                warnings.showwarning = lambda msg, cat, *a, **k: _say(f"lpvjax: warning: {msg}")
            return int(args.func(args))
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - one line and an exit code (errors.EXIT_BY_CLASS)
        return _report(args, e)


def _report(args, e: BaseException) -> int:
    """One line on stderr for the exception that ended a command (the traceback with ``--debug``); its
    exit code comes from :func:`lpvjax.errors.exit_code`, by class: the one place that maps them."""
    if args.debug:
        traceback.print_exc()
    code = exit_code(e)
    if code == EXIT_INTERRUPTED:
        _say(f"lpvjax {args.command}: {e if isinstance(e, Interrupted) else 'interrupted'} (Ctrl-C)")
    elif isinstance(e, (LpvjaxError, FileNotFoundError)):
        _say(f"lpvjax {args.command}: error: {e}")
    else:
        _say(f"lpvjax {args.command}: failed: {type(e).__name__}: {e} (rerun with --debug for the traceback)")
    return code


if __name__ == "__main__":
    sys.exit(main())
