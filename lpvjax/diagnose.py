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
linearised joint refit (variable projection, :class:`_Linearisation`); the
best few with a positive score and a positive information criterion are then
*confirmed* by a full joint refit (:func:`repair`).  An effect is named only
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

Of those, the one with the lowest held-out RMS error is named; when none
passes, the answer is ``"none"``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._lapack_threads import single_thread_lapack
from ._response import (
    RefineParams,
    batch_response_jit,
    make_batch,
    make_problem,
    problem_residuals,
    to_model,
    to_params,
)
from .data import Test
from .effects import EFFECTS, Effect, ExtendedModel, effect_class, split_model
from .trim import trim_knees
from .errors import DiagnoseError as DiagnoseError
from .model import check_temperatures
from .ocv import OCVTable
from .refine import RefineOptions, Status, refine
from .simulate import PAD_MULTIPLE

__all__ = [
    "Candidate",
    "DiagnoseError",
    "Diagnosis",
    "Repair",
    "Workflow",
    "diagnose",
    "find_effects",
    "repair",
]

#: The refit settings of :func:`repair` (and of the confirming refits of :func:`diagnose`).
REPAIR_OPTIONS = RefineOptions(max_steps=60, interpolation=None)

#: Candidate effects scored by default, in the order they are tried.
DEFAULT_CANDIDATES: tuple[str, ...] = tuple(EFFECTS)


# --------------------------------------------------------------------------
# residuals


def split_tests(tests: Sequence[Test]) -> tuple[list[Test], list[Test]]:
    """``(fit, held_out)``: tests with role ``validate`` are held out; OCV tests are left out."""
    fit = [t for t in tests if t.role not in ("validate", "ocv-test")]
    held = [t for t in tests if t.role == "validate"]
    return fit, held


def residuals_v(model, tests: Sequence[Test], ocv: OCVTable) -> list[np.ndarray]:
    """Measured minus simulated voltage (V) of every test, from rest, at its soak temperature."""
    if not tests:
        return []
    batch = make_batch(tests, ocv, None, False, model, pad_multiple=PAD_MULTIPLE)
    y = np.asarray(batch_response_jit(to_params(model, len(tests)), batch, ocv))
    meas = np.asarray(batch.y)
    return [meas[e, : t.n_samples] - y[e, : t.n_samples] for e, t in enumerate(tests)]


def _rms_mv(res: Sequence[np.ndarray]) -> float:
    if not res:
        return float("nan")
    return 1e3 * float(np.sqrt(np.mean(np.concatenate(res) ** 2)))


def _sse(res: Sequence[np.ndarray]) -> float:
    return float(sum(np.sum(r**2) for r in res))


def effective_samples(res: Sequence[np.ndarray]) -> float:
    """``sum N (1 - rho) / (1 + rho)`` over tests; ``rho`` the lag-1 autocorrelation (at least 0)."""
    total = 0.0
    for r in res:
        r = r - r.mean()
        den = float(np.dot(r, r))
        rho = float(np.dot(r[1:], r[:-1]) / den) if den > 0 else 0.0
        rho = min(max(rho, 0.0), 1.0 - 1e-9)
        total += max(r.size * (1.0 - rho) / (1.0 + rho), 1.0)
    return total


# --------------------------------------------------------------------------
# candidates


