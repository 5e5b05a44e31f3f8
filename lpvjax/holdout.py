"""Held-out checks for campaigns with one test per temperature: a time split and leave-one-temperature-out.

Real data often hold a single long dynamic test per temperature (Plett's
A123 campaign), so "fit" and "validate" must be cut from the same tests:

- :func:`time_split`: identify (and optionally refine) on the first
  ``fraction`` of every fit test, then simulate each *whole* test open loop
  from rest and score only the part after the split, which the model never
  saw.  The later part usually reaches lower SoC than the earlier one: the
  model extrapolates there (a spline gain is constant below its lowest
  knot), and the score says so.
- :func:`leave_one_temperature_out`: for every interior temperature, fit on
  all other temperatures and score that temperature's tests with the model
  interpolated over temperature.

Both return :class:`HoldoutRow` records (RMS in mV, whole and over SoC 5-95 %).
"""

from __future__ import annotations


import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from .campaign import Campaign
from .data import Test, make_test
from .diagnose import repair
from .effects import effect_class
from .errors import LpvjaxError
from .pipeline import campaign_ocv, fit_campaign
from .simulate import simulate
from .trim import knee, trim


@dataclass(frozen=True)
class HoldoutRow:
    """Score of one held-out test.

    Attributes:
        file: the test's file name.
        temperature_c: its soak temperature (degC).
        fit_rms_mv: RMS (mV) on the part the model was fitted on (``nan`` for LOTO).
        heldout_rms_mv: RMS (mV) on the held-out part.
        heldout_rms_mv_soc_5_95: the same over samples with SoC in [5 %, 95 %].
        extrapolated_soc: the held-out part leaves the SoC range the model was identified on.
    """

    file: str
    temperature_c: float
    fit_rms_mv: float
    heldout_rms_mv: float
    heldout_rms_mv_soc_5_95: float
    extrapolated_soc: bool

    def as_dict(self) -> dict:
        """The row as a JSON-ready dict (field name -> value)."""
        return asdict(self)


def _head(test: Test, fraction: float) -> Test:
    k = int(np.searchsorted(test.time_s, test.time_s[0] + fraction * test.duration_s))
    return make_test(
        test.time_s[:k], test.current_a[:k], test.voltage_v[:k], temperature_c=test.temperature_c,
        initial_soc=test.initial_soc, capacity_ah=test.capacity_ah,
        coulombic_efficiency=test.coulombic_efficiency, role=test.role, source=test.source, extra=test.extra,
    )


def _rms(err: np.ndarray) -> float:
    return float(1e3 * np.sqrt(np.mean(err**2))) if err.size else float("nan")


def _score(model, test: Test, ocv, start_s: float, fit_rms: float) -> HoldoutRow:
    scored = trim(test, knee(test, ocv))
    lo, hi = model.soc_range  # an ExtendedModel reads its base model's range through
    sim = simulate(model, scored, ocv, extrapolate=True)
    err = np.asarray(sim.voltage_v) - scored.voltage_v
    tail = scored.time_s >= start_s
    mid = tail & (sim.soc >= 0.05) & (sim.soc <= 0.95)
    z = sim.soc[tail]
    out = bool(z.size and (z.min() < lo - 0.02 or z.max() > hi + 0.02))
    return HoldoutRow(test.source.rsplit("/", 1)[-1], test.temperature_c, fit_rms, _rms(err[tail]), _rms(err[mid]), out)


def time_split(
    campaign: Campaign,
    fraction: float = 0.6,
    *,
    refine_steps: int = 0,
    add_effects: Sequence[str] = (),
    progress: Callable[[str], None] | None = None,
    **fit_kwargs,
) -> tuple[list[HoldoutRow], object]:
    """Fit on the first ``fraction`` of every fit test, score each whole test's remainder.

    ``refine_steps > 0`` refines the subspace model on the same first parts
    (:func:`lpvjax.refine`).  ``add_effects`` names library effects
    (:data:`lpvjax.effects.EFFECTS`) to add, in turn, by :func:`lpvjax.diagnose.repair` on the
    same first parts (the base model and every effect refitted jointly): the held-out score of
    a repaired model, where the repair saw none of the scored data.  ``fit_kwargs`` go to
    :func:`~lpvjax.pipeline.fit_campaign`.  Returns the rows and the model.
    """
    if not 0.05 <= fraction <= 0.95:
        raise LpvjaxError(f"time_split: fraction = {fraction!r}; give the fitted share of each test in [0.05, 0.95].")
    if isinstance(add_effects, str):
        add_effects = (add_effects,)
    for name in add_effects:
        effect_class(name)  # an unknown name is an error before any fitting
    twice = sorted({n for n in add_effects if list(add_effects).count(n) > 1})
    if twice:
        raise LpvjaxError(f"time_split: add_effects names {', '.join(map(repr, twice))} more than once; give each "
                          "effect once.")
    ocv = campaign_ocv(campaign)
    fit_tests = campaign.select(role="fit")
    heads = tuple(_head(t, fraction) for t in fit_tests)
    head_campaign = Campaign(campaign.cell, campaign.capacity_ah, campaign.coulombic_efficiency, ocv, heads,
                             campaign.source, campaign.license, campaign.path, campaign.extra)
    fit = fit_campaign(head_campaign, progress=progress, **fit_kwargs)
    model = fit.model
    if refine_steps > 0:
        from .refine import refine

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = refine(model, heads, ocv, max_steps=refine_steps).model
    for name in add_effects:
        if progress:
            progress(f"adding {name} on the first {fraction:.0%} of each fit test (joint refit) ...")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = repair(model, heads, ocv, name).model
    rows = []
    for t, h in zip(fit_tests, heads):
        hh = trim(h, knee(h, ocv))
        fit_rms = _rms(np.asarray(simulate(model, hh, ocv, extrapolate=True).voltage_v) - hh.voltage_v)
        rows.append(_score(model, t, ocv, float(h.time_s[-1]), fit_rms))
    return rows, model


def leave_one_temperature_out(
    campaign: Campaign, *, progress: Callable[[str], None] | None = None, **fit_kwargs
) -> list[HoldoutRow]:
    """For each interior temperature: fit on the others, score its fit and validate tests."""
    ocv = campaign_ocv(campaign)
    temps = sorted({t.temperature_c for t in campaign.select(role="fit")})
    if len(temps) < 3:
        raise LpvjaxError("leave_one_temperature_out: needs fit tests at 3 or more temperatures.")
    rows = []
    for held in temps[1:-1]:
        keep = tuple(t for t in campaign.tests if abs(t.temperature_c - held) > 1e-9)
        sub = Campaign(campaign.cell, campaign.capacity_ah, campaign.coulombic_efficiency, ocv, keep,
                       campaign.source, campaign.license, campaign.path, campaign.extra)
        if progress:
            progress(f"leaving out {held:g} degC ...")
        model = fit_campaign(sub, progress=None, **fit_kwargs).model
        for t in campaign.tests:
            if abs(t.temperature_c - held) < 1e-9 and t.role in ("fit", "validate"):
                rows.append(_score(model, t, ocv, float(t.time_s[0]), float("nan")))
    return rows
