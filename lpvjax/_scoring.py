"""Scoring machinery of the discrepancy workflow (:mod:`lpvjax.diagnose`).

The residuals of a model on its tests, the effective sample count behind the
information criterion, and the linearised joint refit of one candidate effect
(variable projection, :class:`_Linearisation`, solved by the small host-side
Levenberg-Marquardt loop :func:`_small_lm`), summed up in :func:`score_candidate`
as a :class:`Candidate`.  The significance rules are described in
:mod:`lpvjax.diagnose`, which holds the workflow (:func:`~lpvjax.diagnose.diagnose`,
:func:`~lpvjax.diagnose.repair`, :func:`~lpvjax.diagnose.find_effects`) and
re-exports what it uses from here.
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
from ._normal import value_and_jacfwd
from ._stats import effective_samples as effective_samples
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
from .effects import Effect, ExtendedModel, effect_class, split_model
from .errors import DiagnoseError
from .ocv import OCVTable
from .simulate import PAD_MULTIPLE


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


def residuals_split(model, fit: Sequence[Test], held: Sequence[Test], ocv: OCVTable):
    """``(fit residuals, held-out residuals)`` (V) from one simulation of ``fit + held``.

    The workflow simulates fit and held-out tests together, so that every model it scores
    compiles one program (one batch shape), not one per set of tests."""
    res = residuals_v(model, list(fit) + list(held), ocv)
    return res[: len(fit)], res[len(fit):]


def _rms_mv(res: Sequence[np.ndarray]) -> float:
    if not res:
        return float("nan")
    return 1e3 * float(np.sqrt(np.mean(np.concatenate(res) ** 2)))


def _sse(res: Sequence[np.ndarray]) -> float:
    return float(sum(np.sum(r**2) for r in res))


# --------------------------------------------------------------------------
# candidates


@dataclasses.dataclass(frozen=True, kw_only=True)
class Candidate:
    """One candidate effect's score.

    Attributes:
        name: the effect's library name.
        summary: what it models, one line.
        score: the relative fall of the held-out RMS error (the fit tests' when there are no
            held-out tests) when the effect is fitted to the residual: 0.3 = 30 % less, measured
            against the model refitted without the effect (``base_step`` of its own linearised
            resistance step), so that it counts the effect's gain alone.
        significant: whether it passes both significance tests (module docstring).
        bic_gain: ``N_eff ln(SSE_before / SSE_after) - k ln N_eff`` on the fit tests.
        n_parameters: ``k``.
        fit_rms_before_mv, fit_rms_after_mv: RMS error (mV) on the fit tests, before (the
            model refitted without the effect: ``base_step`` of its own resistance step) and
            after (with the effect).
        held_rms_before_mv, held_rms_after_mv: on the held-out tests (NaN if none).
        base_step: the share (0, 0.5 or 1) of the resistances' own linearised step that,
            without the effect, fits the fit tests best: the reference of the score.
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
        implausible: why the fitted parameters are physically implausible
            (:meth:`~lpvjax.effects.Effect.implausible`, or a temperature slope of the rested
            voltage that the tests' opening rests refute), or ``None``; an implausible candidate
            is never significant.
        rest_evidence: what the tests' opening rests (:mod:`lpvjax.rests`) say of an effect that
            changes the rested voltage with temperature, or ``None``.
        measured_at_rest: whether those rests show the effect (a significant slope that the
            fitted effect reproduces): :func:`lpvjax.diagnose` then asks of its refit only that
            it lowers the held-out error, and names it before the effects inferred from the
            dynamics alone.
    """

    name: str
    summary: str
    score: float
    significant: bool
    bic_gain: float
    n_parameters: int
    fit_rms_before_mv: float
    fit_rms_after_mv: float
    held_rms_before_mv: float
    held_rms_after_mv: float
    parameters: dict
    effect: Effect | None
    skipped: str | None = None
    base_step: float = 0.0
    model: object = None
    refit_score: float = float("nan")
    refit_bic_gain: float = float("nan")
    ablation_gain: float = float("nan")
    implausible: str | None = None
    rest_evidence: str | None = None
    measured_at_rest: bool = False

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("name", "score", "refit_score", "significant", "bic_gain",
                                              "refit_bic_gain", "ablation_gain", "n_parameters",
                                              "fit_rms_before_mv", "fit_rms_after_mv", "held_rms_before_mv",
                                              "held_rms_after_mv", "base_step", "skipped", "implausible",
                                              "rest_evidence", "measured_at_rest")}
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
        # host algebra in numpy: each eager jax op would compile a program for its shapes
        self.flat = np.asarray(flat)
        jac = np.asarray(_jacobian(flat, self.unravel, prob))
        u, sv, vt = np.linalg.svd(jac, full_matrices=False)
        keep = sv > 1e-9 * sv[0] if sv.size else sv > 0
        self.u, self.vt, self.sv = u[:, keep], vt[keep], sv[keep]
        self._baselines: dict | None = None  # :meth:`baselines`, on first call
        self._own: np.ndarray | None = None  # :meth:`own_step`, on first call

    def fit_effect(self, start: Effect, max_steps: int, project: bool = True, base: RefineParams | None = None):
        """``(effect, resistance step, predicted cost)``: the effect fitted to the projected residual
        (to the raw residual, with a zero step, when not ``project``).  ``base`` (only without
        ``project``): the parameters to fit it on top of (default the model's own, e.g.
        :meth:`moved` for the model after a share of its own step)."""
        if base is not None and project:
            raise DiagnoseError("fit_effect: a moved base has no projection of its own; pass project=False.")
        base = self.params if base is None else base
        params = eqx.tree_at(lambda p: p.effects, base, base.effects + (start,))
        free, prob = make_problem(params, self.batch, self.ocv, fit_base=False,
                                  free_effects=[False] * len(self.effects) + [True])
        x, unravel = ravel_pytree(free)
        with single_thread_lapack():
            u = self.u if project else np.zeros_like(self.u)  # same shapes: no new compile
            x, cost, (uw,) = _small_lm(lambda v: _projected_normal(v, unravel, prob, u), np.asarray(x), max_steps)
        fitted = eqx.combine(unravel(jnp.asarray(x)), prob.frozen)
        if not project:
            return fitted.effects[-1], np.zeros(self.flat.shape), cost
        step = -(self.vt.T @ (np.asarray(uw) / self.sv))
        return fitted.effects[-1], step, cost

    def moved(self, step, fraction: float) -> RefineParams:
        """The parameters after ``fraction`` of the resistance step (``R (1 + fraction d)``, at
        least ``R / 10``)."""
        factor = np.maximum(1.0 + fraction * np.asarray(step), 0.1)
        return eqx.combine(self.unravel(self.flat + np.log(factor)), self.prob_r.frozen)

    def model_with(self, effect: Effect | None, step, fraction: float):
        """The model after ``fraction`` of the resistance step (:meth:`moved`), with ``effect`` added
        (none when ``None``)."""
        moved = self.moved(step, fraction)
        if effect is not None:
            moved = eqx.tree_at(lambda p: p.effects, moved, tuple(moved.effects) + (effect,))
        return to_model(moved, self.model)

    def own_step(self):
        """The resistances' own Gauss-Newton step on the base residual, with no effect added:
        ``d = -V S^-1 U^T w`` (``w`` the refinement residual at the model); computed once."""
        if self._own is None:
            w = np.asarray(_residuals(self.flat, self.unravel, self.prob_r))
            self._own = -(self.vt.T @ ((self.u.T @ w) / self.sv))
        return self._own

    def baselines(self, fit: Sequence[Test], held: Sequence[Test], base_fit, base_held) -> dict:
        """``{fraction: (fit residuals, held-out residuals)}`` of the model after ``fraction`` of its
        own step (:meth:`own_step`) and no effect, for fractions 0, 0.5 and 1: what each of a
        candidate's trials must beat, so that a score counts the effect's gain and not that of
        the refit of the resistances which comes with it.  Computed once, on first call."""
        if self._baselines is None:
            step = self.own_step()
            out = {0.0: (list(base_fit), list(base_held))}
            for fraction in (1.0, 0.5):
                out[fraction] = residuals_split(self.model_with(None, step, fraction), fit, held, self.ocv)
            self._baselines = out
        return self._baselines


@eqx.filter_jit
def _residuals(flat, unravel, prob):
    """The refinement residuals at ``flat`` (compiled: called eagerly, every op would compile)."""
    return problem_residuals(unravel(flat), prob)


@eqx.filter_jit
def _jacobian(flat, unravel, prob):
    """Jacobian with respect to relative resistance changes (= with respect to log resistances)."""
    return jax.jacfwd(lambda v: problem_residuals(unravel(v), prob))(flat)


@eqx.filter_jit
def _projected_normal(flat, unravel, prob, u):
    """``(cost, J^T J, J^T r, U^T w)`` of the projected residual ``r = P w = w - U U^T w`` at the
    effect parameters ``flat`` (``w`` the unprojected residual: ``U^T w`` gives the resistance
    step).

    ``P`` is an orthogonal projector, so ``r.r = w.w - |U^T w|^2``, ``J^T J = G^T G - (U^T G)^T
    (U^T G)`` and ``J^T r = G^T w - (U^T G)^T U^T w`` with ``G`` the unprojected Jacobian: one
    pass over ``U`` (samples x rank, hundreds of MB on a multi-temperature campaign) instead of
    one per tangent."""

    w, jac = value_and_jacfwd(lambda v: problem_residuals(unravel(v), prob), flat)
    # an effect's own prior residuals (:meth:`~lpvjax.effects.Effect.soc_smoothness`) come last and
    # do not depend on the resistances (zero rows of ``U``): ``U`` spans the first rows only
    nu = u.shape[0]
    proj = u.T @ jnp.concatenate([w[:nu, None], jac[:nu]], axis=1)
    uw, uj = proj[:, 0], proj[:, 1:]
    cost = jnp.maximum(w @ w - uw @ uw, 0.0)
    return cost, jac.T @ jac - uj.T @ uj, jac.T @ w - uj.T @ uw, uw


def _small_lm(normal, x: np.ndarray, max_steps: int, rtol: float = 1e-6) -> tuple[np.ndarray, float, tuple]:
    """Levenberg-Marquardt on the host for a few parameters, over a jitted ``normal(x)``
    that returns ``(cost, J^T J, J^T r, *extra)``.

    Scoring a candidate effect fits at most a dozen parameters; a host loop around one
    jitted value-and-Jacobian compiles in about a fifth of the time of an
    ``optimistix.least_squares`` solve of the same problem (measured: 2 s against 10 s for
    hysteresis), and every candidate needs its own compile.  Refits of whole models use
    optimistix (:func:`lpvjax.refine`).  Returns ``(x, cost, extra at x)``; never worse than
    the start.
    """
    cost, a, g, *extra = (np.asarray(t) for t in normal(x))
    mu = 1e-3
    for _ in range(max_steps):
        scale = np.where(np.diag(a) > 0, np.diag(a), 1.0)
        try:
            step = -np.linalg.solve(a + mu * np.diag(scale), g)
        except np.linalg.LinAlgError:
            mu *= 10.0
            continue
        c1, a1, g1, *extra1 = (np.asarray(t) for t in normal(x + step))
        if np.isfinite(c1) and c1 < cost:
            done = (cost - c1) <= rtol * cost
            x, cost, a, g, extra = x + step, c1, a1, g1, extra1
            mu = max(mu / 3.0, 1e-12)
            if done:
                break
        else:
            mu *= 4.0
            if mu > 1e10:
                break
    return x, float(cost), tuple(extra)


def _nan_last(x: float) -> float:
    return x if np.isfinite(x) else np.inf


def _check_enough(fit: list[Test], k: int, name: str) -> None:
    n = sum(t.n_samples for t in fit)
    need = max(500, 50 * k)
    if n < need:
        raise DiagnoseError(
            f"the fit tests hold {n} samples in all; scoring {name!r} ({k} parameters) needs at least {need}. "
            "Add fit tests (or longer ones) before diagnosing."
        )


def _checked(model, name: str, fit: list[Test], strict: bool):
    """``(class, base, effects, skipped)`` of candidate ``name`` for ``model``: the checks both
    scorings share (not yet in the model, enough samples, identifiable by ``fit``).  ``skipped``
    is the :class:`Candidate` that says why the data cannot identify it (an error with
    ``strict``), else ``None``."""
    cls = effect_class(name)
    base, effects = split_model(model)
    if name in [e.name for e in effects]:
        raise DiagnoseError(f"the model already has the effect {name!r}; score another one.")
    probe = cls.starts(base)[0]
    _check_enough(fit, probe.n_parameters, name)
    reason = probe.check_data(fit)
    if reason is None:
        return cls, base, effects, None
    if strict:
        raise DiagnoseError(f"cannot score {name!r} on these tests: {reason}")
    nan = float("nan")
    return cls, base, effects, Candidate(name=name, summary=cls.summary, score=0.0, significant=False, bic_gain=nan,
                                         n_parameters=probe.n_parameters, fit_rms_before_mv=nan,
                                         fit_rms_after_mv=nan, held_rms_before_mv=nan, held_rms_after_mv=nan,
                                         parameters={}, effect=None, skipped=reason)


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
    Gauss-Newton step (or half of it).  The reference is the best the model reaches *without*
    the effect, after none, half or all of its own resistance step
    (:meth:`_Linearisation.baselines`, the one that fits the fit tests best): the
    resistances' step alone lowers the error of a model that was never refined, and that gain
    is not the effect's.  The effect is also fitted alone on top of that reference (the
    model held there), a nested trial: from a start that adds nothing its fit error is never
    above the reference's, so a linearised step that overshoots cannot hide an effect the data
    show.  Of the
    three trials, the one that fits the fit tests best when simulated is compared with the
    reference; that comparison gives the information criterion and the score.  Every RMS reported is from
    simulating those models.  With
    ``strict`` an effect these tests cannot identify is an error, otherwise it comes back
    ``skipped`` with the reason."""
    cls, base, _, skipped = _checked(model, name, fit, strict)
    if skipped is not None:
        return skipped
    linear = _Linearisation(model, fit, ocv) if linear is None else linear
    if base_fit is None or base_held is None:
        base_fit, base_held = residuals_split(model, fit, held, ocv)
    starts = cls.starts(base)
    fitted, step, _ = min((linear.fit_effect(st, max_steps) for st in starts), key=lambda r: r[2])
    # what the model reaches without the effect: the best fit of its own steps (no share, half, all)
    ref_fraction, (ref_fit, ref_held) = min(linear.baselines(fit, held, base_fit, base_held).items(),
                                            key=lambda kv: _nan_last(_sse(kv[1][0])))
    ref = _sse(ref_fit)
    # the effect fitted alone on top of that reference: a nested trial, so from a start that adds
    # nothing (the entropic term's zeros, no SoC drift) its fit error is never above the reference's
    own = linear.own_step()
    on_ref = linear.moved(own, ref_fraction)
    alone, _, _ = min((linear.fit_effect(st, max_steps, project=False, base=on_ref) for st in starts),
                      key=lambda r: r[2])
    trials = []
    for effect, stp, fraction in ((fitted, step, 1.0), (fitted, step, 0.5), (alone, own, ref_fraction)):
        cand = linear.model_with(effect, stp, fraction)
        res, res_held = residuals_split(cand, fit, held, ocv)
        if np.isfinite(sse := _sse(res)):
            trials.append((sse, fraction, cand, res, res_held))
    if not trials or not np.isfinite(ref):
        nan = float("nan")
        return Candidate(name=name, summary=cls.summary, score=-np.inf, significant=False, bic_gain=nan,
                         n_parameters=starts[0].n_parameters, fit_rms_before_mv=_rms_mv(base_fit),
                         fit_rms_after_mv=nan, held_rms_before_mv=_rms_mv(base_held), held_rms_after_mv=nan,
                         parameters={}, effect=None, skipped="its fit diverged (non-finite simulation)")
    sse1, _, ext, after_fit, after_held = min(trials, key=lambda x: x[0])
    gain = float(np.log(max(ref, 1e-300) / max(sse1, 1e-300)))  # the effect's own gain
    n_eff = effective_samples(base_fit)
    k = fitted.n_parameters
    bic = n_eff * gain - k * float(np.log(n_eff))
    fit0, fit1 = _rms_mv(ref_fit), _rms_mv(after_fit)
    held0, held1 = _rms_mv(ref_held), _rms_mv(after_held)
    score = 1.0 - (held1 / held0 if held else fit1 / fit0)
    score = score if np.isfinite(score) else -np.inf
    added = ext.effects[-1]
    why = added.implausible()
    significant = bool(bic > bic_margin and score >= min_improvement and why is None)
    return Candidate(name=name, summary=cls.summary, score=float(score), significant=significant,
                     bic_gain=float(bic), n_parameters=int(k), fit_rms_before_mv=fit0, fit_rms_after_mv=fit1,
                     held_rms_before_mv=held0, held_rms_after_mv=held1, base_step=float(ref_fraction),
                     parameters=added.physical(), effect=added, model=ext, implausible=why)


def unscored_candidate(
    model,
    name: str,
    fit: list[Test],
    held: list[Test],
    ocv: OCVTable,
    *,
    base_fit: list[np.ndarray] | None = None,
    base_held: list[np.ndarray] | None = None,
    strict: bool = True,
) -> Candidate:
    """Effect ``name`` at its best start (by the simulated fit error), not scored: for an effect
    that :func:`lpvjax.diagnose.diagnose` confirms by a full joint refit whatever its linearised
    score (``Effect.confirm_always``), so that the linearised fits, which cannot see its gain,
    are not paid for.  ``score``, ``bic_gain`` and the RMS figures after are NaN (the refit gives them).
    ``strict`` as in :func:`score_candidate`."""
    cls, base, effects, skipped = _checked(model, name, fit, strict)
    if skipped is not None:
        return skipped
    nan = float("nan")
    if base_fit is None or base_held is None:
        base_fit, base_held = residuals_split(model, fit, held, ocv)
    trials = []
    for st in cls.starts(base):
        ext = ExtendedModel(base, effects + (st,))
        res, res_held = residuals_split(ext, fit, held, ocv)
        trials.append((_nan_last(_sse(res)), len(trials), ext, res, res_held))
    ext = min(trials, key=lambda x: x[:2])[2]
    added = ext.effects[-1]
    return Candidate(name=name, summary=cls.summary, score=nan, significant=False, bic_gain=nan,
                     n_parameters=int(added.n_parameters), fit_rms_before_mv=_rms_mv(base_fit),
                     fit_rms_after_mv=nan, held_rms_before_mv=_rms_mv(base_held), held_rms_after_mv=nan,
                     parameters=added.physical(), effect=added, model=ext, implausible=added.implausible())
