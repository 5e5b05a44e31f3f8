"""Butler-Volmer series resistance identified with the subspace model, before any refinement.

An LPV model is linear in current, an electrochemical cell is not: its
charge-transfer over-voltage grows less than linearly with current (Butler-Volmer
kinetics), so a model fitted on 1-2 C steps over-predicts the drop of a 3 C
pulse.  The library effect ``current_dependent_resistance``
(:class:`lpvjax.effects.ButlerVolmer`) models it: a part ``f`` of the series
resistance ``R0`` follows ``b asinh(f R0 i / b)``, ``b = R_gas T / (alpha F)``.

For a given ``f`` and known ``R0(z, dir)`` that drop is ``R0`` times an
effective current (:func:`effective_current`)

    ``i_eff = (1 - f) i + (b / R0) asinh(f R0 i / b)``,

so the standard-form fit of :func:`lpvjax.physical.fit_standard_form` stays a
linear least squares in ``B`` and ``D`` with ``i_eff`` in place of ``i`` in the
feed-through alone.  ``R0`` is what that fit returns; a few fixed-point passes
make the two agree.  ``f`` is chosen per temperature on a grid, by the squared
error of that temperature's fit tests (the charge-transfer share of R0 changes
with temperature), and the fractions are kept only where, together, they pass
the Bayesian information criterion against ``f = 0`` (the plain LPV model) and
lower the fit RMS by at least :data:`MIN_GAIN`; otherwise the plain model stands
and the report says why.  Data from an equivalent circuit linear in current
therefore keep the plain model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from ._constants import FARADAY, KELVIN, R_GAS
from ._lti import lti_outputs
from .errors import LpvjaxError
from .isothermal import IsothermalModel, Prepared
from .physical import BranchNormals, branch_normals, fit_standard_form
from .scheduling import scheduling_input, spline_design

#: Fractions ``f`` of R0 tried (a grid: the summed error is cheap to evaluate, and smooth in f).
FRACTIONS = (0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99)
#: Fixed-point passes between the effective current and the fitted R0.
PASSES = 3
#: Smallest relative fall of the fit RMS for which the effect is kept.
MIN_GAIN = 0.01
#: The effect's transfer coefficient (fixed, see :class:`lpvjax.effects.ButlerVolmer`).
ALPHA = 0.5


def effective_current(current_a: np.ndarray, r0_ohm: np.ndarray, fraction: float, temperature_c: float,
                      alpha: float = ALPHA) -> np.ndarray:
    """``i_eff`` (A) with ``R0 i_eff = (1 - f) R0 i + b asinh(f R0 i / b)``, ``b = R T / (alpha F)``.

    ``current_a`` and ``r0_ohm`` are per sample (A, positive on discharge; ohm, > 0).
    """
    _check_fraction(fraction, "effective_current: fraction")
    i = np.asarray(current_a, np.float64)
    if fraction == 0.0:
        return i
    b = R_GAS * (temperature_c + KELVIN) / (alpha * FARADAY)
    g = fraction * np.asarray(r0_ohm, np.float64) / b  # 1/A
    return (1.0 - fraction) * i + fraction * np.arcsinh(g * i) / g


def _check_fraction(f, what: str) -> None:
    if not (isinstance(f, (int, float, np.floating)) and 0.0 <= float(f) < 1.0):
        raise LpvjaxError(f"{what} = {f!r}: give a fraction of R0 in [0, 1) (0: no Butler-Volmer part).")


def _r0(model: IsothermalModel, design: np.ndarray, current: np.ndarray) -> np.ndarray:
    """``R0`` (ohm) of ``model`` at each sample, from its spline design rows and current direction
    (discharge at zero current)."""
    s1 = design.shape[1]
    d = np.asarray(model.D, np.float64)[0]
    return np.where(current < 0.0, -(design @ d[:s1]), -(design @ d[s1:]))


def _effective_mu(model: IsothermalModel, z: np.ndarray, design: np.ndarray, current: np.ndarray,
                  fraction: float) -> np.ndarray:
    """The scheduling input of the effective current of ``model``'s R0 (``design`` = ``spline_design(z)``)."""
    r0 = np.maximum(_r0(model, design, current), 1e-9)
    return scheduling_input(effective_current(current, r0, fraction, model.temperature_c), z, model.knots)


