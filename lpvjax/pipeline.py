"""Campaign-level steps shared by the API and the command line.

:func:`fit_campaign` identifies every temperature of a campaign (tests with
role ``fit``) with one common order and knot set and interpolates the
isothermal models into an :class:`~lpvjax.model.LPVModel`;
:func:`validate_campaign` simulates every test and reports RMS errors;
:func:`rms_table` arranges two models' scores in the layout of the paper's Table 1.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections import Counter
from collections.abc import Callable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._lapack_threads import single_thread_lapack
from .campaign import Campaign
from .coverage import KNOT_MARGIN, Coverage, excited_range, expand_knots, identifiable_knots, tie_uncovered
from .data import Test
from .errors import DataError, DataWarning, ExcitationError, FitError, LpvjaxError, OrderError
from .effects import ButlerVolmer, ExtendedModel
from .isothermal import (IdentifyOptions, IsothermalModel, IsothermalResult, Prepared, identify_isothermal, prepare,
                         rms_per_test_mv)
from .knot_search import Record, search_knots
from .physical import BranchNormals
from .kinetics import effect_parameters, identify_kinetics, rms_mv
from .model import LPVModel, check_temperatures, from_isothermal
from .ocv import OCVTable
from .rests import leading_rests, temperature_slopes
from .scheduling import scheduling_input, validate_knots
from .simulate import simulate
from .trim import Knee, knee, trim

DEFAULT_KNOTS = tuple(np.round(np.arange(0.1, 0.95, 0.1), 10))


def campaign_ocv(campaign: Campaign) -> OCVTable:
    """The campaign's OCV table, or an error that says how to get one."""
    if campaign.ocv is None:
        raise LpvjaxError(
            f"{campaign.path or 'campaign'}: has no OCV table. Name one in campaign.json ('ocv') or "
            "build one with lpvjax.ocv.extract_ocv from its ocv-test datasets."
        )
    return campaign.ocv


def default_knots(tests: Sequence[Test], margin: float = KNOT_MARGIN) -> np.ndarray:
    """The paper's knots every 10 % SoC that the fit tests of *some* temperature can identify.

    At each temperature a knot must lie below the highest SoC reached in each
    current direction (currents above C/100: noise at rest does not count) by
    ``margin``; of the knots at or below the lowest SoC only the highest is
    kept (below the data the others would be collinear with it)
    (:func:`lpvjax.coverage.identifiable_knots`).  The campaign's knots are the
    union over temperatures; :func:`fit_campaign` identifies each temperature
    on its own subset of them.
    """
    by_temp: dict[float, list[Test]] = {}
    for t in tests:
        by_temp.setdefault(t.temperature_c, []).append(t)
    return _union_knots({temp: excited_range(ts) for temp, ts in by_temp.items()}, margin)


def _union_knots(covered: dict[float, tuple[float, float]], margin: float = KNOT_MARGIN) -> np.ndarray:
    """:data:`DEFAULT_KNOTS` that some temperature's SoC range ``covered[temp]`` identifies."""
    sets = [identifiable_knots(np.asarray(DEFAULT_KNOTS), rng, margin) for rng in covered.values()]
    knots = np.unique(np.concatenate(sets)) if sets else np.empty(0)
    if knots.size == 0:
        ranges = ", ".join(f"{temp:g} degC: {lo:.3f}-{hi:.3f}" for temp, (lo, hi) in covered.items())
        raise LpvjaxError(
            f"the fit tests cover too little SoC for any default knot (SoC range exercised in both "
            f"directions: {ranges}); pass soc_knots explicitly."
        )
    return knots


def _is_rc(model) -> bool:
    lam = np.real(model.eigenvalues)
    return model.form == "diagonal" and bool(np.all((lam > 0) & (lam < 1)))


def _time_constants_s(model) -> np.ndarray:
    """Time constants (s, ascending) of a diagonal standard-form model."""
    return np.sort(-model.dt_s / np.log(np.real(np.asarray(model.eigenvalues))))


def _identify_thinning(
    temp: float, tests: Sequence[Test], ocv: OCVTable, knots: np.ndarray, soc_range: tuple[float, float],
    options: IdentifyOptions, say: Callable[[str], None],
) -> tuple[IsothermalResult, np.ndarray, tuple[float, ...]]:
    """``temp`` identified on ``knots``, less the knots its data cannot tell apart.

    Where the excitation check names knots whose spline channels the data leave collinear
    or flat (:class:`~lpvjax.errors.ExcitationError`: typically a knot just inside the SoC
    range, with too few samples between it and the end of the data), the one of them
    nearest an end of ``soc_range`` is dropped at this temperature and the temperature is
    identified again; the campaign model is linear across the dropped knot there
    (:func:`~lpvjax.coverage.expand_knots`).  Returns ``(result, knots used, knots dropped)``;
    an excitation error that names no knot, or one left with a single knot, is raised.
    """
    knots = np.asarray(knots, np.float64)
    dropped: list[float] = []
    while True:
        try:
            return identify_isothermal(tests, ocv, knots, options=options), knots, tuple(dropped)
        except ExcitationError as e:
            named = [k for k in e.knots if np.any(np.isclose(knots, k))]
            if not named or knots.size <= 1:
                raise
            lo, hi = soc_range
            inside = [k for k in named if lo < k < hi] or named
            drop = min(inside, key=lambda k: min(abs(k - lo), abs(k - hi)))
            say(f"{temp:g} degC: the data cannot tell the spline channels of knot(s) "
                f"{', '.join(f'{k:g}' for k in named)} apart (SoC range {lo:.3f}-{hi:.3f}); identifying "
                f"without knot {drop:g} here")
            knots = knots[~np.isclose(knots, drop)]
            dropped.append(float(drop))


