"""Synthetic test campaigns of the truth cell: :func:`make_campaign`, :func:`make_ocv_tests`, :func:`write_campaign`."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..campaign import Campaign, save_campaign
from ..data import Test, make_test
from ._profiles import drive_cycle_profile, pulse_profile, step_profile
from .a123 import CAMPAIGN_TEMPERATURES, a123_like_params
from .cell import CellParameterError, CellParams
from .hidden_effects import Effects
from .truth import simulate_cell


def _sub_seed(seed: int, *keys: int) -> int:
    """Independent, deterministic seed for one test (from the campaign seed and keys)."""
    return int(np.random.SeedSequence([int(seed), *[int(k) for k in keys]]).generate_state(1)[0])


def _temp_key(temperature_c: float) -> int:
    return int(round(float(temperature_c) * 1000.0)) + 1_000_000


def _tag(temperature_c: float) -> str:
    return f"{float(temperature_c):g}C"


def _simulated_test(
    params, effects, t, i, *, temperature_c, initial_soc, role, source, noise_std, seed, h0,
    record_temperature, extra,
) -> Test:
    v, info = simulate_cell(
        params, t, i, temperature_c=temperature_c, initial_soc=initial_soc, effects=effects,
        noise_std=noise_std, seed=seed, initial_hysteresis=h0,
    )
    return make_test(
        t,
        info.measured_current_a,
        v,
        temperature_c=temperature_c,
        initial_soc=initial_soc,
        capacity_ah=params.capacity_ah,
        coulombic_efficiency=params.coulombic_efficiency,
        role=role,
        measured_temperature_c=info.temperature_c.copy() if record_temperature else None,
        source=source,
        extra=extra,
    )


def make_ocv_tests(
    params: CellParams | None = None,
    temperatures: Sequence[float] = CAMPAIGN_TEMPERATURES,
    *,
    effects: Effects | None = None,
    c_rate: float = 1.0 / 30.0,
    dt_s: float = 10.0,
    rest_s: float = 600.0,
    noise_std: float = 0.0,
    seed: int = 0,
    apply_sensor_offset: bool = False,
) -> tuple[Test, ...]:
    """Raw slow-rate OCV tests (role ``"ocv-test"``): a full discharge and a full charge per temperature.

    Discharge test: ``rest_s`` at 100 % SoC, constant current ``c_rate`` (C,
    default C/30) down to exactly 0 % SoC, ``rest_s`` of rest; the cell came
    from a full charge (hysteresis state +1).  Charge test: the mirror image
    from 0 % (hysteresis -1) up to 100 %, the charge current raised by
    ``1/eta`` so it ends exactly full.  The cell's R0 and RC branches and all
    ``effects`` are active, except the sensor offset unless
    ``apply_sensor_offset`` (at C/30 a 15 mA bias drifts the counted SoC by
    ~20 % and the test would be rejected).  Sampled every ``dt_s`` s; the
    cell's :func:`true_ocv` at each temperature is what
    :func:`lpvjax.ocv.extract_ocv` should recover.
    """
    params = a123_like_params(temperatures) if params is None else params
    effects = Effects() if effects is None else effects
    if not apply_sensor_offset:
        effects = dataclasses.replace(effects, soc_drift=None)
    q, eta = params.capacity_ah, params.coulombic_efficiency
    n_rest = int(round(rest_s / dt_s))
    n_cc = int(np.ceil(3600.0 / (c_rate * dt_s) - 1e-9))
    i_dis = 3600.0 * q / (n_cc * dt_s)
    tests = []
    for temp in temperatures:
        for k, (sign, z0, h0, kind) in enumerate(((1.0, 1.0, 1.0, "dis"), (-1.0, 0.0, -1.0, "chg"))):
            amp = i_dis if sign > 0 else i_dis / eta
            i = np.concatenate([np.zeros(n_rest), np.full(n_cc, sign * amp), np.zeros(n_rest)])
            t = dt_s * np.arange(i.size, dtype=np.float64)
            tests.append(
                _simulated_test(
                    params, effects, t, i, temperature_c=float(temp), initial_soc=z0, role="ocv-test",
                    source=f"ocv_{kind}_{_tag(temp)}.csv", noise_std=noise_std,
                    seed=_sub_seed(seed, 3 + k, _temp_key(temp)), h0=h0, record_temperature=False,
                    extra=(("profile", json.dumps(f"ocv-{kind}")),),
                )
            )
    return tuple(tests)


def make_campaign(
    temperatures: Sequence[float] = CAMPAIGN_TEMPERATURES,
    *,
    seed: int = 0,
    noise_std: float = 1e-3,
    effects: Effects | None = None,
    params: CellParams | None = None,
    validate_temperatures: Sequence[float] | None = None,
    drive_cycle_temperatures: Sequence[float] = (),
    ocv_tests: bool = False,
    record_temperature: bool = False,
    dt_s: float = 1.0,
) -> Campaign:
    """The synthetic "A123-like" test campaign: a validated :class:`~lpvjax.campaign.Campaign`.

    - At every temperature (degC) a :func:`step_profile` test, 90 % -> 10 %
      SoC, role ``"fit"`` (``step_<T>C.csv``).
    - At every ``validate_temperatures`` (default: the temperatures in
      15..45 degC) a :func:`pulse_profile` test, 90 % -> 50 %, role
      ``"validate"`` (``pulse_<T>C.csv``); at every
      ``drive_cycle_temperatures`` a :func:`drive_cycle_profile` test from
      90 %, role ``"validate"`` (``drive_<T>C.csv``).
    - With ``ocv_tests``, the :func:`make_ocv_tests` pair per temperature.

    Each test starts at rest (RC branches at 0 V) after the cell was
    discharged to its start SoC (hysteresis state -1).  The cell is
    ``params`` (default :func:`a123_like_params` at these temperatures) with
    the hidden ``effects``; ``noise_std`` (V) is the voltage noise.  The
    recorded current includes any sensor offset; with
    ``record_temperature`` the cell temperature is stored as the
    ``temperature_c`` column.  The campaign's OCV table is the cell's plain
    table (what an experimenter would be given: it does not contain the
    entropic term); compare with :func:`true_ocv_table`.  Every profile and
    noise draw is deterministic from ``seed`` (and independent of which
    other tests are requested).
    """
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise CellParameterError(f"make_campaign: seed = {seed!r} must be a non-negative integer.")
    temperatures = tuple(float(t) for t in temperatures)
    if not temperatures:
        raise CellParameterError("make_campaign: give at least one temperature (degC).")
    params = a123_like_params(temperatures) if params is None else params
    effects = Effects() if effects is None else effects
    if validate_temperatures is None:
        validate_temperatures = tuple(t for t in temperatures if 15.0 <= t <= 45.0)
    q, eta = params.capacity_ah, params.coulombic_efficiency
    common = dict(noise_std=noise_std, h0=-1.0, record_temperature=record_temperature)
    tests = []
    plans = (
        [("step", "fit", 0, t) for t in temperatures]
        + [("pulse", "validate", 1, t) for t in validate_temperatures]
        + [("drive", "validate", 2, t) for t in drive_cycle_temperatures]
    )
    for kind, role, code, temp in plans:
        ps, ns = _sub_seed(seed, code, _temp_key(temp), 0), _sub_seed(seed, code, _temp_key(temp), 1)
        if kind == "step":
            t, i = step_profile(q, seed=ps, dt_s=dt_s, coulombic_efficiency=eta)
        elif kind == "pulse":
            t, i = pulse_profile(q, seed=ps, dt_s=dt_s, coulombic_efficiency=eta)
        else:
            t, i = drive_cycle_profile(q, seed=ps, dt_s=dt_s)
        tests.append(
            _simulated_test(
                params, effects, t, i, temperature_c=float(temp), initial_soc=0.9, role=role,
                source=f"{kind}_{_tag(temp)}.csv", seed=ns, extra=(("profile", json.dumps(kind)),), **common,
            )
        )
    if ocv_tests:
        tests += make_ocv_tests(params, temperatures, effects=effects, noise_std=noise_std, seed=seed)
    meta = {
        "generator": "lpvjax.synthetic.make_campaign",
        "seed": int(seed),
        "noise_std_v": float(noise_std),
        "effects": effects.to_dict(),
    }
    return Campaign(
        cell=params.name,
        capacity_ah=q,
        coulombic_efficiency=eta,
        ocv=params.ocv,
        tests=tuple(tests),
        source=f"synthetic: lpvjax.synthetic.make_campaign(seed={seed}, noise_std={noise_std:g}, "
        f"effects={list(effects.enabled)})",
        license="synthetic data generated by lpvjax (MIT); no restrictions",
        extra=(("synthetic", json.dumps(meta)),),
    )


def write_campaign(path: str | os.PathLike, **kwargs) -> Path:
    """Generate :func:`make_campaign` (``**kwargs`` passed on) and write it as a campaign folder.

    Returns the folder (created if needed); see :func:`lpvjax.campaign.save_campaign`.
    """
    return save_campaign(make_campaign(**kwargs), path)