@dataclasses.dataclass(frozen=True)
class _Test:
    """What every refit of one prepared test reuses: its signals, spline design and the normal-equation
    blocks of its branch regressors (:func:`lpvjax.physical.branch_normals`)."""

    mu: np.ndarray
    y: np.ndarray
    z: np.ndarray
    current: np.ndarray
    design: np.ndarray
    normals: BranchNormals

    @classmethod
    def of(cls, p: Prepared, model: IsothermalModel, normals: BranchNormals | None = None) -> _Test:
        """``normals``: the test's branch blocks if the caller has them (on ``model``'s knots and poles)."""
        if normals is None:
            normals = branch_normals(p.mu, p.y, np.real(np.diag(model.A)))
        elif normals.phi_b.shape != (p.y.size, model.order * p.mu.shape[1]):
            raise LpvjaxError(f"identify_kinetics: normals of shape {normals.phi_b.shape} do not match a test of "
                              f"{p.y.size} samples, {p.mu.shape[1]} channels and order {model.order}; give the "
                              "blocks formed on the model's knots and poles, or none.")
        return cls(p.mu, p.y, p.z, np.asarray(p.test.current_a, np.float64), spline_design(p.z, model.knots), normals)


def feedthrough_input(p: Prepared, model: IsothermalModel, fraction: float) -> np.ndarray:
    """The scheduling input of the feed-through (N, 2(s+1)): ``mu`` of the effective current of ``model``'s R0."""
    return _effective_mu(model, p.z, spline_design(p.z, model.knots), np.asarray(p.test.current_a, np.float64), fraction)


def rms_mv(data: Sequence[Prepared], model: IsothermalModel, fraction: float) -> np.ndarray:
    """Open-loop RMS error (mV) of each test from a zero state, part ``fraction`` of R0 Butler-Volmer."""
    sims = lti_outputs(model.A, model.B, model.C, np.zeros_like(model.D), [p.mu for p in data])
    out = []
    for y, p in zip(sims, data):
        pred = y[:, 0] + feedthrough_input(p, model, fraction) @ model.D[0]
        out.append(1e3 * np.sqrt(np.mean((pred - p.y) ** 2)))
    return np.array(out)


@dataclasses.dataclass(frozen=True)
class IsothermalKinetics:
    """The standard-form refit at one temperature for one fraction ``f``.

    Attributes:
        model: the isothermal model with ``B`` and ``D`` refitted on the effective current.
        sse: squared error (V^2) of its fit tests, initial states free.
        moved: the positivity bound's report (see :func:`lpvjax.physical.fit_standard_form`).
    """

    model: IsothermalModel
    sse: float
    moved: tuple[str, ...]


def fit_isothermal(data: Sequence[Prepared], model: IsothermalModel, fraction: float,
                   passes: int = PASSES) -> IsothermalKinetics:
    """Refit ``B`` and ``D`` of the diagonal standard-form ``model`` with part ``fraction`` of R0 Butler-Volmer.

    ``data`` are the prepared fit tests ``model`` was identified on (same knots and period);
    the time constants stay.  ``fraction = 0`` is the plain fit.
    """
    return _fit(model, [_Test.of(p, model) for p in data], fraction, passes)


def _fit(model: IsothermalModel, tests: Sequence[_Test], fraction: float, passes: int = PASSES) -> IsothermalKinetics:
    lam = np.real(np.diag(model.A))
    knots = np.asarray(model.knots)
    current = model  # the R0 inside the effective current: the last pass's
    fit = None
    for _ in range(passes if fraction > 0 else 1):
        fit = fit_standard_form([(t.mu, t.y) for t in tests], lam, knots, normals=[t.normals for t in tests],
                                feedthrough=[_effective_mu(current, t.z, t.design, t.current, fraction) for t in tests])
        current = dataclasses.replace(model, B=fit.B, D=fit.D)
    assert fit is not None
    if fraction > 0:  # the positivity bound's report is this fit's, not the linear one's
        notes = tuple(n for n in model.notes if not n.startswith("positive resistances:"))
        current = dataclasses.replace(current, notes=notes + tuple(f"positive resistances: {x}" for x in fit.moved))
    return IsothermalKinetics(current, fit.sse, fit.moved)


@dataclasses.dataclass(frozen=True)
class KineticsFit:
    """The campaign's choice of Butler-Volmer fractions (:func:`identify_kinetics`).

    Attributes:
        fractions: the fraction ``f`` of R0 at each temperature (degC); all 0 when the plain
            LPV model stands.
        models: the isothermal models for that choice, by temperature.
        rms_mv: fit RMS (mV, initial states free) of each fraction tried, ``{T: {f: rms}}``,
            0 included.
        bic_gain: ``N ln(SSE_0 / SSE_f) - k ln N`` of the best fractions (``k`` of them, one per
            temperature that has one; > 0 passes).
        report: what was chosen and why, in one line.
    """

    fractions: dict[float, float]
    models: dict[float, IsothermalModel]
    rms_mv: dict[float, dict[float, float]]
    bic_gain: float
    report: str

    @property
    def kept(self) -> bool:
        """Whether any temperature keeps a Butler-Volmer part."""
        return any(f > 0 for f in self.fractions.values())