def _borrow_time_constants(
    temp: float, others: dict[float, IsothermalResult], tests: Sequence[Test], ocv: OCVTable,
    knots: np.ndarray, options: IdentifyOptions,
) -> IsothermalResult:
    """``temp`` identified with time constants interpolated from ``others`` and refined on its data.

    Each branch's log time constant is interpolated linearly over temperature between the
    nearest temperatures of ``others`` (constant beyond them); then
    :func:`~lpvjax.isothermal.identify_isothermal` refines them on this temperature's tests and
    fits the resistances (``time_constants_s``).
    """
    ts = sorted(others)
    logs = np.array([np.log(_time_constants_s(others[t].model)) for t in ts])
    start = tuple(float(np.exp(np.interp(temp, ts, logs[:, k]))) for k in range(logs.shape[1]))
    return identify_isothermal(tests, ocv, knots, options=options.with_(order=len(start), time_constants_s=start))


def _borrowed_line(temp: float, why: str, others: dict, own: IsothermalResult, new: IsothermalResult) -> str:
    """What :func:`_borrow_time_constants` did at ``temp``, with the fit RMS of both models."""
    below = [t for t in others if t < temp]
    above = [t for t in others if t > temp]
    near = [x for x in (max(below) if below else None, min(above) if above else None) if x is not None]
    taus = ", ".join(f"{t:.4g}" for t in _time_constants_s(new.model))

    def rms(r: IsothermalResult) -> str:
        return "/".join(f"{v:.3g}" for v in np.asarray(r.rms_mv))

    return (f"{temp:g} degC: order {new.model.order} has no RC reading here ({why[:200]}); its time constants "
            f"are interpolated over temperature from {' and '.join(f'{t:g}' for t in near)} degC and refined on "
            f"its own tests to {taus} s: fit RMS {rms(new)} mV (its own order {own.model.order}: {rms(own)} mV)")


class CampaignFit(eqx.Module):
    """Result of :func:`fit_campaign`: the LPV model and the isothermal results.

    ``knees`` are the end-of-discharge trims; ``coverage`` says, per temperature, which of
    the campaign's knots its data identified and how the others were filled in;
    ``kinetics`` is the report of the Butler-Volmer search (:mod:`lpvjax.kinetics`; empty
    when it was not run); ``borrowed`` has one line per temperature whose time constants were
    interpolated from the others because the common order had no RC reading there;
    ``knot_search`` one line per round of the knot search (:mod:`lpvjax.knot_search`).  ``model`` is an :class:`~lpvjax.effects.ExtendedModel` with the
    effect ``current_dependent_resistance`` where that search kept it, else an
    :class:`~lpvjax.model.LPVModel`.
    """

    model: LPVModel | ExtendedModel
    isothermal: tuple[IsothermalResult, ...]
    order: int = eqx.field(static=True)
    order_votes: tuple[tuple[float, int], ...] = eqx.field(static=True)
    knees: tuple[Knee, ...] = eqx.field(static=True, default=())
    coverage: tuple[Coverage, ...] = eqx.field(static=True, default=())
    kinetics: str = eqx.field(static=True, default="")
    borrowed: tuple[str, ...] = eqx.field(static=True, default=())
    knot_search: tuple[str, ...] = eqx.field(static=True, default=())


