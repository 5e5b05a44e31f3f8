"""The discrepancy workflow: where simulation and measurement disagree, which effect is missing, the repair.

- :func:`diagnose` simulates a model on a campaign's tests, localises the
  residual (:mod:`lpvjax.localise`: temperature, SoC band, direction and
  C-rate, rest/load, time since the last direction change, frequency band)
  and scores every candidate effect of :mod:`lpvjax.effects`: the effect's
  few parameters are fitted to the residual of the *fit* tests with the
  base model held fixed, then judged on the held-out *validate* tests.
- :func:`repair` adds an effect and refits the base model and every effect
  jointly (:func:`lpvjax.refine`), and reports the gap before and after on
  the fit and the held-out tests.
- :func:`find_effects` runs diagnose -> name -> add -> refit -> report
  until nothing significant is left.

Scoring and significance.  Every candidate is first scored cheaply by a
linearised joint refit (variable projection, :mod:`lpvjax._scoring`), against
the model refitted the same way without it (its resistances' own linearised
step), so that the score is the effect's gain and not the refit's; the
best few with a positive score and a positive information criterion are then
*confirmed* by a full joint refit (:func:`repair`), and so is every effect whose gain the
linearised score cannot see (``Effect.confirm_always``: solid diffusion, whose linear part
the model's own branches absorbed).  An effect is named only
if, after its refit, all hold:

1. an information criterion on the fit tests:
   ``N_eff ln(SSE_before / SSE_after) - k ln(N_eff) > bic_margin``, where
   ``k`` is the effect's parameter count and ``N_eff`` the number of
   effectively independent residual samples
   (``sum_tests N (1 - rho) / (1 + rho)``, ``rho`` the residual's lag-1
   autocorrelation: model-error residuals are far from white, and counting
   every sample would make any effect "significant");
2. the held-out RMS error falls by at least ``min_improvement`` (default 5 %)
   — on the fit tests when a campaign has no validate tests.

3. the refitted model without the effect does worse by at least
   ``min_improvement`` (ablation): the gain is the effect's, not that of the
   extra refit steps the rest of the model got.

An effect that changes the rested voltage with temperature (``ocv_temperature``) is also
held against the tests' opening rests (:mod:`lpvjax.rests`: the OCV that each test reads
after its soak, a model-free measurement).  Where its slope at a rest's SoC disagrees with
the measured one it is implausible.  Where the rests show a significant slope and the
effect reproduces it, it is *measured at rest*: criteria 2 and 3 then ask only that the
held-out error falls (the model's slow branches absorb an OCV offset on the tests they were
fitted to, so that on the DFN entropic campaign even the true entropic term lowers the
held-out error by under 1 %), and it is named before the effects inferred from the dynamics
alone, whose fits would otherwise absorb part of the OCV error first.

Of those, the one with the lowest held-out RMS error is named; when none
passes, the answer is ``"none"``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ._effect_names import FIT_EFFECTS as FIT_EFFECTS
from ._scoring import Candidate as Candidate
from ._scoring import _Linearisation, _rms_mv, _sse
from ._scoring import effective_samples as effective_samples
from ._scoring import residuals_split
from ._scoring import residuals_v as residuals_v
from ._scoring import score_candidate as score_candidate
from ._scoring import unscored_candidate
from ._scoring import split_tests as split_tests
from .data import Test
from .effects import EFFECTS, Effect, ExtendedModel, effect_class, split_model
from .errors import DiagnoseError as DiagnoseError
from .model import check_temperatures
from .ocv import OCVTable
from .refine import TAU_CAP_FACTOR as TAU_CAP_FACTOR
from .refine import RefineOptions, Status, default_tau_cap_s, n_at_tau_cap, refine
from .rests import RestSlope, leading_rests, temperature_slopes
from .trim import trim_knees

__all__ = [
    "Candidate",
    "DiagnoseError",
    "Diagnosis",
    "FIT_EFFECTS",
    "Repair",
    "Workflow",
    "diagnose",
    "find_effects",
    "refit_tau_cap_s",
    "repair",
]

#: The refit settings of :func:`repair` (and of the confirming refits of :func:`diagnose`).  Its
#: ``max_tau_s`` is ``"auto"``: :func:`repair` caps the base model's time constants at
#: :func:`refit_tau_cap_s` of the model it starts from.
REPAIR_OPTIONS = RefineOptions(max_steps=60, interpolation=None, max_tau_s="auto")
#: The cap on the base model's time constants in a repair refit: the rule of
#: :func:`lpvjax.refine.default_tau_cap_s` (one rule for every refit), under its old name.
refit_tau_cap_s = default_tau_cap_s

#: Candidate effects scored by default, in the order they are tried.
DEFAULT_CANDIDATES: tuple[str, ...] = tuple(EFFECTS)


# --------------------------------------------------------------------------
# diagnosis


@dataclasses.dataclass(frozen=True, kw_only=True)
class Diagnosis:
    """What :func:`diagnose` found.

    Attributes:
        best: the name of the effect that explains most of the residual among the significant
            ones, or ``"none"``.
        candidates: every candidate, best score first (skipped ones last).
        localisation: where the residual lives (:class:`lpvjax.localise.Localisation`).
        fit_rms_mv, held_rms_mv: the model's RMS error (mV) on the fit and held-out tests.
        fit_sources, held_sources: which tests were used for what.
        repairs: the full joint refits of the contenders (:class:`Repair`), best first.
        rest_slopes: the temperature slopes of the OCV that the tests' opening rests measure
            (:func:`lpvjax.rests.temperature_slopes`), one per initial SoC; empty when no
            tests open with a rest at temperatures 10 K or more apart.
    """

    best: str
    candidates: tuple[Candidate, ...]
    localisation: object
    fit_rms_mv: float
    held_rms_mv: float
    fit_sources: tuple[str, ...]
    held_sources: tuple[str, ...]
    repairs: tuple = ()
    rest_slopes: tuple[RestSlope, ...] = ()

    def repair_of(self, name: str):
        """The confirming refit of contender ``name``, or ``None``."""
        return next((r for r in self.repairs if r.effect == name), None)

    def candidate(self, name: str) -> Candidate:
        for c in self.candidates:
            if c.name == name:
                return c
        raise DiagnoseError(f"{name!r} was not scored; scored: {', '.join(c.name for c in self.candidates)}.")

    def format(self) -> str:
        """The report as text: localisation tables, then the candidates."""
        lines = [self.localisation.format(), ""]
        if self.rest_slopes:
            lines += ["OCV at the tests' opening rests (measured - OCV table, fitted as c + s (T - T_ref)):",
                      *[f"- {g.describe()}" for g in self.rest_slopes], ""]
        lines += [(f"candidate effects (fitted to the residual of the fit tests ({len(self.fit_sources)}), judged on "
                  f"the held-out tests ({len(self.held_sources)})):")]
        head = ["effect", "score", "refit", "BIC gain", "k", "base step", "fit RMS/mV", "held-out RMS/mV",
                "significant"]
        rows = []
        for c in self.candidates:
            if c.skipped:
                rows.append([c.name, "-", "-", "-", str(c.n_parameters), "-", "-", "-", "skipped (below)"])
                continue
            rows.append([c.name, "-" if np.isnan(c.score) else f"{c.score:+.3f}",
                         "-" if not np.isfinite(c.refit_score) else f"{c.refit_score:+.3f}",
                         "-" if np.isnan(c.bic_gain) else f"{c.bic_gain:.1f}", str(c.n_parameters),
                         f"{c.base_step:g}",
                         "-" if np.isnan(c.fit_rms_after_mv) else f"{c.fit_rms_before_mv:.3f} -> {c.fit_rms_after_mv:.3f}",
                         "-" if not np.isfinite(c.held_rms_before_mv) or np.isnan(c.held_rms_after_mv)
                         else f"{c.held_rms_before_mv:.3f} -> {c.held_rms_after_mv:.3f}",
                         "yes" if c.significant else ("no (implausible)" if c.implausible else "no")])
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        for r in [head, ["-" * w for w in widths], *rows]:
            lines.append("  ".join(x.ljust(w) for x, w in zip(r, widths)))
        lines += [f"skipped {c.name}: {c.skipped}" for c in self.candidates if c.skipped]
        lines += [f"implausible {c.name}: {c.implausible}" for c in self.candidates if c.implausible]
        lines += [f"measured at rest {c.name}: {c.rest_evidence}" for c in self.candidates if c.measured_at_rest]
        lines.append("score: linearised refit (variable projection), against the model refitted without the effect "
                     "(base step: the share of its own resistance step that fits best; '-': not scored, refitted "
                     "whatever its score); refit: full joint refit of the contenders")
        lines.append(f"named: {self.best}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"best": self.best, "fit_rms_mv": self.fit_rms_mv,
                "held_rms_mv": self.held_rms_mv if np.isfinite(self.held_rms_mv) else None,
                "candidates": [c.to_dict() for c in self.candidates],
                "rest_slopes": [g.to_dict() for g in self.rest_slopes],
                "localisation": self.localisation.to_dict()}

    def figure(self):
        """The localisation figure (:func:`lpvjax.plots.discrepancy_report`)."""
        from .plots import discrepancy_report

        return discrepancy_report(self.localisation)


def _with_rest_check(c: Candidate, effect: Effect | None, knots, slopes: Sequence[RestSlope]) -> Candidate:
    """``c`` with :func:`_rest_check` of ``effect`` recorded; a refuted effect is implausible."""
    measured, refuted, text = _rest_check(effect, knots, slopes)
    why = c.implausible or refuted
    return dataclasses.replace(c, rest_evidence=text, measured_at_rest=measured and why is None, implausible=why,
                               significant=c.significant and why is None)


def _rest_check(effect: Effect | None, knots, slopes: Sequence[RestSlope]) -> tuple[bool, str | None, str | None]:
    """What the tests' opening rests say of ``effect``: ``(measured, refuted, evidence)``.

    For each SoC at which the rests give a temperature slope (:func:`lpvjax.rests.temperature_slopes`)
    the effect's own slope there (``Effect.rest_slope_mv_per_k``) is compared with it, within
    :meth:`~lpvjax.rests.RestSlope.tolerance_mv_per_k`.  ``measured``: every slope agrees and one is
    significant; ``refuted``: why one disagrees (a sentence), else ``None``; ``evidence``: the
    comparison as text, or ``None`` when the effect leaves the rested voltage alone or there
    are no slopes.
    """
    if effect is None or not slopes:
        return False, None, None
    pairs = [(g, effect.rest_slope_mv_per_k(g.soc, knots)) for g in slopes]
    pairs = [(g, m) for g, m in pairs if m is not None]
    if not pairs:
        return False, None, None
    text = "; ".join(f"{g.describe()}, the fitted term {m:+.3f} mV/K" for g, m in pairs)
    bad = [(g, m) for g, m in pairs if abs(m - g.slope_mv_per_k) > g.tolerance_mv_per_k()]
    if bad:
        g, m = bad[0]
        return False, (f"the tests' opening rests give the OCV a temperature slope of {g.slope_mv_per_k:+.3f} +- "
                       f"{g.se_mv_per_k:.3f} mV/K at SoC {g.soc:.2f}, the fitted term {m:+.3f} mV/K: it absorbs "
                       "another error (check the OCV table and the tests' initial SoC)"), text
    return any(g.significant for g, _ in pairs), None, text


def _check_match(model, tests: Sequence[Test]) -> None:
    base, _ = split_model(model)
    check_temperatures(base, [t.temperature_c for t in tests], extrapolate=False, what="diagnose")


def _records(tests: Sequence[Test], res: Sequence[np.ndarray]):
    from .data import soc
    from .localise import ResidualRecord

    return [ResidualRecord(source=t.source, temperature_c=float(t.temperature_c), time_s=t.time_s,
                           current_a=t.current_a, soc=soc(t), residual_v=r, capacity_ah=float(t.capacity_ah))
            for t, r in zip(tests, res)]


def diagnose(
    model,
    tests: Sequence[Test],
    ocv: OCVTable,
    *,
    candidates: Sequence[str] | None = None,
    skip: Sequence[str] = (),
    bic_margin: float = 10.0,
    min_improvement: float = 0.05,
    max_steps: int = 40,
    confirm: int = 3,
    confirm_ratio: float = 0.25,
    refit_steps: int | None = None,
    refit_options: RefineOptions | None = None,
) -> Diagnosis:
    """Localise ``model``'s residual on ``tests`` and name the missing effect (or ``"none"``).

    Args:
        model: an :class:`~lpvjax.model.LPVModel` or :class:`~lpvjax.effects.ExtendedModel`.
        tests: the campaign's tests; role ``validate`` ones are held out, the others fit the
            candidates (OCV tests are left out).
        ocv: the OCV table.
        candidates: effect names to score (default: every effect of the library not yet in the
            model; those the data cannot identify are skipped, with the reason). Named
            explicitly, an effect the data cannot identify is an error.
        skip: effect names left out of the default candidates (e.g. those already tried, as
            ``lpvjax fit --refine`` tries :data:`FIT_EFFECTS`); only without ``candidates``.
        bic_margin, min_improvement: the significance thresholds (module docstring).
        max_steps: Levenberg-Marquardt steps per candidate fit.
        confirm, confirm_ratio, refit_steps: the candidates with a positive linearised score
            and information criterion whose score is at least ``confirm_ratio`` of the best
            (at most ``confirm`` of them) are confirmed by a full joint refit (:func:`repair`,
            ``refit_steps`` LM steps); of those significant after it (module docstring), the
            one with the lowest held-out RMS is named (one measured at the tests' opening rests
            first: module docstring).  Effects that mimic each other in the
            linearised score are told apart here.  An effect with ``confirm_always``
            (:class:`~lpvjax.effects.SolidDiffusion`) is not scored (its gain is invisible to the
            linearisation) and goes to the confirming refit from its best start.
            ``confirm=0`` names by the linearised criteria alone (fast, less reliable).
        refit_options: the settings of those confirming refits (default
            :data:`REPAIR_OPTIONS`); ``refit_steps`` (default 60) overrides its ``max_steps``.
    """
    tests, _ = trim_knees(list(tests), ocv)  # the end-of-discharge knee is outside every candidate
    fit, held = split_tests(tests)
    if not fit:
        raise DiagnoseError("diagnose: no fit tests (role 'fit'); the candidates are fitted on them.")
    _check_match(model, fit + held)
    base, effects = split_model(model)
    strict = candidates is not None
    for n in skip:
        effect_class(n)  # unknown names fail before any work
    if candidates is None:
        candidates = [n for n in DEFAULT_CANDIDATES if n not in [e.name for e in effects] and n not in skip]
    elif skip:
        raise DiagnoseError("diagnose: give candidates or skip, not both (skip leaves effects out of the default list).")
    for n in candidates:
        effect_class(n)  # unknown names fail before any work
    base_fit, base_held = residuals_split(model, fit, held, ocv)
    from .localise import localise

    loc = localise(_records(fit + held, base_fit + base_held))
    # an effect confirmed whatever its linearised score (Effect.confirm_always) is not scored
    unscored = [n for n in candidates if effect_class(n).confirm_always and confirm > 0]
    linear = _Linearisation(model, fit, ocv) if len(unscored) < len(candidates) else None
    scored = [unscored_candidate(model, n, fit, held, ocv, base_fit=base_fit, base_held=base_held, strict=strict)
              if n in unscored else
              score_candidate(model, n, fit, held, ocv, linear=linear, base_fit=base_fit, base_held=base_held,
                              bic_margin=bic_margin, min_improvement=min_improvement, max_steps=max_steps,
                              strict=strict) for n in candidates]
    # the tests' opening rests: a model-free reading of the OCV's temperature dependence
    slopes = temperature_slopes(leading_rests(fit + held, ocv))
    knots = np.asarray(base.knots)
    scored = [_with_rest_check(c, c.effect, knots, slopes) for c in scored]
    scored.sort(key=lambda c: (c.skipped is not None, not np.isfinite(c.score), -np.nan_to_num(c.score)))
    if confirm <= 0:  # no confirmation: the linearised criteria decide
        best = next((c.name for c in scored if c.significant), "none")
        return Diagnosis(best=best, candidates=tuple(scored), localisation=loc, fit_rms_mv=_rms_mv(base_fit),
                         held_rms_mv=_rms_mv(base_held),
                         fit_sources=tuple(t.source for t in fit), held_sources=tuple(t.source for t in held),
                         rest_slopes=slopes)
    promising = [c for c in scored if c.score > 0 and c.bic_gain > bic_margin]
    contenders = [c for c in promising if c.score >= confirm_ratio * promising[0].score][:confirm]
    # effects whose gain the linearised score cannot see (Effect.confirm_always) are refitted anyway
    named = {c.name for c in contenders}
    contenders += [c for c in scored if c.skipped is None and c.name not in named
                   and effect_class(c.name).confirm_always]
    n_eff, sse0 = effective_samples(base_fit), _sse(base_fit)
    repairs = []
    scored = [dataclasses.replace(c, significant=False) for c in scored]
    refit = refit_options or REPAIR_OPTIONS
    refit = refit if refit_steps is None else refit.with_(max_steps=refit_steps)
    for c in contenders:
        r = repair(model, tests, ocv, c.name, candidate=c, options=refit, extra_rounds=0)
        repairs.append(r)
        gain = 1.0 - r.rms_after_mv / r.rms_before_mv
        sse1 = _sse(r.residual_after_v[: len(fit)])
        bic = n_eff * float(np.log(sse0 / max(sse1, 1e-300))) - c.n_parameters * float(np.log(n_eff))
        # ablation: the refitted model without the new effect; if it does as well, the gain came from
        # refitting the rest (more steps), not from the effect
        without = ExtendedModel(r.model.base, tuple(e for e in r.model.effects if e.name != c.name))
        ablated_fit, ablated_held = residuals_split(without, fit, held, ocv)
        ablated = _rms_mv(ablated_held if held else ablated_fit)
        own = 1.0 - r.rms_after_mv / ablated
        k = [x.name for x in scored].index(c.name)
        added = next(e for e in r.model.effects if e.name == c.name)  # the refitted effect
        checked = _with_rest_check(dataclasses.replace(scored[k], implausible=added.implausible()), added, knots,
                                   slopes)
        # an effect that the opening rests measure needs only to lower the held-out error: the model's
        # slow branches absorb an OCV offset on the tests they were fitted to, so its RMS gain can be small
        margin = 0.0 if checked.measured_at_rest else min_improvement
        scored[k] = dataclasses.replace(checked, refit_score=float(gain), refit_bic_gain=float(bic),
                                        ablation_gain=float(own),
                                        significant=bool(gain >= margin and gain > 0 and bic > bic_margin
                                                         and own >= margin and own > 0
                                                         and checked.implausible is None))
    # measured effects first: a dynamic effect added before them absorbs part of the OCV error
    confirmed = sorted((c for c in scored if c.significant), key=lambda c: (not c.measured_at_rest, -c.refit_score))
    best = confirmed[0].name if confirmed else "none"
    repairs.sort(key=lambda r: r.rms_after_mv)
    return Diagnosis(best=best, candidates=tuple(scored), localisation=loc, fit_rms_mv=_rms_mv(base_fit),
                     held_rms_mv=_rms_mv(base_held),
                     fit_sources=tuple(t.source for t in fit), held_sources=tuple(t.source for t in held),
                     repairs=tuple(repairs), rest_slopes=slopes)


# --------------------------------------------------------------------------
# repair


@dataclasses.dataclass(frozen=True, kw_only=True)
class Repair:
    """What :func:`repair` did.

    Attributes:
        model: the repaired :class:`~lpvjax.effects.ExtendedModel` (the starting model if the
            refit failed; see ``status``).
        effect: the added effect's name; ``parameters`` its fitted values in SI units.
        status: how the joint refit ended (:class:`lpvjax.refine.Status`).
        message: that status as text, with its reason (``RefineResult.message``).
        fit_rms_before_mv, fit_rms_after_mv: RMS error (mV) over the fit tests.
        held_rms_before_mv, held_rms_after_mv: over the held-out tests (NaN if none).
        per_test: ``(source, role, rms_before_mv, rms_after_mv)`` of every test.
        residual_before_v, residual_after_v: residuals of every test (fit then held-out order
            of ``sources``), for figures.
        implausible: ``(name, why)`` of every effect of the repaired model whose refitted
            parameters are implausible (:meth:`~lpvjax.effects.Effect.implausible`): an effect
            named in an earlier round can lose its meaning when a later one is refitted with it
            (a hysteresis rate that falls to zero leaves a constant offset).
        tau_cap_s, at_tau_cap: the cap on the base model's time constants in the refit (s) and
            how many of them (temperature knots x branches) ended at it (within 1 %).
    """

    model: object
    effect: str
    parameters: dict
    status: Status
    message: str
    fit_rms_before_mv: float
    fit_rms_after_mv: float
    held_rms_before_mv: float
    held_rms_after_mv: float
    per_test: tuple
    residual_before_v: tuple
    residual_after_v: tuple
    time_s: tuple
    sources: tuple[str, ...]
    tau_cap_s: float = float("inf")

    @property
    def implausible(self) -> tuple[tuple[str, str], ...]:
        """``(name, why)`` of the repaired model's implausible effects (see the class docstring)."""
        return tuple((e.name, why) for e in self.model.effects if (why := e.implausible()) is not None)

    @property
    def caveats(self) -> tuple[str, ...]:
        """The repaired model's physically doubtful values (:meth:`~lpvjax.effects.Effect.caveats`)."""
        return tuple(c for e in self.model.effects for c in e.caveats(self.model.base.knots))

    @property
    def at_tau_cap(self) -> int:
        """How many of the repaired base model's time constants ended at ``tau_cap_s`` (within 1 %)."""
        return n_at_tau_cap(self.model, self.tau_cap_s)

    @property
    def rms_before_mv(self) -> float:
        """The headline gap before: held-out RMS, or fit RMS without held-out tests."""
        return self.held_rms_before_mv if np.isfinite(self.held_rms_before_mv) else self.fit_rms_before_mv

    @property
    def rms_after_mv(self) -> float:
        return self.held_rms_after_mv if np.isfinite(self.held_rms_after_mv) else self.fit_rms_after_mv

    def format(self) -> str:
        lines = [f"repair: added {self.effect} ({self.message}); parameters: "
                 + ", ".join(f"{k} = {_fmt(v)}" for k, v in self.parameters.items()),
                 f"  fit tests:      RMS {self.fit_rms_before_mv:.3f} -> {self.fit_rms_after_mv:.3f} mV"]
        if np.isfinite(self.held_rms_before_mv):
            lines.append(f"  held-out tests: RMS {self.held_rms_before_mv:.3f} -> {self.held_rms_after_mv:.3f} mV")
        for src, role, b, a in self.per_test:
            lines.append(f"    {src.rsplit('/', 1)[-1]:<24s} {role:<9s} {b:8.3f} -> {a:8.3f} mV")
        if self.at_tau_cap:
            lines.append(f"  note: {self.at_tau_cap} of the base model's time constants ended at the refit's cap of "
                         f"{self.tau_cap_s:.4g} s (slower branches would integrate the current instead of relaxing "
                         "in the tests' rests)")
        lines += [f"  warning: after this refit {name} is implausible: {why}" for name, why in self.implausible]
        lines += [f"  warning: {c}" for c in self.caveats]
        return "\n".join(lines)

    def figure(self, test: int | str = -1):
        """Residual before and after the repair for one test (index or source; default the last)."""
        from .plots import residual_comparison

        k = self.sources.index(test) if isinstance(test, str) else int(test)
        return residual_comparison(self.time_s[k], self.residual_before_v[k], self.residual_after_v[k],
                                   title=f"{self.sources[k].rsplit('/', 1)[-1]}: before / after adding {self.effect}")


