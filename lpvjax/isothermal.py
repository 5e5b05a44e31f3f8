"""Isothermal LPV identification (Hu & Yurkovich 2011, sections 4-5).

At one temperature the over-voltage ``y = V - OCV(z, T)`` is modelled as an
LTI system in the scheduling input ``mu`` (:mod:`lpvjax.scheduling`):

    x[k+1] = A x[k] + B mu[k],    y[k] = C x[k] + D mu[k],

so ``A`` and ``C`` are constant while the input gains ``B(z, dir)`` and the
feed-through ``D(z, dir)`` are piecewise linear in SoC with one set of
spline coefficients per current direction.  :func:`identify_isothermal`
resamples the tests, builds ``y`` and ``mu``, checks excitation, runs the
subspace core on all tests together, puts the model in standard form and
reports the open-loop simulation error of every test.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence

import equinox as eqx
import numpy as np
from jaxtyping import ArrayLike

from . import subspace
from .data import Test, median_period, resample, soc
from .errors import DataError, FitError, LpvjaxError, OrderError
from .ocv import OCVTable, overvoltage
from .scheduling import check_excitation, scheduling_input, spline_design, validate_knots
from ._lti import lti_outputs
from .physical import StandardFit, bound_eigenvalues, fit_standard_form
from .standard_form import StandardForm, to_standard_form
from .trim import knee, trim

#: Default subspace block rows at a 1 s period.  The horizon must see the slow branch: on the
#: synthetic A123-like cell (tau 15 s and 120 s, 1 mV noise) the slow time constant came back
#: 67 % off with 10 block rows, ~20 % off with 20 and within 3.2 % with 40
#: (benchmarks/bench_subspace.py --block-rows ...).
DEFAULT_BLOCK_ROWS = 40

#: Directions, in the order of the blocks of ``mu``.
DIRECTIONS = ("charge", "discharge")


class IsothermalModel(eqx.Module):
    """LPV over-voltage model at one temperature, in standard form.

    Attributes:
        temperature_c: the temperature it was identified at (degC).
        dt_s: sampling period (s) of the discrete-time model.
        knots: SoC knots of the spline basis, shape (s,).
        A, B, C, D: the model on ``mu`` (A (n, n), B (n, 2(s+1)), C (1, n), D (1, 2(s+1))).
        form: ``"diagonal"`` (RC standard form), ``"real-modal"`` or ``"general"``.
        singular_values: singular values used to choose the order.
        notes: warnings raised during identification (form, sampling, ...).
        soc_range: lowest and highest SoC in the identification data.
    """

    temperature_c: float
    dt_s: float
    knots: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    form: str = eqx.field(static=True)
    singular_values: np.ndarray
    notes: tuple[str, ...] = eqx.field(static=True, default=())
    soc_range: tuple[float, float] = eqx.field(static=True, default=(0.0, 1.0))

    @property
    def order(self) -> int:
        return int(self.A.shape[0])

    @property
    def eigenvalues(self) -> np.ndarray:
        return np.sort(np.linalg.eigvals(self.A))

    def _coeffs(self, mat: np.ndarray, direction: str) -> np.ndarray:
        s1 = len(self.knots) + 1
        k = DIRECTIONS.index(direction)
        return mat[:, k * s1 : (k + 1) * s1]

    def resistance_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """Spline coefficients of the RC reading (diagonal form): ``R0`` (2, s+1) and ``R_k`` (n, 2, s+1), ohm.

        ``R0 = -D`` and ``R_k = b_k / (1 - lambda_k)`` per direction (0 charge, 1 discharge).
        """
        s1 = len(self.knots) + 1
        lam = np.real(np.diag(self.A))
        r0 = np.stack([-self.D[0, d * s1 : (d + 1) * s1] for d in range(2)])
        rk = np.stack([self.B[:, d * s1 : (d + 1) * s1] / (1.0 - lam)[:, None] for d in range(2)], axis=1)
        return r0, rk

    def with_resistance_coefficients(self, r0: np.ndarray, rk: np.ndarray) -> IsothermalModel:
        """This model with B, D set from RC-reading coefficients (inverse of :meth:`resistance_coefficients`)."""
        s1 = len(self.knots) + 1
        lam = np.real(np.diag(self.A))
        B, D = np.array(self.B, np.float64), np.array(self.D, np.float64)
        for d in range(2):
            D[0, d * s1 : (d + 1) * s1] = -np.asarray(r0[d])
            B[:, d * s1 : (d + 1) * s1] = np.asarray(rk[:, d, :]) * (1.0 - lam)[:, None]
        return IsothermalModel(self.temperature_c, self.dt_s, self.knots, self.A, B, self.C, D, self.form,
                               self.singular_values, self.notes, self.soc_range)

    def input_gain(self, z: ArrayLike, direction: str) -> np.ndarray:
        """``b(z, dir)``: gain from current (A) to each state, shape (..., n)."""
        return np.asarray(spline_design(z, self.knots)) @ self._coeffs(self.B, direction).T

    def feedthrough(self, z: ArrayLike, direction: str) -> np.ndarray:
        """``D(z, dir)``: instantaneous over-voltage per ampere (ohm), shape (...,)."""
        return np.asarray(spline_design(z, self.knots)) @ self._coeffs(self.D, direction)[0]


class EquivalentCircuit(eqx.Module):
    """RC-circuit reading of a standard-form model on a SoC grid.

    ``R0 = -D``, ``tau_k = -dt / ln(lambda_k)``, ``R_k = b_k / (1 - lambda_k)``,
    ``C_k = tau_k / R_k``.  Arrays indexed ``[direction, soc]`` with direction
    0 = charge, 1 = discharge.

    Attributes:
        soc: the SoC grid, shape (n_z,).
        r0_ohm: series resistance, shape (2, n_z).
        tau_s: branch time constants (s), shape (n,).
        r_ohm: branch resistances, shape (n, 2, n_z).
        c_farad: branch capacitances, shape (n, 2, n_z).
    """

    soc: np.ndarray
    r0_ohm: np.ndarray
    tau_s: np.ndarray
    r_ohm: np.ndarray
    c_farad: np.ndarray


def equivalent_circuit(model: IsothermalModel, soc_grid: ArrayLike | None = None) -> EquivalentCircuit:
    """R0(z, dir), R_k(z, dir), tau_k, C_k of a diagonal standard-form model.

    Raises :class:`LpvjaxError` when the model has no RC reading (complex,
    non-positive or unstable eigenvalues), saying why.
    """
    if model.form != "diagonal":
        raise LpvjaxError(
            f"the model at {model.temperature_c:g} degC is in '{model.form}' form, not the RC standard "
            "form, so it has no equivalent circuit; identify with a lower order."
        )
    lam = np.diag(model.A)
    if np.any((lam <= 0) | (lam >= 1)):
        raise LpvjaxError(
            f"eigenvalues {lam.tolist()} at {model.temperature_c:g} degC are not all in (0, 1): no RC reading."
        )
    z = np.linspace(0.0, 1.0, 101) if soc_grid is None else np.asarray(soc_grid, float)
    tau = -model.dt_s / np.log(lam)
    r0 = np.stack([-model.feedthrough(z, d) for d in DIRECTIONS])
    r = np.stack([model.input_gain(z, d) / (1.0 - lam) for d in DIRECTIONS], axis=1).transpose(2, 1, 0)
    with np.errstate(divide="ignore"):
        c = tau[:, None, None] / r
    return EquivalentCircuit(z, r0, tau, r, c)


# --------------------------------------------------------------------------
# data preparation


class Prepared(eqx.Module):
    """Identification data of one test: resampled record, SoC, over-voltage, mu."""

    test: Test
    z: np.ndarray
    y: np.ndarray
    mu: np.ndarray


def common_period(tests: Sequence[Test], period_s: float | None) -> float:
    """The sampling period used for identification: ``period_s``, or the slowest test's.

    Data are never upsampled: a test sampled more slowly than ``period_s``
    raises the period to its own median period.
    """
    slowest = max(median_period(t) for t in tests)
    return slowest if period_s is None else max(float(period_s), slowest)


def prepare(test: Test, ocv: OCVTable, knots: np.ndarray, period_s: float) -> Prepared:
    """Resample ``test`` to ``period_s`` (window average) and build ``z``, ``y`` and ``mu``."""
    dt = np.diff(test.time_s)
    uniform = np.allclose(dt, period_s, rtol=1e-6, atol=0.0)
    rec = test if uniform else resample(test, period_s)
    z = soc(rec)
    y = overvoltage(rec, ocv)
    mu = np.asarray(scheduling_input(rec.current_a, z, knots))
    return Prepared(rec, z, y, mu)


def _check_knots_covered(knots: np.ndarray, data: Sequence[Prepared]) -> None:
    """Knots at or above the highest SoC are never excited; two or more at or below the lowest
    SoC give splines that differ by a constant on every sample (collinear)."""
    zmin = min(float(p.z.min()) for p in data)
    zmax = max(float(p.z.max()) for p in data)
    above = knots[knots >= zmax]
    if above.size:
        raise DataError(
            f"soc_knots {above.tolist()} lie at or above the highest SoC in the tests ({zmax:.3f}); a "
            f"knot there is never excited. Remove them or choose knots below {zmax:.3f}."
        )
    below = knots[knots <= zmin]
    if below.size > 1:
        raise DataError(
            f"soc_knots {below.tolist()} all lie at or below the lowest SoC in the tests ({zmin:.3f}); "
            "their splines differ by a constant on every sample, so they cannot be told apart. Keep at "
            "most one knot at or below the lowest SoC."
        )


# --------------------------------------------------------------------------
# identification


class IsothermalResult(eqx.Module):
    """What :func:`identify_isothermal` returns.

    Attributes:
        model: the standard-form model.
        rms_mv: open-loop simulated voltage RMS error (mV) per test, from a zero initial state.
        sources: the test each entry of ``rms_mv`` belongs to.
        subspace: the raw subspace result (before the standard form).
    """

    model: IsothermalModel
    rms_mv: np.ndarray
    sources: tuple[str, ...] = eqx.field(static=True)
    subspace: subspace.SubspaceResult


#: Condition-number limit of the persistence-of-excitation check (see :func:`lpvjax.scheduling.check_excitation`).
EXCITATION_CONDITION = 1e10
#: The fastest time constant allowed, in sampling periods.
TAU_MIN_PERIODS = 0.2
#: Default slowest time constant, as a fraction of the longest test.
TAU_MAX_FRACTION = 0.25


def _rms_mv(model_abcd, data: Sequence[Prepared]) -> float:
    """RMS (mV) over all tests of the open-loop simulation from a zero state."""
    ys = lti_outputs(*model_abcd, [p.mu for p in data])
    se = sum(float(np.sum((y[:, 0] - p.y) ** 2)) for y, p in zip(ys, data))
    return 1e3 * float(np.sqrt(se / sum(p.y.size for p in data)))


def _check_time_constants(taus_s, what: str) -> None:
    """Time constants must be one or more positive, finite seconds; else an error naming ``what``."""
    try:
        given = np.asarray(taus_s, np.float64)
    except (TypeError, ValueError):
        given = np.array([np.nan])
    if given.ndim != 1 or given.size == 0 or not np.all(np.isfinite(given) & (given > 0)):
        raise LpvjaxError(f"{what}={taus_s!r:.80} is invalid; give one or more positive, finite time constants "
                          "in seconds.")


#: Factors by which :func:`refine_time_constants` tries each time constant, pass by pass.
TAU_STEPS = ((0.5, 2 ** -0.5, 2 ** 0.5, 2.0), (2 ** -0.25, 2 ** 0.25), (2 ** -0.125, 2 ** 0.125))


def refine_time_constants(
    data: Sequence[Prepared], knots: np.ndarray, period: float, taus_s: Sequence[float],
    tau_min_s: float, tau_max_s: float,
) -> tuple[np.ndarray, StandardFit, float]:
    """Time constants (s, ascending) near ``taus_s`` that minimise the standard-form fit error.

    A coordinate search in log time constant: each is multiplied in turn by the factors of
    :data:`TAU_STEPS` (coarse to fine), kept where the squared error of the positive-resistance
    fit (:func:`lpvjax.physical.fit_standard_form`, resistances re-fitted at every trial)
    falls, inside ``[tau_min_s, tau_max_s]`` and with the branches distinct.  Returns the time
    constants, their fit and its RMS (mV).
    """
    _check_time_constants(taus_s, "refine_time_constants: taus_s")
    if not (0.0 < tau_min_s < tau_max_s < np.inf):
        raise LpvjaxError(f"refine_time_constants: the bounds [{tau_min_s!r}, {tau_max_s!r}] s are invalid; give "
                          "0 < tau_min_s < tau_max_s.")
    pairs = [(p.mu, p.y) for p in data]
    lo, hi = np.log(tau_min_s), np.log(tau_max_s)

    def fit_at(log_tau: np.ndarray) -> StandardFit | None:
        lam = np.sort(np.exp(-period / np.exp(log_tau)))
        if lam.size > 1 and np.min(np.diff(lam)) <= 1e-9:
            return None
        return fit_standard_form(pairs, lam, knots)

    def sse(fit: StandardFit | None) -> float:
        return np.inf if fit is None else fit.sse

    best_lt = np.sort(np.clip(np.log(np.asarray(taus_s, np.float64)), lo, hi))
    best = fit_at(best_lt)
    for steps in TAU_STEPS:
        for k in range(best_lt.size):
            start = best_lt.copy()
            for f in steps:
                trial = start.copy()
                trial[k] = np.clip(trial[k] + np.log(f), lo, hi)
                fit = fit_at(trial)
                if sse(fit) < sse(best):
                    best, best_lt = fit, trial
    if best is None:
        raise FitError(f"time constants {np.round(np.exp(best_lt), 4).tolist()} s: two branches meet within "
                       f"[{tau_min_s:.4g}, {tau_max_s:.4g}] s at every trial; give distinct time constants.")
    n_samples = sum(p.y.size for p in data)
    return np.sort(np.exp(best_lt)), best, 1e3 * float(np.sqrt(max(best.sse, 0.0) / n_samples))


def _identify_physical(proj, data, knots, period, *, order, max_order, block_rows, method, order_rule, max_tau_s,
                       time_constants_s=None):
    """Order search and physical fit on the projection ``proj`` (see ``identify_isothermal(physical=True)``).

    ``proj`` is the MOESP projection: A and C by shift invariance (with this weighting N4SID's
    A, C equal PO-MOESP's to rounding, :mod:`lpvjax.subspace`), so the search over orders costs
    one small least squares per order.
    """
    sv = proj.singular_values
    nmax = block_rows - 1  # (block_rows - 1) * l with one output
    n0 = order if order is not None else subspace.choose_order(sv, rule=order_rule, max_order=min(max_order, nmax))
    longest = max(p.test.duration_s for p in data)
    tau_max = float(max_tau_s) if max_tau_s is not None else TAU_MAX_FRACTION * longest
    tau_min = TAU_MIN_PERIODS * period
    notes: list[str] = []
    rejected: list[tuple[int, str, float | None]] = []
    if time_constants_s is not None:
        taus, fit, rms = refine_time_constants(data, knots, period, time_constants_s, tau_min, tau_max)
        n = taus.size
        lam_b = np.exp(-period / taus)
        start = ", ".join(f"{t:.4g}" for t in sorted(time_constants_s))
        notes.append(f"time constants {start} s given (order {n}); refined on the data to "
                     f"{', '.join(f'{t:.4g}' for t in taus)} s ({rms:.3g} mV RMS)")
        notes += [f"positive resistances: {line}" for line in fit.moved]
    else:
        for n in ([order] if order is not None else range(n0, 0, -1)):
            a, c = proj.ac(n)
            lam = np.linalg.eigvals(a)
            if np.any(np.abs(lam.imag) > 1e-9 * np.maximum(np.abs(lam), 1.0)):
                bought = None
                if not rejected and np.max(np.abs(lam)) < 1.0:  # what the order the singular values chose buys
                    b_, d_, _ = proj.fit_bdx0(a, c)
                    bought = _rms_mv((a, b_, c, d_), data)
                pairs = ", ".join(f"{z.real:.5g}{z.imag:+.4g}j" for z in lam if z.imag > 0)
                rejected.append((n, f"complex eigenvalues {pairs} (an oscillatory mode has no RC reading)", bought))
                continue
            lam = np.sort(lam.real)
            lam_b, moved = bound_eigenvalues(lam, period, tau_min, tau_max)
            if lam_b.size > 1 and np.min(np.diff(lam_b)) <= 1e-9:
                rejected.append((n, f"two modes meet at a time-constant bound ({np.round(lam, 6).tolist()})", None))
                continue
            notes += list(moved)
            fit = fit_standard_form([(p.mu, p.y) for p in data], lam_b, knots)
            notes += [f"positive resistances: {line}" for line in fit.moved]
            break
        else:
            if order is not None:
                raise OrderError(f"order {order}: {rejected[0][1]}; choose a lower order (or order=None to search).",
                                 rejected[0][1])
            raise FitError(
                f"no order from {n0} down to 1 gives real modes ({'; '.join(r[1] for r in rejected)}); check the "
                "data (OCV table, SoC drift) or identify with physical=False to see the raw model."
            )
    A = np.diag(lam_b)
    C = -np.ones((1, n))
    sf = StandardForm(A=A, B=fit.B, C=C, D=fit.D, eigenvalues=lam_b, form="diagonal", transform=np.eye(n))
    kept = _rms_mv((A, fit.B, C, fit.D), data) if rejected else 0.0  # only the notes need it
    for o, why, bought in rejected:
        gain = f"; unconstrained it would fit to {bought:.3g} mV RMS" if bought is not None else ""
        notes.append(f"order {o} rejected: {why}{gain} (order {n} kept: {kept:.3g} mV)")
    res = subspace.SubspaceResult(
        A=A, B=fit.B, C=C, D=fit.D, x0=fit.x0, singular_values=sv, order=n, block_rows=block_rows, method=method
    )
    return res, sf, tuple(notes)


def _identify_raw(us, ys, order, max_order, block_rows, method, order_rule, stabilise, temp):
    """The plain subspace result in standard form (``identify_isothermal(physical=False)``)."""
    kw = dict(block_rows=block_rows, method=method, stabilise=stabilise)
    if order is None:
        try:  # one pass: the order is chosen from the singular values inside the same call
            res = subspace.identify(us, ys, order=None, order_rule=order_rule, max_order=max_order, **kw)
        except subspace.UnstableModelError:
            res = None
        if res is None:
            sv = subspace.identify(us, ys, order=1, **kw).singular_values
            order = subspace.choose_order(sv, rule=order_rule, max_order=max_order)
            while True:
                try:
                    res = subspace.identify(us, ys, order=order, **kw)
                    break
                except subspace.UnstableModelError as e:
                    if order == 1:
                        raise
                    warnings.warn(f"{temp:g} degC: order {order}: {e}; trying order {order - 1}", stacklevel=3)
                    order -= 1
    else:
        res = subspace.identify(us, ys, order=order, max_order=max_order, **kw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sf = to_standard_form(res.A, res.B, res.C, res.D)
    return res, sf, tuple(str(w.message) for w in caught)


@dataclasses.dataclass(frozen=True, kw_only=True)
class IdentifyOptions:
    """Settings of the per-temperature identification, passed once to
    :func:`identify_isothermal` and :func:`lpvjax.pipeline.fit_campaign`.

    Attributes: see :func:`identify_isothermal` (``order``, ``max_order``, ``block_rows``,
    ``method``, ``period_s``, ``order_rule``, ``check``, ``stabilise``, ``physical``,
    ``max_tau_s``, ``trim_knee``, ``time_constants_s``).
    """

    order: int | None = None
    max_order: int = 6
    block_rows: int = DEFAULT_BLOCK_ROWS
    method: str = "n4sid"
    period_s: float | None = 1.0
    order_rule: str = "noise-floor"
    check: bool = True
    stabilise: bool = False
    physical: bool = True
    max_tau_s: float | None = None
    trim_knee: bool = True
    time_constants_s: tuple[float, ...] | None = None

    def with_(self, **changes) -> IdentifyOptions:
        """A copy with ``changes`` (field names of this class; anything else is a ``TypeError``)."""
        return dataclasses.replace(self, **changes) if changes else self


#: :func:`identify_isothermal`'s defaults (a single temperature may search higher orders).
ISOTHERMAL_DEFAULTS = IdentifyOptions(max_order=10)


def identify_isothermal(
    tests: Sequence[Test],
    ocv: OCVTable,
    soc_knots: ArrayLike,
    *,
    options: IdentifyOptions | None = None,
    **keywords,
) -> IsothermalResult:
    """Identify the isothermal LPV model of ``tests`` (all at one soak temperature).

    Args:
        tests: fit tests at one temperature (identified together).
        ocv: the OCV table used to form the over-voltage.
        soc_knots: spline knots (SoC fractions, strictly inside the range covered).
        options: the settings below as one :class:`IdentifyOptions` (default: its
            defaults, with ``max_order=10``); ``keywords`` override single fields.
        order: model order; ``None`` chooses it from the singular values up to
            ``max_order`` with ``order_rule`` (default ``"noise-floor"``: the
            values standing clear of the flat noise floor; ``"gap"``: the largest
            log gap; see :func:`lpvjax.subspace.choose_order`).
        block_rows: subspace block rows ``i`` (the horizon, in samples, over which the
            dynamics are seen; default :data:`DEFAULT_BLOCK_ROWS`).
        method: ``"n4sid"`` (robust combined, Van Overschee & De Moor) or ``"moesp"``.
        period_s: identification sampling period (s). Data sampled faster are
            averaged down to it (anti-aliasing), data sampled slower keep their
            own period. ``None`` keeps the slowest test's period.
        check: run the persistence-of-excitation check first.
        physical: (default) return a stable RC model whatever the data: the order search
            stops at the highest order (at most the one the singular values choose) whose
            modes are real; its time constants are bounded to ``[period / 5, max_tau_s]``
            and B, D are refitted in standard form with every resistance positive at every
            SoC node (:mod:`lpvjax.physical`).  Every rejected order, bounded mode and
            held node is reported in the model's ``notes`` (and warned).  ``False``: the
            plain subspace result, brought to standard form (real modal form for complex
            modes), as in the paper.
        trim_knee: cut each test's end-of-discharge knee (:func:`lpvjax.trim.knee`), reported
            in the notes.
        max_tau_s: the slowest time constant allowed (s); default a quarter of the longest
            test, so that the data see a few time constants of every branch.
        stabilise: only with ``physical=False``: move real eigenvalues outside (0, 1)
            inside and refit B, D (see :func:`lpvjax.subspace.identify`).
        time_constants_s: starting time constants (s) instead of the subspace step's (e.g.
            borrowed from neighbouring temperatures where this temperature's own modes at
            that order are complex): the order is their number, each is refined on the
            data by :func:`refine_time_constants` and the resistances are fitted with
            every one positive, as above (``physical=True`` only).

    The model's eigenvalues within 1e-3 of 1 (time constants above ~1000
    samples) trigger a warning that suggests a longer period.
    """
    opt = (options if options is not None else ISOTHERMAL_DEFAULTS).with_(**keywords)
    order, max_order, block_rows, method = opt.order, opt.max_order, opt.block_rows, opt.method
    period_s, order_rule, check, stabilise = opt.period_s, opt.order_rule, opt.check, opt.stabilise
    physical, max_tau_s, trim_knee = opt.physical, opt.max_tau_s, opt.trim_knee
    tests = list(tests)
    if not tests:
        raise LpvjaxError("identify_isothermal: no tests given; pass the fit tests of one temperature.")
    if opt.time_constants_s is not None:
        _check_time_constants(opt.time_constants_s, "identify_isothermal: time_constants_s")
        if not physical:
            raise LpvjaxError("identify_isothermal: time_constants_s needs physical=True (the resistances are "
                              "fitted for given time constants); drop one of the two.")
    temps = sorted({t.temperature_c for t in tests})
    if len(temps) > 1:
        raise LpvjaxError(
            f"identify_isothermal: the tests are at several temperatures {temps}; identify each "
            "temperature on its own (lpvjax fit does this for a campaign)."
        )
    knots = validate_knots(soc_knots)
    knee_notes: list[str] = []
    if trim_knee:
        knees = [knee(t, ocv) for t in tests]
        knee_notes = [k.describe() for k in knees if k is not None]
        tests = [trim(t, k) for t, k in zip(tests, knees)]
    period = common_period(tests, period_s)
    data = [prepare(t, ocv, knots, period) for t in tests]
    _check_knots_covered(knots, data)
    def excitation() -> tuple[str, ...]:
        return check_excitation(
            np.concatenate([p.mu for p in data]),
            2 * block_rows,
            knots=knots,
            current_a=np.concatenate([p.test.current_a for p in data]),
            z=np.concatenate([p.z for p in data]),
            max_condition=EXCITATION_CONDITION,
        ).notes

    us, ys = [p.mu for p in data], [p.y[:, None] for p in data]
    notes: list[str] = list(knee_notes)
    if physical:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # the projection's Gram answers the excitation check when it is well conditioned; the
            # full check (which names knots, directions and SoC ranges) runs only when it is not
            try:
                proj = subspace.projection(us, ys, block_rows=block_rows, method="moesp")
            except subspace.SubspaceError:
                if check:
                    excitation()  # raises ExcitationError in battery terms when it finds the cause
                raise
            if check and not proj.input_condition < EXCITATION_CONDITION:
                notes += list(excitation())
            res, sf, phys_notes = _identify_physical(
                proj, data, knots, period, order=order, max_order=max_order, block_rows=block_rows,
                method=method, order_rule=order_rule, max_tau_s=max_tau_s,
                time_constants_s=opt.time_constants_s,
            )
        notes += [str(w.message) for w in caught] + list(phys_notes)
    else:
        if check:
            notes += list(excitation())
        res, sf, raw_notes = _identify_raw(us, ys, order, max_order, block_rows, method, order_rule, stabilise, temps[0])
        notes += list(raw_notes)
    lam = np.abs(sf.eigenvalues)
    slow = lam[lam > 1.0 - 1e-3]
    if slow.size:
        tau = -period / np.log(np.minimum(slow, 1 - 1e-12))
        notes.append(
            f"eigenvalue(s) {np.real(slow).round(6).tolist()} lie within 1e-3 of 1 (time constants "
            f"~{np.round(tau).tolist()} s at a {period:g} s period): the subspace step loses accuracy "
            f"there. Consider a period of about {max(period, float(tau.max()) / 200):.3g} s "
            "(period_s=...), or accept a less accurate slow branch."
        )
    for msg in notes:
        warnings.warn(f"{temps[0]:g} degC: {msg}", stacklevel=2)
    model = IsothermalModel(
        temperature_c=float(temps[0]),
        dt_s=float(period),
        knots=knots,
        A=sf.A,
        B=sf.B,
        C=sf.C,
        D=sf.D,
        form=sf.form,
        singular_values=np.asarray(res.singular_values),
        notes=tuple(notes),
        soc_range=(min(float(p.z.min()) for p in data), max(float(p.z.max()) for p in data)),
    )
    return IsothermalResult(model, rms_per_test_mv(model, data), tuple(t.source for t in tests), res)


def rms_per_test_mv(model: IsothermalModel, data: Sequence[Prepared]) -> np.ndarray:
    """Open-loop RMS error (mV) of ``model`` on each prepared test, from a zero state (one batched simulation)."""
    sims = lti_outputs(model.A, model.B, model.C, model.D, [p.mu for p in data])
    return np.array([1e3 * np.sqrt(np.mean((y[:, 0] - p.y) ** 2)) for y, p in zip(sims, data)])