class Candidate(eqx.Module):
    """One candidate effect's score.

    Attributes:
        name: the effect's library name.
        summary: what it models, one line.
        score: the relative fall of the held-out RMS error (the fit tests' when there are no
            held-out tests) when the effect is fitted to the residual: 0.3 = 30 % less.
        significant: whether it passes both significance tests (module docstring).
        bic_gain: ``N_eff ln(SSE_before / SSE_after) - k ln N_eff`` on the fit tests.
        n_parameters: ``k``.
        fit_rms_before_mv, fit_rms_after_mv: RMS error (mV) on the fit tests.
        held_rms_before_mv, held_rms_after_mv: on the held-out tests (NaN if none).
        parameters: the fitted effect's parameters in SI units.
        effect: the fitted effect (starting point of :func:`repair`); ``None`` if skipped.
        skipped: why it was not scored (the data cannot identify it), or ``None``.
        model: the model the score was simulated with (base after the linearised step, plus
            the effect); ``None`` if skipped.
        refit_score, refit_bic_gain: for the contenders that :func:`diagnose` confirmed by a
            full joint refit, the relative fall of the held-out RMS and the information
            criterion after it (NaN otherwise); ``significant`` then refers to them.
        ablation_gain: how much worse the refitted model is without the effect (relative
            held-out RMS): the part of the gain the effect itself carries, not the refit of the
            rest.
    """

    name: str = eqx.field(static=True)
    summary: str = eqx.field(static=True)
    score: float
    significant: bool
    bic_gain: float
    n_parameters: int
    fit_rms_before_mv: float
    fit_rms_after_mv: float
    held_rms_before_mv: float
    held_rms_after_mv: float
    parameters: dict = eqx.field(static=True)
    effect: Effect | None
    skipped: str | None = eqx.field(static=True, default=None)
    model: object = None
    refit_score: float = float("nan")
    refit_bic_gain: float = float("nan")
    ablation_gain: float = float("nan")

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("name", "score", "refit_score", "significant", "bic_gain",
                                              "refit_bic_gain", "ablation_gain", "n_parameters",
                                              "fit_rms_before_mv", "fit_rms_after_mv", "held_rms_before_mv",
                                              "held_rms_after_mv", "skipped")}
        out["parameters"] = self.parameters
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in out.items()}


class _Linearisation:
    """What a refit of the model's own parameters could absorb, linearised, on the fit tests.

    ``J`` is the Jacobian of the refinement residuals
    (:func:`lpvjax._response.problem_residuals`) with respect to the relative changes ``d`` of the model's branch and series resistances at the SoC
    nodes (``R -> R (1 + d)``: the over-voltage is linear in the resistances for tests at
    the temperature knots, as fit tests are, so that step is exact up to the small
    smoothness penalties), ``J = U S V^T``.  A candidate effect is fitted to ``P (r - g)``:
    its residual with the part the resistances could absorb projected off (variable
    projection, ``P = I - U U^T``); then the resistances take the matching least-squares
    step.  Time constants are left out (their steps are far from linear: including them
    made the scores worse) and so are effects already in the model; the confirming refit
    (:func:`repair`) frees them all.  One Jacobian serves every candidate.
    """

    def __init__(self, model, fit: list[Test], ocv: OCVTable):
        self.model, self.ocv = model, ocv
        self.base, self.effects = split_model(model)
        self.params = to_params(model, len(fit))
        self.batch = make_batch(fit, ocv, None, False, model)
        spec = RefineParams(False, True, True, False, tuple(jax.tree.map(lambda _: False, e) for e in self.effects))
        free, prob = make_problem(self.params, self.batch, ocv, free_spec=spec)
        self.free_r, self.prob_r = free, prob
        flat, self.unravel = ravel_pytree(free)
        self.flat = flat
        jac = np.asarray(_jacobian(flat, self.unravel, prob))
        u, sv, vt = np.linalg.svd(jac, full_matrices=False)
        keep = sv > 1e-9 * sv[0] if sv.size else sv > 0
        self.u, self.vt, self.sv = jnp.asarray(u[:, keep]), jnp.asarray(vt[keep]), jnp.asarray(sv[keep])

    def fit_effect(self, start: Effect, max_steps: int, project: bool = True):
        """``(effect, resistance step, predicted cost)``: the effect fitted to the projected residual
        (to the raw residual, with a zero step, when not ``project``)."""
        params = eqx.tree_at(lambda p: p.effects, self.params, self.params.effects + (start,))
        free, prob = make_problem(params, self.batch, self.ocv, fit_base=False,
                                  free_effects=[False] * len(self.effects) + [True])
        x, unravel = ravel_pytree(free)
        with single_thread_lapack():
            u = self.u if project else jnp.zeros_like(self.u)  # same shapes: no new compile
            x, cost = _small_lm(lambda v: _projected_normal(v, unravel, prob, u), np.asarray(x), max_steps)
        sol = unravel(jnp.asarray(x))
        fitted = eqx.combine(sol, prob.frozen)
        if not project:
            return fitted.effects[-1], jnp.zeros(self.flat.shape), cost
        w = problem_residuals(sol, prob)
        step = -(self.vt.T @ ((self.u.T @ w) / self.sv))
        return fitted.effects[-1], step, cost

    def model_with(self, effect: Effect, step, fraction: float):
        """The model after ``fraction`` of the resistance step (``R (1 + fraction d)``, at least
        ``R / 10``), with ``effect`` added."""
        factor = jnp.maximum(1.0 + fraction * step, 0.1)
        moved = eqx.combine(self.unravel(self.flat + jnp.log(factor)), self.prob_r.frozen)
        return to_model(eqx.tree_at(lambda p: p.effects, moved, tuple(moved.effects) + (effect,)), self.model)