@single_thread_lapack()  # the host fits' small matrices: see lpvjax._lapack_threads
def fit_campaign(
    campaign: Campaign,
    *,
    soc_knots: Sequence[float] | None = None,
    options: IdentifyOptions | None = None,
    kinetics: bool = True,
    knot_search: bool = True,
    progress: Callable[[str], None] | None = None,
    **keywords,
) -> CampaignFit:
    """Identify every temperature of ``campaign`` and interpolate into one LPV model.

    With ``order=None`` each temperature picks its order from its singular
    values; the most frequent choice (the lower on a tie) becomes the common
    order and the temperatures that chose otherwise are identified again
    with it.  Where that order gives no RC reading at some temperature
    (complex, non-positive or unstable eigenvalues, as the paper met) at no more than half
    of the temperatures, those temperatures take the time constants of the others,
    interpolated over temperature and refined on their own tests, with their own resistances
    (reported in ``CampaignFit.borrowed``); where it has none at most temperatures the order
    is lowered step by step, and each step is reported.  ``soc_knots`` default to every
    10 % SoC that some temperature's data identify (:func:`default_knots`); each temperature
    is identified on the knots its own fit tests excite and written back on all of them, with
    the resistances' SoC shape below its data borrowed from the nearest temperature
    (:mod:`lpvjax.coverage`; reported in ``CampaignFit.coverage``).  ``stabilise`` moves real
    eigenvalues outside (0, 1) inside at every temperature (see
    :func:`lpvjax.subspace.identify`), for data with SoC drift.  ``physical``,
    ``max_tau_s``: see :func:`~lpvjax.isothermal.identify_isothermal` (every isothermal
    model stable, with positive resistances at every SoC node).  ``trim_knee`` cuts each
    fit test's end-of-discharge knee (:mod:`lpvjax.trim`) before the knots are placed;
    the trims are in ``CampaignFit.knees``.  ``kinetics`` (default on) searches, with the
    time constants fixed, for a Butler-Volmer part of the series resistance at each
    temperature (:func:`lpvjax.kinetics.identify_kinetics`) and keeps it only where the fit
    tests show it (BIC, and at least 1 % lower fit RMS); ``False`` keeps the model linear in
    current.  The search refits the physical standard form, so with ``physical=False``
    (the plain subspace result) it is skipped and ``CampaignFit.kinetics`` says so.
    ``knot_search`` (default on, only with the default ``soc_knots`` and ``physical=True``)
    adds, with the time constants fixed, the midpoint knots that lower the fit tests' error
    by more than their gains cost in an information criterion (:mod:`lpvjax.knot_search`:
    typically one more knot where the resistances change fastest with SoC, near the end of
    the data); ``CampaignFit.knot_search`` reports each round.

    The identification settings (``order``, ``max_order`` (default 6), ``block_rows``,
    ``method``, ``period_s``, ``order_rule``, ``stabilise``, ``physical``, ``max_tau_s``,
    ``trim_knee``) come as one :class:`~lpvjax.isothermal.IdentifyOptions` or as keywords
    that override its fields.
    """
    opt = (options if options is not None else IdentifyOptions()).with_(**keywords)
    order, trim_knee = opt.order, opt.trim_knee
    per_temp = opt.with_(trim_knee=False)  # the knees are cut here, once
    ocv = campaign_ocv(campaign)
    fit_tests = campaign.select(role="fit")
    if not fit_tests:
        raise LpvjaxError(f"{campaign.path or 'campaign'}: has no dataset with role 'fit'.")
    say = progress or (lambda msg: None)
    knees: tuple[Knee, ...] = ()
    if trim_knee:  # the knee is cut before the knots are placed: they serve the SoC range kept
        found = [knee(t, ocv) for t in fit_tests]
        knees = tuple(k for k in found if k is not None)
        fit_tests = tuple(trim(t, k) for t, k in zip(fit_tests, found))
        for k in knees:
            say(k.describe())

    def select(temp: float) -> tuple[Test, ...]:
        return tuple(t for t in fit_tests if abs(t.temperature_c - temp) < 1e-9)

    temps = sorted({t.temperature_c for t in fit_tests})
    _check_ocv_temperatures(ocv, temps, campaign, fit_tests)
    # each temperature is identified on the knots its data excite (cold tests stop early)
    covered = {temp: excited_range(select(temp)) for temp in temps}
    knots = validate_knots(soc_knots) if soc_knots is not None else _union_knots(covered)
    used = {temp: identifiable_knots(knots, covered[temp]) for temp in temps}
    if soc_knots is not None:
        _check_some_temperature_identifies(knots, used, covered)
    results: dict[float, IsothermalResult] = {}
    thin: dict[float, tuple[float, ...]] = {}
    for temp in temps:
        say(f"identifying {temp:g} degC ...")
        results[temp], used[temp], thin[temp] = _identify_thinning(temp, select(temp), ocv, used[temp], covered[temp],
                                                                   per_temp, say)
    votes = tuple((temp, results[temp].model.order) for temp in temps)

    def identify_all(o: int) -> tuple[dict[float, IsothermalResult], dict[float, str]]:
        """The temperatures identified at order ``o`` with an RC reading, and why the others have none."""
        out, bad = {}, {}
        for temp in temps:
            if temp in results and results[temp].model.order == o:
                r = results[temp]
            else:
                say(f"identifying {temp:g} degC with the common order {o} ...")
                try:
                    r = identify_isothermal(select(temp), ocv, used[temp], options=per_temp.with_(order=o))
                except OrderError as e:
                    bad[temp] = e.reason
                    continue
                except LpvjaxError as e:
                    bad[temp] = str(e)
                    continue
            if _is_rc(r.model):
                out[temp] = r
            else:
                bad[temp] = f"{r.model.form} form, eigenvalues {np.round(r.model.eigenvalues, 6).tolist()}"
        return out, bad

    borrowed: list[str] = []
    if order is None:
        counts = Counter(o for _, o in votes)
        common = min(counts, key=lambda o: (-counts[o], o))
        # the LPV model needs the RC standard form at every temperature.  Where the common order
        # has none at a minority of temperatures, those borrow its time constants from the others
        # (refined on their own data); where it fails at most, the order is lowered
        while True:
            at_order, bad = identify_all(common)
            if not bad:
                results = at_order
                break
            if 2 * len(at_order) >= len(temps):
                good = dict(at_order)  # the time constants come from these alone
                for temp, why in bad.items():
                    at_order[temp] = _borrow_time_constants(temp, good, select(temp), ocv, used[temp], per_temp)
                    borrowed.append(_borrowed_line(temp, why, good, results[temp], at_order[temp]))
                    say(borrowed[-1])
                results = {t: at_order[t] for t in temps}
                break
            if common == 1:
                why = "; ".join(f"{t:g} degC: {w}" for t, w in bad.items())
                raise FitError(f"no order gives an RC model at every temperature ({why}); check the data.")
            say(f"order {common} has no RC reading at {', '.join(f'{t:g}' for t in bad)} degC "
                f"({next(iter(bad.values()))}); trying order {common - 1}")
            common -= 1
    else:
        common = order
    search_lines: tuple[str, ...] = ()
    searching = knot_search and soc_knots is None and opt.physical
    # the fit tests as identified (resampled, SoC, over-voltage), prepared once for both searches
    data = ({t: [prepare(x, ocv, r.model.knots, r.model.dt_s) for x in select(t)] for t, r in results.items()}
            if searching or (kinetics and opt.physical) else {})
    normals = None
    if searching:
        results, data, knots, used, search_lines, normals = _with_knot_search(results, data, knots, used, covered)
        for line in search_lines:
            say(line)
    kin_report, fractions = "", None
    if kinetics:
        results, fractions, kin_report = _with_kinetics(results, data, opt.physical, normals)
        say(kin_report)
    def fit_tests_at(t: float) -> list[Prepared]:
        """Temperature ``t``'s fit tests as identified (prepared here where no search prepared them)."""
        return data.get(t) or [prepare(x, ocv, results[t].model.knots, results[t].model.dt_s) for x in select(t)]

    iso, coverage = _on_campaign_knots([results[t] for t in temps], [used[t] for t in temps], knots,
                                       [covered[t] for t in temps], [thin[t] for t in temps],
                                       fit_tests_at if opt.physical else None, fractions)
    for c in coverage:
        if c.dropped:
            say(c.describe())
    model = from_isothermal([r.model for r in iso])
    check_temperature_labels(model, campaign)
    if fractions is not None:
        logits = effect_parameters(fractions, np.asarray(model.temperatures_c))
        model = ExtendedModel(model, (ButlerVolmer(jnp.asarray(logits)),))
    return CampaignFit(model, iso, int(common), votes, knees, coverage, kin_report, tuple(borrowed), search_lines)