def identify_kinetics(data: Mapping[float, Sequence[Prepared]], models: Mapping[float, IsothermalModel],
                      fractions: Sequence[float] = FRACTIONS, min_gain: float = MIN_GAIN, *,
                      normals: Mapping[float, Sequence[BranchNormals]] | None = None) -> KineticsFit:
    """Choose the Butler-Volmer fraction of R0 at every temperature, on the fit tests.

    ``data[T]`` are the prepared fit tests of temperature ``T`` and ``models[T]`` their plain
    diagonal standard-form model.  At each temperature the fractions of ``fractions`` are
    fitted (:func:`fit_isothermal`) in increasing order until the squared error rises (it is
    unimodal in ``f``: a plain equivalent circuit stops at the first); the lowest is that
    temperature's choice.  The choices are kept if, together, they pass the BIC against the
    plain model and lower the fit RMS over all temperatures by at least ``min_gain``
    (relative).  ``normals[T]``, optional, are each test's branch normal-equation blocks on the
    model's knots and poles (:func:`lpvjax.physical.branch_normals`; the knot search has them),
    so that they are not formed again.
    """
    for f in fractions:
        _check_fraction(f, "identify_kinetics: fractions contain")
    if not (np.isfinite(min_gain) and min_gain >= 0.0):
        raise LpvjaxError(f"identify_kinetics: min_gain = {min_gain!r}; give a relative fall of the fit RMS >= 0.")
    missing = sorted(set(models) ^ set(data))
    if missing or not models:
        raise LpvjaxError(f"identify_kinetics: data and models must name the same temperatures (degC); "
                          f"{'none given' if not models else f'these appear in only one: {missing}'}.")
    if any(not data[T] for T in models):
        raise LpvjaxError("identify_kinetics: every temperature needs at least one prepared fit test.")
    temps = sorted(models)
    count = {T: sum(p.y.size for p in data[T]) for T in temps}
    n = sum(count.values())
    best_f, best_fit, plain, rms = {}, {}, {}, {}
    for T in temps:
        given = None if normals is None else normals.get(T)
        if given is not None and len(given) != len(data[T]):
            raise LpvjaxError(f"identify_kinetics: {len(given)} normal-equation blocks at {T:g} degC for "
                              f"{len(data[T])} tests; give one per test.")
        cache = [_Test.of(p, models[T], None if given is None else given[j]) for j, p in enumerate(data[T])]
        plain[T] = _fit(models[T], cache, 0.0)
        tried = {0.0: plain[T]}
        for f in sorted(fractions):  # upward from f = 0 while the error falls (it is unimodal in f)
            tried[f] = _fit(models[T], cache, f)
            if tried[f].sse > min(x.sse for x in tried.values() if x is not tried[f]):
                break
        best_f[T] = min(tried, key=lambda f: tried[f].sse)
        best_fit[T] = tried[best_f[T]]
        rms[T] = {f: 1e3 * float(np.sqrt(max(x.sse, 0.0) / count[T])) for f, x in tried.items()}
    sse0 = sum(plain[T].sse for T in temps)
    sse1 = sum(best_fit[T].sse for T in temps)
    k = sum(1 for T in temps if best_f[T] > 0)
    rms0, rms1 = (1e3 * float(np.sqrt(max(x, 0.0) / n)) for x in (sse0, sse1))
    bic = float(n * np.log(max(sse0, 1e-300) / max(sse1, 1e-300)) - max(k, 1) * np.log(n))
    gain = 1.0 - rms1 / rms0 if rms0 > 0 else 0.0
    keep = k > 0 and bic > 0.0 and gain >= min_gain
    at = ", ".join(f"{best_f[T]:g} at {T:g} degC" for T in temps)
    what = (f"Butler-Volmer series resistance: best fractions of R0 {at} (fit RMS {rms0:.3g} -> {rms1:.3g} mV "
            f"over {len(temps)} temperature(s), BIC gain {bic:.3g})")
    if keep:
        report = f"{what}; kept (the over-voltage grows less than linearly with current)"
        return KineticsFit(best_f, {T: best_fit[T].model for T in temps}, rms, bic, report)
    why = "fails the BIC" if bic <= 0 else f"gains under {100 * min_gain:g} %"
    report = f"{what}; not kept: it {why}, the model stays linear in current"
    return KineticsFit({T: 0.0 for T in temps}, {T: plain[T].model for T in temps}, rms, bic, report)


def effect_parameters(fractions: Mapping[float, float], temperatures_c: Sequence[float]) -> np.ndarray:
    """:class:`lpvjax.effects.ButlerVolmer`'s ``fraction_logit`` (n_T,) on the model's temperature grid.

    A temperature without a Butler-Volmer part gets ``f = 1e-9`` (logit -20.7): nothing, in
    practice, and still a finite parameter for the refinement.
    """
    f = np.array([fractions[float(T)] for T in temperatures_c], np.float64)
    f = np.clip(f, 1e-9, 1.0 - 1e-9)
    return np.log(f / (1.0 - f))