@eqx.filter_jit
def _jacobian(flat, unravel, prob):
    """Jacobian with respect to relative resistance changes (= with respect to log resistances)."""
    return jax.jacfwd(lambda v: problem_residuals(unravel(v), prob))(flat)


def _project(w, u):
    return w - u @ (u.T @ w)


@eqx.filter_jit
def _projected_normal(flat, unravel, prob, u):
    """``(cost, J^T J, J^T r)`` of the projected residual ``r`` at the effect parameters ``flat``."""

    def res(v):
        return _project(problem_residuals(unravel(v), prob), u)

    r = res(flat)
    jac = jax.jacfwd(res)(flat)
    return r @ r, jac.T @ jac, jac.T @ r


def _small_lm(normal, x: np.ndarray, max_steps: int, rtol: float = 1e-6) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt on the host for a few parameters, over a jitted ``normal(x)``.

    Scoring a candidate effect fits at most a dozen parameters; a host loop around one
    jitted value-and-Jacobian compiles in about a fifth of the time of an
    ``optimistix.least_squares`` solve of the same problem (measured: 2 s against 10 s for
    hysteresis), and every candidate needs its own compile.  Refits of whole models use
    optimistix (:func:`lpvjax.refine`).  Returns ``(x, cost)``; never worse than the start.
    """
    cost, a, g = (np.asarray(t) for t in normal(x))
    mu = 1e-3
    for _ in range(max_steps):
        scale = np.where(np.diag(a) > 0, np.diag(a), 1.0)
        try:
            step = -np.linalg.solve(a + mu * np.diag(scale), g)
        except np.linalg.LinAlgError:
            mu *= 10.0
            continue
        c1, a1, g1 = (np.asarray(t) for t in normal(x + step))
        if np.isfinite(c1) and c1 < cost:
            done = (cost - c1) <= rtol * cost
            x, cost, a, g = x + step, c1, a1, g1
            mu = max(mu / 3.0, 1e-12)
            if done:
                break
        else:
            mu *= 4.0
            if mu > 1e10:
                break
    return x, float(cost)


def _check_enough(fit: list[Test], k: int, name: str) -> None:
    n = sum(t.n_samples for t in fit)
    need = max(500, 50 * k)
    if n < need:
        raise DiagnoseError(
            f"the fit tests hold {n} samples in all; scoring {name!r} ({k} parameters) needs at least {need}. "
            "Add fit tests (or longer ones) before diagnosing."
        )


def score_candidate(
    model,
    name: str,
    fit: list[Test],
    held: list[Test],
    ocv: OCVTable,
    *,
    linear: _Linearisation | None = None,
    base_fit: list[np.ndarray] | None = None,
    base_held: list[np.ndarray] | None = None,
    bic_margin: float = 10.0,
    min_improvement: float = 0.05,
    max_steps: int = 40,
    strict: bool = True,
) -> Candidate:
    """Score effect ``name`` for ``model``: a linearised joint refit on ``fit``, judged on ``held``.

    The effect is fitted from each of its starts to the residual that the model's own
    parameters cannot absorb (:class:`_Linearisation`) and the base takes the matching
    Gauss-Newton step (or half of it); it is also fitted alone to the raw residual; whichever
    of the three fits the fit tests best when simulated gives the score.  Every RMS reported is from simulating that model.  With
    ``strict`` an effect these tests cannot identify is an error, otherwise it comes back
    ``skipped`` with the reason."""
    cls = effect_class(name)
    base, effects = split_model(model)
    if name in [e.name for e in effects]:
        raise DiagnoseError(f"the model already has the effect {name!r}; score another one.")
    probe = cls.starts(base)[0]
    _check_enough(fit, probe.n_parameters, name)
    reason = probe.check_data(fit)
    if reason is not None:
        if strict:
            raise DiagnoseError(f"cannot score {name!r} on these tests: {reason}")
        nan = float("nan")
        return Candidate(name, cls.summary, 0.0, False, nan, probe.n_parameters, nan, nan, nan, nan, {}, None,
                         reason)
    linear = _Linearisation(model, fit, ocv) if linear is None else linear
    base_fit = residuals_v(model, fit, ocv) if base_fit is None else base_fit
    base_held = residuals_v(model, held, ocv) if base_held is None else base_held
    starts = cls.starts(base)
    fitted, step, _ = min((linear.fit_effect(st, max_steps) for st in starts), key=lambda r: r[2])
    alone, _, _ = min((linear.fit_effect(st, max_steps, project=False) for st in starts), key=lambda r: r[2])
    trials = []
    for effect, fraction in ((fitted, 1.0), (fitted, 0.5), (alone, 0.0)):  # with the base step, or alone
        cand = linear.model_with(effect, step, fraction)
        res = residuals_v(cand, fit, ocv)
        if np.isfinite(sse := _sse(res)):
            trials.append((sse, fraction, cand, res))
    if not trials:
        nan = float("nan")
        return Candidate(name, cls.summary, -np.inf, False, nan, probe.n_parameters, _rms_mv(base_fit), nan,
                         _rms_mv(base_held), nan, {}, None, "its fit diverged (non-finite simulation)")
    sse1, _, ext, after_fit = min(trials, key=lambda x: x[0])
    after_held = residuals_v(ext, held, ocv)
    sse0 = _sse(base_fit)
    n_eff = effective_samples(base_fit)
    k = fitted.n_parameters
    bic = n_eff * float(np.log(sse0 / max(sse1, 1e-300))) - k * float(np.log(n_eff))
    fit0, fit1 = _rms_mv(base_fit), _rms_mv(after_fit)
    held0, held1 = _rms_mv(base_held), _rms_mv(after_held)
    score = 1.0 - (held1 / held0 if held else fit1 / fit0)
    score = score if np.isfinite(score) else -np.inf
    significant = bool(bic > bic_margin and score >= min_improvement)
    added = ext.effects[-1]
    return Candidate(name, cls.summary, float(score), significant, float(bic), int(k), fit0, fit1, held0, held1,
                     added.physical(), added, model=ext)


# --------------------------------------------------------------------------
# diagnosis


class Diagnosis(eqx.Module):
    """What :func:`diagnose` found.

    Attributes:
        best: the name of the effect that explains most of the residual among the significant
            ones, or ``"none"``.
        candidates: every candidate, best score first (skipped ones last).
        localisation: where the residual lives (:class:`lpvjax.localise.Localisation`).
        fit_rms_mv, held_rms_mv: the model's RMS error (mV) on the fit and held-out tests.
        fit_sources, held_sources: which tests were used for what.
        repairs: the full joint refits of the contenders (:class:`Repair`), best first.
    """

    best: str = eqx.field(static=True)
    candidates: tuple[Candidate, ...]
    localisation: object
    fit_rms_mv: float
    held_rms_mv: float
    fit_sources: tuple[str, ...] = eqx.field(static=True)
    held_sources: tuple[str, ...] = eqx.field(static=True)
    repairs: tuple = ()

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
        lines = [self.localisation.format(), "",
                 (f"candidate effects (fitted to the residual of the fit tests ({len(self.fit_sources)}), judged on "
                  f"the held-out tests ({len(self.held_sources)})):")]
        head = ["effect", "score", "refit", "BIC gain", "k", "fit RMS/mV", "held-out RMS/mV", "significant"]
        rows = []
        for c in self.candidates:
            if c.skipped:
                rows.append([c.name, "-", "-", "-", str(c.n_parameters), "-", "-", "skipped (below)"])
                continue
            rows.append([c.name, f"{c.score:+.3f}", "-" if not np.isfinite(c.refit_score) else f"{c.refit_score:+.3f}",
                         f"{c.bic_gain:.1f}", str(c.n_parameters),
                         f"{c.fit_rms_before_mv:.3f} -> {c.fit_rms_after_mv:.3f}",
                         "-" if not np.isfinite(c.held_rms_before_mv)
                         else f"{c.held_rms_before_mv:.3f} -> {c.held_rms_after_mv:.3f}",
                         "yes" if c.significant else "no"])
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        for r in [head, ["-" * w for w in widths], *rows]:
            lines.append("  ".join(x.ljust(w) for x, w in zip(r, widths)))
        lines += [f"skipped {c.name}: {c.skipped}" for c in self.candidates if c.skipped]
        lines.append("score: linearised refit (variable projection); refit: full joint refit of the contenders")
        lines.append(f"named: {self.best}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"best": self.best, "fit_rms_mv": self.fit_rms_mv,
                "held_rms_mv": self.held_rms_mv if np.isfinite(self.held_rms_mv) else None,
                "candidates": [c.to_dict() for c in self.candidates],
                "localisation": self.localisation.to_dict()}

    def figure(self):
        """The localisation figure (:func:`lpvjax.plots.discrepancy_report`)."""
        from .plots import discrepancy_report

        return discrepancy_report(self.localisation)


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
        bic_margin, min_improvement: the significance thresholds (module docstring).
        max_steps: Levenberg-Marquardt steps per candidate fit.
        confirm, confirm_ratio, refit_steps: the candidates with a positive linearised score
            and information criterion whose score is at least ``confirm_ratio`` of the best
            (at most ``confirm`` of them) are confirmed by a full joint refit (:func:`repair`,
            ``refit_steps`` LM steps); of those significant after it (module docstring), the
            one with the lowest held-out RMS is named.  Effects that mimic each other in the
            linearised score are told apart here.  ``confirm=0`` names by the linearised
            criteria alone (fast, less reliable).
        refit_options: the settings of those confirming refits (default
            :data:`REPAIR_OPTIONS`); ``refit_steps`` (default 60) overrides its ``max_steps``.
    """
    tests, _ = trim_knees(list(tests), ocv)  # the end-of-discharge knee is outside every candidate
    fit, held = split_tests(tests)
    if not fit:
        raise DiagnoseError("diagnose: no fit tests (role 'fit'); the candidates are fitted on them.")
    _check_match(model, fit + held)
    _, effects = split_model(model)
    strict = candidates is not None
    if candidates is None:
        candidates = [n for n in DEFAULT_CANDIDATES if n not in [e.name for e in effects]]
    for n in candidates:
        effect_class(n)  # unknown names fail before any work
    base_fit, base_held = residuals_v(model, fit, ocv), residuals_v(model, held, ocv)
    from .localise import localise

    loc = localise(_records(fit + held, base_fit + base_held))
    linear = _Linearisation(model, fit, ocv)
    scored = [score_candidate(model, n, fit, held, ocv, linear=linear, base_fit=base_fit, base_held=base_held,
                              bic_margin=bic_margin, min_improvement=min_improvement, max_steps=max_steps,
                              strict=strict) for n in candidates]
    scored.sort(key=lambda c: (c.skipped is not None, -c.score))
    if confirm <= 0:  # no confirmation: the linearised criteria decide
        best = next((c.name for c in scored if c.significant), "none")
        return Diagnosis(best, tuple(scored), loc, _rms_mv(base_fit), _rms_mv(base_held),
                         tuple(t.source for t in fit), tuple(t.source for t in held))
    promising = [c for c in scored if c.score > 0 and c.bic_gain > bic_margin]
    contenders = [c for c in promising if c.score >= confirm_ratio * promising[0].score][:confirm]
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
        ablated = _rms_mv(residuals_v(without, held if held else fit, ocv))
        own = 1.0 - r.rms_after_mv / ablated
        k = [x.name for x in scored].index(c.name)
        scored[k] = dataclasses.replace(scored[k], refit_score=float(gain), refit_bic_gain=float(bic),
                                        ablation_gain=float(own),
                                        significant=bool(gain >= min_improvement and bic > bic_margin
                                                         and own >= min_improvement))
    confirmed = sorted((c for c in scored if c.significant), key=lambda c: -c.refit_score)
    best = confirmed[0].name if confirmed else "none"
    repairs.sort(key=lambda r: r.rms_after_mv)
    return Diagnosis(best, tuple(scored), loc, _rms_mv(base_fit), _rms_mv(base_held),
                     tuple(t.source for t in fit), tuple(t.source for t in held), tuple(repairs))