def _fmt(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def repair(
    model,
    tests: Sequence[Test],
    ocv: OCVTable,
    effect: str | Effect,
    *,
    diagnosis: Diagnosis | None = None,
    candidate: Candidate | None = None,
    options: RefineOptions | None = None,
    extra_rounds: int = 2,
    **keywords,
) -> Repair:
    """Add ``effect`` to ``model``, refit the base model and every effect jointly, report the gap.

    ``effect`` is a library name (the refit starts from its scored candidate: from
    ``candidate``, from ``diagnosis``, or scored here) or an :class:`~lpvjax.effects.Effect`.
    When ``diagnosis`` already confirmed the effect by a refit, that refit is returned (or
    continued, if it stopped at its step limit).  A refit that stops at ``max_steps`` is
    continued up to ``extra_rounds`` more times: a model left unconverged would let the next
    round credit any flexible effect with what is only more refitting.  The refit uses the fit
    tests; the gap is reported on the fit and held-out tests.

    Args:
        model: the model to repair (plain or extended).
        tests: the campaign's tests (role ``validate`` ones are held out).
        ocv: the OCV table.
        effect: the effect to add: a library name or an :class:`~lpvjax.effects.Effect`.
        diagnosis, candidate: an earlier :func:`diagnose` or scored candidate to start from.
        options: the refit's settings (default :data:`REPAIR_OPTIONS`: 60 steps); the
            refit always keeps the model's temperature interpolation.  With
            ``max_tau_s="auto"`` (that of :data:`REPAIR_OPTIONS`) the base model's time constants
            are capped at :func:`refit_tau_cap_s` of ``model``, once for every refit of the
            repair (``max_tau_s=None``: no cap, as in :func:`~lpvjax.refine.refine`).
        extra_rounds: how many more refits a refit that stopped at its step limit gets.
        **keywords: fields of :class:`~lpvjax.refine.RefineOptions` overriding ``options``
            (``max_steps=``, ``smooth_soc=``, ``smooth_temperature=``, ...).

    Returns:
        The :class:`Repair`: the repaired model and the RMS gap (mV) before and after.

    Raises:
        DiagnoseError: no fit tests, or the model already has the effect.
    """
    opt = (options or REPAIR_OPTIONS).with_(**keywords).with_(interpolation=None)
    tests, _ = trim_knees(list(tests), ocv)  # the end-of-discharge knee is outside every candidate
    fit, held = split_tests(tests)
    if not fit:
        raise DiagnoseError("repair: no fit tests (role 'fit') to refit on.")
    _check_match(model, fit + held)
    base, effects = split_model(model)
    if opt.max_tau_s == "auto":  # fixed here: a second refit must not double it from the first one's result
        opt = opt.with_(max_tau_s=default_tau_cap_s(base, fit))
    if isinstance(effect, Effect):
        start, extended = effect, ExtendedModel(base, effects + (effect,))
    else:
        name = str(effect)
        effect_class(name)
        done = None
        if diagnosis is not None and (done := diagnosis.repair_of(name)) is not None:
            if done.status != Status.MAX_STEPS:
                return done
            start, extended = next(e for e in done.model.effects if e.name == name), done.model  # go on from it
        cand = candidate if candidate is not None and candidate.name == name else None
        if cand is None and diagnosis is not None and any(c.name == name for c in diagnosis.candidates):
            cand = diagnosis.candidate(name)
        if done is None:
            if cand is None or cand.model is None:
                cand = score_candidate(model, name, fit, held, ocv)
            start, extended = cand.effect, cand.model  # the linearised joint step: a close start
    if start.name in [e.name for e in effects]:
        raise DiagnoseError(f"the model already has the effect {start.name!r}; repair the model without it.")
    r = refine(extended, fit, ocv, options=opt)
    for _ in range(max(int(extra_rounds), 0)):  # an unconverged refit would leave work for a crutch effect
        if r.status != Status.MAX_STEPS:
            break
        r = refine(r.model, fit, ocv, options=opt)
    repaired = r.model if isinstance(r.model, ExtendedModel) else extended
    before = residuals_v(model, fit + held, ocv)
    after = residuals_v(repaired, fit + held, ocv)
    nf = len(fit)
    per_test = tuple((t.source, t.role, _rms_mv([b]), _rms_mv([a])) for t, b, a in zip(fit + held, before, after))
    added = next(e for e in repaired.effects if e.name == start.name)
    return Repair(model=repaired, effect=start.name, parameters=added.physical(), status=r.status,
                  message=r.message, fit_rms_before_mv=_rms_mv(before[:nf]),
                  fit_rms_after_mv=_rms_mv(after[:nf]), held_rms_before_mv=_rms_mv(before[nf:]),
                  held_rms_after_mv=_rms_mv(after[nf:]), per_test=per_test, residual_before_v=tuple(before),
                  residual_after_v=tuple(after),
                  time_s=tuple(t.time_s for t in fit + held), sources=tuple(t.source for t in fit + held),
                  tau_cap_s=r.tau_cap_s)


# --------------------------------------------------------------------------
# the loop


@dataclasses.dataclass(frozen=True, kw_only=True)
class Workflow:
    """What :func:`find_effects` found, round by round.

    Attributes:
        model: the final model (the input model if nothing was found).
        diagnoses: the diagnosis of every round (the last one names ``"none"`` unless the
            round limit stopped the loop).
        repairs: the repair of every round that found an effect.
        stopped: why the loop ended.
    """

    model: object
    diagnoses: tuple[Diagnosis, ...]
    repairs: tuple[Repair, ...]
    stopped: str

    @property
    def effects(self) -> list[dict]:
        """``[{"name", "score", "rms_before_mv", "rms_after_mv", ...}]`` in the order found."""
        out = []
        for d, r in zip(self.diagnoses, self.repairs):
            c = d.candidate(r.effect)
            out.append({"name": r.effect, "score": c.refit_score if np.isfinite(c.refit_score) else c.score,
                        "linearised_score": c.score, "bic_gain": c.bic_gain,
                        "rms_before_mv": r.rms_before_mv, "rms_after_mv": r.rms_after_mv,
                        "fit_rms_before_mv": r.fit_rms_before_mv, "fit_rms_after_mv": r.fit_rms_after_mv,
                        "parameters": r.parameters, "status": r.message,
                        "implausible_after_refit": dict(r.implausible), "caveats": list(r.caveats),
                        "tau_cap_s": r.tau_cap_s, "at_tau_cap": r.at_tau_cap})
        return out

    @property
    def implausible(self) -> tuple[tuple[str, str], ...]:
        """``(name, why)`` of the final model's effects whose parameters are implausible (see
        :attr:`Repair.implausible`); empty when nothing was repaired."""
        return self.repairs[-1].implausible if self.repairs else ()

    def format(self) -> str:
        parts = []
        for k, d in enumerate(self.diagnoses):
            parts.append(f"=== round {k + 1}\n{d.format()}")
            if k < len(self.repairs):
                parts.append(self.repairs[k].format())
        parts.append(f"stopped: {self.stopped}")
        if self.implausible:
            parts.append("\n".join(
                f"warning: in the final model {name} is implausible ({why}); it no longer models what it was "
                "named for: a later effect took its part. Compare the rounds' held-out RMS and keep the model of "
                "the round that suits you (--rounds)." for name, why in self.implausible))
        return "\n\n".join(parts)


def find_effects(
    model,
    tests: Sequence[Test],
    ocv: OCVTable,
    *,
    max_rounds: int = 3,
    candidates: Sequence[str] | None = None,
    skip: Sequence[str] = (),
    bic_margin: float = 10.0,
    min_improvement: float = 0.05,
    max_steps: int | None = None,
    progress=None,
    first: Diagnosis | None = None,
    options: RefineOptions | None = None,
) -> Workflow:
    """Diagnose -> name -> add -> refit, repeated until nothing significant is left (or ``max_rounds``).

    A repair is kept only if it lowers the held-out RMS error (the fit RMS without held-out
    tests); otherwise the loop stops and says so.  ``progress`` gets one line per step.
    ``first`` is a :func:`diagnose` of ``model`` on these tests already made: the first round
    uses it (and its confirming refit) instead of diagnosing again.  ``options`` are the
    settings of each round's repair refit (default :data:`REPAIR_OPTIONS`); ``max_steps``
    (default 60) overrides its step budget.  ``candidates`` and ``skip`` as in :func:`diagnose`.
    """
    opt = options or REPAIR_OPTIONS
    opt = opt if max_steps is None else opt.with_(max_steps=max_steps)
    say = progress or (lambda msg: None)
    diagnoses, repairs = [], []
    stopped = f"round limit ({max_rounds}) reached"
    for k in range(max_rounds):
        _, effects = split_model(model)
        names = [n for n in (candidates or DEFAULT_CANDIDATES) if n not in [e.name for e in effects]
                 and n not in skip]
        if not names:
            stopped = "every candidate effect is in the model"
            break
        if k == 0 and first is not None:
            d = first
        else:
            say(f"round {k + 1}: scoring {len(names)} candidate effects ...")
            d = diagnose(model, tests, ocv, candidates=names if candidates is not None else None,
                         skip=() if candidates is not None else skip,
                         bic_margin=bic_margin, min_improvement=min_improvement)
        diagnoses.append(d)
        if d.best == "none":
            stopped = "no significant effect left"
            break
        c = d.candidate(d.best)
        how = f"score {c.score:.3f}" if np.isfinite(c.score) else f"refit {c.refit_score:+.3f}"
        say(f"round {k + 1}: {d.best} ({how}); refitting jointly ...")
        r = repair(model, tests, ocv, d.best, diagnosis=d, options=opt)
        if not r.rms_after_mv < r.rms_before_mv:
            stopped = (f"adding {d.best} did not lower the RMS error after the joint refit "
                       f"({r.rms_before_mv:.3f} -> {r.rms_after_mv:.3f} mV; {r.message}); kept the model without it")
            break
        repairs.append(r)
        model = r.model
    return Workflow(model=model, diagnoses=tuple(diagnoses), repairs=tuple(repairs), stopped=stopped)