def _with_knot_search(
    results: dict[float, IsothermalResult], data: dict[float, list[Prepared]], knots: np.ndarray,
    used: dict[float, np.ndarray], covered: dict[float, tuple[float, float]],
) -> tuple[dict[float, IsothermalResult], dict[float, list[Prepared]], np.ndarray, dict[float, np.ndarray],
           tuple[str, ...], dict[float, tuple[BranchNormals, ...]]]:
    """The results on the knots :func:`lpvjax.knot_search.search_knots` adds (the same time constants), with
    their prepared data, the campaign's knots, each temperature's, the search's report and each fit
    test's branch normal-equation blocks on its temperature's knots (for the Butler-Volmer search)."""
    records = {t: [Record(p.test.current_a, p.z, p.y) for p in ps] for t, ps in data.items()}
    lam = {t: np.real(np.diag(np.asarray(r.model.A))) for t, r in results.items()}
    found = search_knots(records, lam, knots, used, covered)
    out, prepared = dict(results), dict(data)
    for t, fit in found.fits.items():
        m, k = results[t].model, found.used[t]
        notes = m.notes + tuple(f"positive resistances (knot search): {line}" for line in fit.moved)
        new = IsothermalModel(m.temperature_c, m.dt_s, k, m.A, fit.B, m.C, fit.D, m.form, m.singular_values,
                              notes, m.soc_range)
        prepared[t] = [Prepared(p.test, p.z, p.y, scheduling_input(p.test.current_a, p.z, k)) for p in data[t]]
        out[t] = eqx.tree_at(lambda x: (x.model, x.rms_mv), results[t], (new, rms_per_test_mv(new, prepared[t])))
    return out, prepared, found.knots, found.used, found.lines, found.normals