# --------------------------------------------------------------------------
# repair


class Repair(eqx.Module):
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
    """

    model: object
    effect: str = eqx.field(static=True)
    parameters: dict = eqx.field(static=True)
    status: Status = eqx.field(static=True)
    message: str = eqx.field(static=True)
    fit_rms_before_mv: float
    fit_rms_after_mv: float
    held_rms_before_mv: float
    held_rms_after_mv: float
    per_test: tuple = eqx.field(static=True)
    residual_before_v: tuple
    residual_after_v: tuple
    time_s: tuple
    sources: tuple[str, ...] = eqx.field(static=True)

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
            refit always keeps the model's temperature interpolation.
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
    return Repair(repaired, start.name, added.physical(), r.status, r.message, _rms_mv(before[:nf]), _rms_mv(after[:nf]),
                  _rms_mv(before[nf:]), _rms_mv(after[nf:]), per_test, tuple(before), tuple(after),
                  tuple(t.time_s for t in fit + held), tuple(t.source for t in fit + held))


# --------------------------------------------------------------------------
# the loop


class Workflow(eqx.Module):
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
    stopped: str = eqx.field(static=True)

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
                        "parameters": r.parameters, "status": r.message})
        return out

    def format(self) -> str:
        parts = []
        for k, d in enumerate(self.diagnoses):
            parts.append(f"=== round {k + 1}\n{d.format()}")
            if k < len(self.repairs):
                parts.append(self.repairs[k].format())
        parts.append(f"stopped: {self.stopped}")
        return "\n\n".join(parts)


def find_effects(
    model,
    tests: Sequence[Test],
    ocv: OCVTable,
    *,
    max_rounds: int = 3,
    candidates: Sequence[str] | None = None,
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
    (default 60) overrides its step budget.
    """
    opt = options or REPAIR_OPTIONS
    opt = opt if max_steps is None else opt.with_(max_steps=max_steps)
    say = progress or (lambda msg: None)
    diagnoses, repairs = [], []
    stopped = f"round limit ({max_rounds}) reached"
    for k in range(max_rounds):
        _, effects = split_model(model)
        names = [n for n in (candidates or DEFAULT_CANDIDATES) if n not in [e.name for e in effects]]
        if not names:
            stopped = "every candidate effect is in the model"
            break
        if k == 0 and first is not None:
            d = first
        else:
            say(f"round {k + 1}: scoring {len(names)} candidate effects ...")
            d = diagnose(model, tests, ocv, candidates=names if candidates is not None else None,
                         bic_margin=bic_margin, min_improvement=min_improvement)
        diagnoses.append(d)
        if d.best == "none":
            stopped = "no significant effect left"
            break
        say(f"round {k + 1}: {d.best} (score {d.candidate(d.best).score:.3f}); refitting jointly ...")
        r = repair(model, tests, ocv, d.best, diagnosis=d, options=opt)
        if not r.rms_after_mv < r.rms_before_mv:
            stopped = (f"adding {d.best} did not lower the RMS error after the joint refit "
                       f"({r.rms_before_mv:.3f} -> {r.rms_after_mv:.3f} mV; {r.message}); kept the model without it")
            break
        repairs.append(r)
        model = r.model
    return Workflow(model, tuple(diagnoses), tuple(repairs), stopped)