def _with_kinetics(
    results: dict[float, IsothermalResult], data: dict[float, list[Prepared]], physical: bool,
    normals: dict[float, tuple[BranchNormals, ...]] | None = None,
) -> tuple[dict[float, IsothermalResult], dict[float, float] | None, str]:
    """The isothermal results with the Butler-Volmer search's models where it keeps them (:mod:`lpvjax.kinetics`);
    ``data`` are each temperature's fit tests prepared on its model's knots (``normals``: their branch
    blocks, if the knot search formed them).

    Returns the results, the fractions by temperature (``None``: the plain models stand) and the report.
    """
    if not physical:
        return results, None, ("Butler-Volmer series resistance: not searched with physical=False (the plain "
                               "subspace result is kept as identified); the model stays linear in current")
    try:
        kin = identify_kinetics(data, {t: r.model for t, r in results.items()}, normals=normals)
    except (LpvjaxError, np.linalg.LinAlgError, FloatingPointError, ValueError) as e:
        # the linear models stand: a search that cannot run must not cost the user the fit
        return results, None, (f"Butler-Volmer series resistance: the search failed ({type(e).__name__}: "
                               f"{str(e)[:200]}); the model stays linear in current")
    if not kin.kept:
        return results, None, kin.report
    out = {t: eqx.tree_at(lambda x: (x.model, x.rms_mv), r, (kin.models[t], rms_mv(data[t], kin.models[t], kin.fractions[t])))
           for t, r in results.items()}
    return out, dict(kin.fractions), kin.report


def _check_some_temperature_identifies(knots: np.ndarray, used: dict, covered: dict) -> None:
    """Explicit ``soc_knots`` that no temperature's fit tests can identify are an error naming them."""
    ids = np.concatenate([np.asarray(u) for u in used.values()])
    lost = [float(k) for k in knots if not np.any(np.isclose(ids, k))]
    if not lost:
        return
    zmax = max(hi for _, hi in covered.values())
    ranges = ", ".join(f"{t:g} degC: {lo:.3f}-{hi:.3f}" for t, (lo, hi) in sorted(covered.items()))
    where = (f"at or above the highest SoC that both directions reach ({zmax:.3f}, less {KNOT_MARGIN:g})"
             if all(k >= zmax - KNOT_MARGIN for k in lost) else "outside every temperature's data, or collinear "
             "with a lower knot below the data")
    raise DataError(
        f"soc_knots {lost} lie {where}, so no temperature's fit tests can identify them (SoC range exercised in "
        f"both directions: {ranges}). Remove them, or choose knots inside those ranges."
    )


def _on_campaign_knots(
    results: Sequence[IsothermalResult], used: Sequence[np.ndarray], knots: np.ndarray,
    covered: Sequence[tuple[float, float]], thin: Sequence[tuple[float, ...]],
    fit_tests: Callable[[float], Sequence[Prepared]] | None = None, fractions: dict[float, float] | None = None,
) -> tuple[tuple[IsothermalResult, ...], tuple[Coverage, ...]]:
    """Every isothermal model written on the campaign ``knots``, tied below its data (:mod:`lpvjax.coverage`);
    ``thin[a]`` are the knots temperature ``a`` dropped because its data left their channels collinear.
    With ``fit_tests`` (a temperature's prepared fit tests) and the Butler-Volmer ``fractions``, a tie
    that fits its temperature's own tests worse is undone (:func:`_ties_that_fit`)."""
    expanded = [expand_knots(r.model, knots) for r in results]
    models, ties = tie_uncovered(expanded, used)
    coverage = tuple(
        Coverage(float(r.model.temperature_c), (float(c[0]), float(c[1])), tuple(float(k) for k in u),
                 tuple(float(k) for k in knots if not np.any(np.isclose(u, k))), tied_to, nodes, tuple(th))
        for r, u, c, (tied_to, nodes), th in zip(results, used, covered, ties, thin)
    )
    iso = tuple(eqx.tree_at(lambda x: x.model, r, m) for r, m in zip(results, models))
    if fit_tests is not None:
        iso, coverage = _ties_that_fit(iso, coverage, expanded, fit_tests, fractions)
    return iso, coverage


#: A borrowed SoC shape below a temperature's data (:func:`lpvjax.coverage.tie_uncovered`) is kept unless it
#: raises that temperature's own fit RMS by more than this fraction over the constant extension.
TIE_TOLERANCE = 0.02


def _ties_that_fit(
    iso: Sequence[IsothermalResult], coverage: Sequence[Coverage], untied: Sequence[IsothermalModel],
    fit_tests: Callable[[float], Sequence[Prepared]], fractions: dict[float, float] | None,
) -> tuple[tuple[IsothermalResult, ...], tuple[Coverage, ...]]:
    """Undo each tie below a temperature's data that fits that temperature's own fit tests worse.

    A temperature's data often reach below the SoC range where both directions were exercised
    (discharge-only samples on the approach to the knee).  Its isothermal model extends its
    lowest used knot's resistances as constants there, and that extension was fitted to those
    samples; the shape borrowed from another temperature is an assumption about SoC the
    temperature has not seen, and where it has seen it, its own samples decide.  Where the
    borrowed shape raises the open-loop RMS of the temperature's fit tests (from rest, the
    Butler-Volmer fraction included) by more than :data:`TIE_TOLERANCE`, the constant extension
    stays and the coverage line says so, with both figures; a temperature with no samples below
    its lowest knot keeps the tie (it costs nothing there).  ``untied`` are the models on the
    campaign knots before the ties; ``fit_tests(T)`` gives temperature ``T``'s prepared fit tests.
    """
    iso, coverage = list(iso), list(coverage)
    for a, (r, c, plain) in enumerate(zip(iso, coverage, untied)):
        if c.tied_to_c is None:
            continue
        temp = float(r.model.temperature_c)
        frac = 0.0 if fractions is None else float(fractions.get(temp, 0.0))
        # both models are on the campaign knots: one scheduling input per test serves both
        on = [Prepared(p.test, p.z, p.y, scheduling_input(p.test.current_a, p.z, plain.knots)) for p in fit_tests(temp)]
        n = np.array([p.y.size for p in on], np.float64)

        def total_rms(model: IsothermalModel) -> float:
            return float(np.sqrt(np.sum(n * rms_mv(on, model, frac) ** 2) / np.sum(n)))

        tied_rms, plain_rms = total_rms(r.model), total_rms(plain)
        if tied_rms > (1.0 + TIE_TOLERANCE) * plain_rms:
            why = (f"the SoC shape of {c.tied_to_c:g} degC there fitted this temperature's own fit tests worse: "
                   f"{tied_rms:.3g} mV RMS against {plain_rms:.3g} mV")
            iso[a] = eqx.tree_at(lambda x: x.model, r, plain)
            coverage[a] = dataclasses.replace(c, tied_to_c=None, tied_nodes=(), tie_rejected=why)
    return tuple(iso), tuple(coverage)


#: A fit test this far (K) from the one temperature of an OCV table gets the warning of
#: :func:`_check_ocv_temperatures` (an entropic dOCV/dT of 0.1-1 mV/K makes 0.5-5 mV there).
OCV_TEMPERATURE_GAP_K = 5.0


def _check_ocv_temperatures(ocv: OCVTable, temps: Sequence[float], campaign: Campaign,
                            tests: Sequence[Test] = ()) -> None:
    """Warn when the OCV table holds one temperature and fit tests lie more than
    :data:`OCV_TEMPERATURE_GAP_K` from it: the OCV's change with temperature is then in no model.
    Warn too when the opening rests of ``tests`` (:mod:`lpvjax.rests`) read the OCV against the
    table with a significant temperature slope: the table's temperature dependence is off there."""
    slopes = [g for g in temperature_slopes(leading_rests(tests, ocv)) if g.significant]
    measured = "; ".join(g.describe() for g in slopes)
    where = campaign.path or "the campaign"
    t_ocv = np.asarray(ocv.temperature_c, np.float64)
    far = [t for t in temps if abs(t - float(t_ocv[0])) > OCV_TEMPERATURE_GAP_K] if t_ocv.size == 1 else []
    if far:
        warnings.warn(
            f"{where}: the OCV table holds one temperature ({float(t_ocv[0]):g} degC) and "
            f"the fit tests at {', '.join(f'{t:g}' for t in far)} degC lie more than {OCV_TEMPERATURE_GAP_K:g} K "
            "from it. A cell's OCV changes with temperature (an entropic dOCV/dT, typically 0.1-1 mV/K); this "
            "model does not carry it, and its slowest branch may absorb the offset in the fit tests without "
            "predicting it elsewhere. "
            + (f"The fit tests' opening rests measure it (OCV - table): {measured}. " if measured else "")
            + "Measure the OCV at those temperatures, or test for the term: lpvjax "
            "diagnose MODEL CAMPAIGN --candidates ocv_temperature.",
            DataWarning,
            stacklevel=3,
        )
    elif measured:
        warnings.warn(
            f"{where}: the fit tests' opening rests read the OCV against the table with a temperature slope "
            f"(OCV - table): {measured}. The table's temperature dependence is off by that much at that SoC; "
            "check the OCV tests there and the tests' initial SoC, or test for the term: lpvjax diagnose "
            "MODEL CAMPAIGN --candidates ocv_temperature.",
            DataWarning,
            stacklevel=3,
        )


#: R0 rising with temperature by more than this factor between neighbouring temperatures is suspicious.
R0_RISE_FACTOR = 1.5


def check_temperature_labels(model: LPVModel, campaign: Campaign | None = None, *, soc: float = 0.5) -> None:
    """Warn (:class:`~lpvjax.errors.DataWarning`) where R0 at ``soc`` rises with temperature.

    Series resistance falls as a cell warms; R0 (the mean of charge and
    discharge) growing by more than :data:`R0_RISE_FACTOR` from one fitted
    temperature to the next warmer one suggests swapped ``temperature_c``
    labels in campaign.json (or a bad test).  The warning names the two
    temperatures and their fit tests.  Identification is not changed.
    """
    temps = np.asarray(model.temperatures_c, np.float64)
    knots = np.asarray(model.knots, np.float64)
    basis = np.concatenate([[1.0], np.maximum(soc - knots, 0.0)])
    r0 = np.asarray(model.r0_coef, np.float64) @ basis  # (n_T, 2)
    r0 = r0.mean(axis=1)
    for a in range(temps.size - 1):
        lo, hi = r0[a], r0[a + 1]
        if lo > 0 and hi > 0 and hi > R0_RISE_FACTOR * lo:
            def files(t: float) -> str:
                if campaign is None:
                    return ""
                names = [x.source.rsplit("/", 1)[-1] for x in campaign.select(role="fit", temperature_c=t)]
                return f" ({', '.join(names)})" if names else ""

            where = f"{campaign.path}/campaign.json" if campaign is not None and campaign.path else "the campaign"
            warnings.warn(
                f"R0 at {soc:.0%} SoC rises from {1e3 * lo:.4g} mOhm at {temps[a]:g} degC{files(temps[a])} to "
                f"{1e3 * hi:.4g} mOhm at {temps[a + 1]:g} degC{files(temps[a + 1])}, {hi / lo:.2g} times; a cell's "
                f"resistance falls as it warms. Check the temperature_c labels of those tests in {where} "
                "(swapped?) and the tests themselves.",
                DataWarning,
                stacklevel=3,
            )


class TestScore(eqx.Module):
    """RMS voltage error (mV) of a model on one test (without its end-of-discharge knee, if trimmed)."""

    __test__ = False  # not a pytest test class

    file: str = eqx.field(static=True)
    role: str = eqx.field(static=True)
    temperature_c: float
    rms_mv: float
    rms_mv_soc_5_95: float
    knee_trimmed_s: float = 0.0

    def as_dict(self) -> dict:
        return {
            "file": self.file,
            "role": self.role,
            "temperature_c": self.temperature_c,
            "rms_mv": self.rms_mv,
            "rms_mv_soc_5_95": self.rms_mv_soc_5_95,
            "knee_trimmed_s": self.knee_trimmed_s,
        }


def rms_errors(model: LPVModel, test: Test, ocv: OCVTable, *, extrapolate: bool = False,
               trim_knee: bool = True) -> TestScore:
    """Simulate ``model`` on ``test`` from a zero state; RMS (mV) overall and over SoC 5-95 %.

    With ``trim_knee`` the test's end-of-discharge knee (:func:`lpvjax.trim.knee`), which
    identification trims too, is left out of the score; ``knee_trimmed_s`` says how much.
    """
    at = knee(test, ocv) if trim_knee else None
    scored = trim(test, at)
    sim = simulate(model, scored, ocv, extrapolate=extrapolate)
    err = np.asarray(sim.voltage_v) - scored.voltage_v
    mid = (sim.soc >= 0.05) & (sim.soc <= 0.95)
    rms_mid = float(1e3 * np.sqrt(np.mean(err[mid] ** 2))) if mid.any() else float("nan")
    name = test.source.rsplit("/", 1)[-1]
    return TestScore(name, test.role, test.temperature_c, float(1e3 * np.sqrt(np.mean(err**2))), rms_mid,
                     0.0 if at is None else at.trimmed_s)


#: A test whose C-rate in a direction exceeds the fit tests' by more than this fraction is
#: named by :func:`check_current_reach`.
CURRENT_REACH_MARGIN = 0.1


def c_rate_reach(tests: Sequence[Test]) -> dict[str, dict[str, float]]:
    """The largest C-rate (``|i| / capacity_ah``) of ``tests`` in each direction, per temperature.

    Returns ``{"25": {"charge": 1.5, "discharge": 2.0}, ...}`` (keys: the soak temperature in
    degC as text, JSON-ready; a direction a temperature's tests never take is 0).
    """
    out: dict[str, dict[str, float]] = {}
    for t in tests:
        c = np.asarray(t.current_a, np.float64) / t.capacity_ah
        d = out.setdefault(f"{t.temperature_c:g}", {"charge": 0.0, "discharge": 0.0})
        d["charge"] = max(d["charge"], float(-c.min(initial=0.0)))
        d["discharge"] = max(d["discharge"], float(c.max(initial=0.0)))
    return out


def _reach_at(reach: dict, temperature_c: float) -> dict[str, float] | None:
    at = reach.get(f"{temperature_c:g}")
    if at is not None:
        return at
    if not reach:
        return None
    return {k: max(float(v[k]) for v in reach.values()) for k in ("charge", "discharge")}


def check_current_reach(tests: Sequence[Test], reach: dict, where: str = "the campaign") -> tuple[str, ...]:
    """Warn (:class:`~lpvjax.errors.DataWarning`) about ``tests`` driven beyond the fit tests' C-rates.

    ``reach`` is :func:`c_rate_reach` of the tests a model was fitted on.  A test whose largest
    C-rate in a direction exceeds the fit tests' at its temperature (or at any temperature, when
    none was fitted at its own) by more than :data:`CURRENT_REACH_MARGIN` is simulated in
    current the model never saw: how its over-voltage grows with current there (charge-transfer
    kinetics) is an extrapolation.  Returns one line per such test (empty if none); one warning
    lists them all.
    """
    lines = []
    for t in tests:
        ref = _reach_at(reach, t.temperature_c)
        if ref is None:
            continue
        own = c_rate_reach([t])[f"{t.temperature_c:g}"]
        beyond = [f"{k} {own[k]:.2g} C against {float(ref[k]):.2g} C" for k in ("discharge", "charge")
                  if own[k] > (1.0 + CURRENT_REACH_MARGIN) * float(ref[k]) and own[k] > 0.05]
        if beyond:
            lines.append(f"{t.source.rsplit('/', 1)[-1]} ({t.temperature_c:g} degC): {', '.join(beyond)}")
    if lines:
        warnings.warn(
            f"{where}: {len(lines)} test(s) reach C-rates beyond those of the fit tests at their temperature "
            f"({'; '.join(lines)}). The model's current dependence was identified below those rates, so its "
            "error there is extrapolation in current; add fit tests that reach them to identify it.",
            DataWarning,
            stacklevel=3,
        )
    return tuple(lines)


def validate_campaign(
    model: LPVModel, campaign: Campaign, *, extrapolate: bool = False, roles: Sequence[str] = ("fit", "validate"),
    fit_reach: dict | None = None,
) -> list[TestScore]:
    """RMS errors of ``model`` on every test of ``campaign`` with one of ``roles``.

    The held-out (``validate``) tests driven beyond the C-rates the model was fitted on get a
    warning (:func:`check_current_reach`); ``fit_reach`` is :func:`c_rate_reach` of the model's
    fit tests (the model file's ``fit_c_rate_max``), by default that of this campaign's fit tests.
    """
    ocv = campaign_ocv(campaign)
    tests = [t for t in campaign.tests if t.role in roles]
    check_temperatures(model, [t.temperature_c for t in tests], extrapolate=extrapolate, what=campaign.path or "campaign")
    reach = fit_reach if fit_reach is not None else c_rate_reach(campaign.select(role="fit"))
    check_current_reach([t for t in tests if t.role == "validate"], reach, campaign.path or "the campaign")
    return [rms_errors(model, t, ocv, extrapolate=extrapolate) for t in tests]


#: Column names of :func:`rms_table` rows (the layout of Hu & Yurkovich's Table 1).
RMS_TABLE_HEADER = ("T/degC", "fit: subspace", "fit: refined", "validation: subspace", "validation: refined")


def rms_table(
    before: Sequence[TestScore],
    after: Sequence[TestScore],
    temperatures: Sequence[float] | None = None,
    *,
    field: str = "rms_mv",
) -> list[tuple[float, float | None, float | None, float | None, float | None]]:
    """RMS errors (mV) in the layout of the paper's Table 1, one row per temperature.

    ``before`` and ``after`` are :func:`validate_campaign` scores of two
    models (e.g. subspace-only and refined).  Each row is ``(temperature,
    fit before, fit after, validation before, validation after)`` (see
    :data:`RMS_TABLE_HEADER`); a cell is ``None`` where no test of that role
    exists at that temperature, and the quadratic mean of the tests' values
    where there are several.  ``temperatures`` default to all in the scores;
    ``field`` is ``"rms_mv"`` (whole test) or ``"rms_mv_soc_5_95"``.
    """
    if field not in ("rms_mv", "rms_mv_soc_5_95"):
        raise LpvjaxError(f"rms_table: field {field!r}; use 'rms_mv' or 'rms_mv_soc_5_95'.")
    if temperatures is None:
        temperatures = sorted({s.temperature_c for s in (*before, *after)})

    def cell(scores: Sequence[TestScore], temp: float, role: str) -> float | None:
        v = [float(getattr(s, field)) for s in scores if s.role == role and abs(s.temperature_c - temp) < 1e-9]
        return float(np.sqrt(np.mean(np.square(v)))) if v else None

    return [
        (float(t), cell(before, t, "fit"), cell(after, t, "fit"), cell(before, t, "validate"), cell(after, t, "validate"))
        for t in temperatures
    ]
