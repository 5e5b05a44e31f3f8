"""The truth simulator: exact (numpy, no JAX) simulation of the synthetic RC cell with its hidden effects.

See :mod:`lpvjax.synthetic` for the model equations.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np
from jaxtyping import Float

from .._constants import FARADAY, KELVIN, R_GAS
from ..errors import DataError
from ._evaluate import (
    arrhenius,
    entropic_term_v,
    r0_ohm,
    r_branch_ohm,
    table_ocv_v,
    tau_branch_s,
)
from ._profiles import linear_recurrence
from .cell import CellParameterError, CellParams
from .hidden_effects import Effects, Hysteresis, SolidDiffusion


class SimInfo(eqx.Module):
    """The truth behind one simulation; arrays of shape (N,) unless noted (SI units).

    Attributes:
        soc: true SoC (fraction) at each sample, from the true current.
        current_a: true current through the cell (A, positive on discharge).
        measured_current_a: current the cycler records (A): true + sensor offset.
        temperature_c: cell temperature (degC); the ambient unless self-heating.
        ocv_v: equilibrium potential OCV(z, T) + entropic term (V), no hysteresis.
        hysteresis_state: Plett's h (-1 .. 1); zeros without hysteresis.
        hysteresis_v: ``M h + M0 s`` (V).
        ohmic_v: instantaneous drop (V): ``R0 i``, or the Butler-Volmer form.
        branch_v: RC-branch voltages (V), shape (n_branches [+ 1 slow branch], N);
            positive on discharge.
        overvoltage_v: true over-voltage ``V_clean - ocv_v`` (V), hysteresis included.
        voltage_clean_v: terminal voltage before measurement noise (V).
        r0_ohm: small-signal series resistance at each sample (ohm).
        heat_w: Joule heat generated in the cell (W).
        iterations: fixed-point iterations used for self-heating (1 without it).
    """

    soc: np.ndarray
    current_a: np.ndarray
    measured_current_a: np.ndarray
    temperature_c: np.ndarray
    ocv_v: np.ndarray
    hysteresis_state: np.ndarray
    hysteresis_v: np.ndarray
    ohmic_v: np.ndarray
    branch_v: np.ndarray
    overvoltage_v: np.ndarray
    voltage_clean_v: np.ndarray
    r0_ohm: np.ndarray
    heat_w: np.ndarray
    iterations: int = eqx.field(default=1, static=True)


def _check_inputs(time_s, current_a, temperature_c, initial_soc, noise_std, initial_hysteresis):
    t = np.asarray(time_s, np.float64)
    i = np.asarray(current_a, np.float64)
    if t.ndim != 1 or t.size < 2:
        raise DataError(f"simulate_cell: time_s must be 1-D with at least 2 samples, got shape {t.shape}.")
    if i.shape != t.shape:
        raise DataError(
            f"simulate_cell: current_a has shape {i.shape}, time_s {t.shape}; give one current per time stamp."
        )
    for name, x in (("time_s", t), ("current_a", i)):
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            raise DataError(f"simulate_cell: '{name}', sample {bad[0]}: value {x[bad[0]]!r} is not finite.")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise DataError(
            f"simulate_cell: 'time_s', sample {k}: {t[k]!r} s is not after {t[k - 1]!r} s; time must be "
            "strictly increasing."
        )
    if not (np.isfinite(temperature_c) and -100.0 < temperature_c < 200.0):
        raise DataError(f"simulate_cell: temperature_c = {temperature_c!r} must be degrees Celsius.")
    if not (0.0 <= initial_soc <= 1.0):
        raise DataError(f"simulate_cell: initial_soc = {initial_soc!r} must be a fraction in [0, 1].")
    if not (np.isfinite(noise_std) and noise_std >= 0):
        raise DataError(f"simulate_cell: noise_std = {noise_std!r} must be a non-negative voltage (V).")
    if not (-1.0 <= initial_hysteresis <= 1.0):
        raise DataError(f"simulate_cell: initial_hysteresis = {initial_hysteresis!r} must be in [-1, 1].")
    return t, i


def _hysteresis(p: CellParams, h: Hysteresis | None, i, dt, eta_k, h0: float):
    """(h, M h + M0 s) of Plett's model; zeros when off."""
    if h is None:
        z = np.zeros_like(i)
        return z, z
    a = np.exp(-np.abs(eta_k[:-1] * i[:-1] * h.gamma * dt / (3600.0 * p.capacity_ah)))
    state = linear_recurrence(a, -(1.0 - a) * np.sign(i[:-1]), h0)
    flowing = i != 0.0
    last = np.maximum.accumulate(np.where(flowing, np.arange(i.size), -1))
    s = np.where(last >= 0, -np.sign(i[np.maximum(last, 0)]), np.sign(h0))
    return state, h.m_v * state + h.m0_v * s


def _surface_ocv_shift(p: CellParams, sd: SolidDiffusion, i, z, dt, eta_k, temp_c):
    """``OCV(z - dz) - OCV(z)`` (V): the surface SoC's lag ``dz`` behind the bulk (from rest).

    A surface SoC beyond the table's SoC range reads the table's end segments extended
    linearly, as :class:`lpvjax.ocv.OCVTable` does with ``extrapolate=True`` (near empty at a
    high current the surface empties before the bulk: the voltage falls steeply, and a
    cycler's cut-off stops the test).
    """
    tau = sd.tau_s * arrhenius(sd.tau_ea_j_per_mol, temp_c, p.t_ref_c)
    lam = np.exp(-dt / tau[:-1])
    rate = eta_k[:-1] * i[:-1] / (3600.0 * p.capacity_ah)
    dz = linear_recurrence(lam, (1.0 - lam) * sd.gain * tau[:-1] * rate, 0.0)
    return _extended_table_ocv_v(p, z - dz, temp_c) - table_ocv_v(p.ocv, z, temp_c)


def _extended_table_ocv_v(p: CellParams, z, temp_c):
    """The OCV table at ``z`` (V), its first and last segments extended linearly beyond its SoC range."""
    soc = np.asarray(p.ocv.soc, np.float64)
    inside = np.clip(z, soc[0], soc[-1])
    out = table_ocv_v(p.ocv, inside, temp_c)
    for a, b, edge in ((0, 1, z < soc[0]), (-2, -1, z > soc[-1])):
        if edge.any():
            va, vb = (table_ocv_v(p.ocv, np.full(z.shape, soc[k]), temp_c) for k in (a, b))
            out = np.where(edge, out + (z - inside) * (vb - va) / (soc[b] - soc[a]), out)
    return out


def _electrical(p: CellParams, effects: Effects, i, z, charge, dt, temp_c):
    """Ohmic drop, branch voltages and Joule heat for a given cell-temperature trajectory."""
    r0 = r0_ohm(p, z, temp_c, charge)
    bv = effects.current_dependent_resistance
    if bv is None:
        ohmic = r0 * i
    else:
        b = R_GAS * (temp_c + KELVIN) / (bv.alpha * FARADAY)
        ohmic = (1.0 - bv.fraction) * r0 * i + b * np.arcsinh(bv.fraction * r0 * i / b)
    rs, taus = [], []
    for j in range(p.n_branches):
        rs.append(r_branch_ohm(p, j, z, temp_c, charge))
        taus.append(tau_branch_s(p, j, z, temp_c, effects))
    sb = effects.missing_slow_branch
    if sb is not None:
        rs.append(sb.r_ohm * arrhenius(sb.r_ea_j_per_mol, temp_c, p.t_ref_c) * np.ones_like(z))
        taus.append(sb.tau_s * arrhenius(sb.tau_ea_j_per_mol, temp_c, p.t_ref_c) * np.ones_like(z))
    if rs:
        r, tau = np.stack(rs), np.stack(taus)
        lam = np.exp(-dt / tau[:, :-1])
        branch = linear_recurrence(lam, r[:, :-1] * (1.0 - lam) * i[:-1], 0.0)
        heat = i * ohmic + np.sum(np.divide(branch**2, r, out=np.zeros_like(r), where=r > 0), axis=0)
    else:
        branch = np.zeros((0, i.size))
        heat = i * ohmic
    return r0, ohmic, branch, heat


def simulate_cell(
    params: CellParams,
    time_s: Float[np.ndarray, " time"],
    current_a: Float[np.ndarray, " time"],
    *,
    temperature_c: float,
    initial_soc: float,
    effects: Effects | None = None,
    noise_std: float = 0.0,
    seed: int = 0,
    initial_hysteresis: float = 0.0,
) -> tuple[np.ndarray, SimInfo]:
    """Terminal voltage (V) of the truth cell driven by ``current_a`` (A, positive on discharge).

    ``time_s`` (s) is strictly increasing, uniform or not; ``current_a`` is
    the *true* current, sample ``k``'s value holding over
    ``[t_k, t_{k+1})``.  ``temperature_c`` (degC) is the ambient / soak
    temperature (the cell starts at it), ``initial_soc`` the SoC of sample
    0.  The cell starts at rest: every RC branch at 0 V;
    ``initial_hysteresis`` is Plett's ``h`` at sample 0 (-1: the cell came
    from a discharge, +1: from a charge; the instantaneous term starts at
    ``sign(h0)``).  ``noise_std`` (V) adds white Gaussian measurement noise
    drawn from ``numpy.random.default_rng(seed)``.

    Returns ``(voltage_v, info)``: the measured voltage, shape (N,), and a
    :class:`SimInfo` with the true SoC, branch voltages, hysteresis state,
    cell temperature, over-voltage and the recorded current (true current
    plus any sensor offset: what a cycler would store).

    Raises :class:`~lpvjax.errors.DataError` for malformed arrays or when
    the true SoC leaves the OCV table's SoC range (it names the sample).
    """
    effects = Effects() if effects is None else effects
    t, i = _check_inputs(time_s, current_a, float(temperature_c), float(initial_soc), float(noise_std),
                         float(initial_hysteresis))
    p = params
    dt = np.diff(t)
    eta_k = np.where(i < 0.0, p.coulombic_efficiency, 1.0)
    z = float(initial_soc) - np.concatenate([[0.0], np.cumsum(eta_k[:-1] * i[:-1] * dt)]) / (3600.0 * p.capacity_ah)
    lo, hi = p.ocv.soc_range
    bad = np.flatnonzero((z < lo - 1e-9) | (z > hi + 1e-9))
    if bad.size:
        k = int(bad[0])
        raise DataError(
            f"simulate_cell: sample {k} (t = {t[k]:g} s): true SoC {z[k]:.4f} leaves the OCV table's SoC "
            f"range [{lo:g}, {hi:g}] (initial_soc {initial_soc:g}, capacity {p.capacity_ah:g} Ah). Start at "
            "another SoC, move less charge, or check the current sign (positive on discharge)."
        )
    z = np.clip(z, lo, hi)
    charge = i < 0.0
    h_state, h_v = _hysteresis(p, effects.hysteresis, i, dt, eta_k, float(initial_hysteresis))

    t_amb = float(temperature_c)
    temp = np.full_like(z, t_amb)
    sh = effects.self_heating
    iterations = 1
    r0, ohmic, branch, heat = _electrical(p, effects, i, z, charge, dt, temp)
    if sh is not None:
        a = np.exp(-dt * sh.h_a_w_per_k / sh.heat_capacity_j_per_k)
        for iterations in range(2, 502):
            new = t_amb + linear_recurrence(a, (1.0 - a) * heat[:-1] / sh.h_a_w_per_k, 0.0)
            change = float(np.max(np.abs(new - temp)))
            temp = new
            r0, ohmic, branch, heat = _electrical(p, effects, i, z, charge, dt, temp)
            if change < 1e-11 or not np.all(np.isfinite(temp)) or np.max(temp) > 200.0:
                break
        if not change < 1e-11:
            raise CellParameterError(
                f"simulate_cell: the self-heating temperature did not converge (last change {change:.3g} K, "
                f"peak {np.max(temp):.4g} degC): thermal runaway. Raise SelfHeating.h_a_w_per_k or lower "
                "the current."
            )
    ocv = table_ocv_v(p.ocv, z, temp) + entropic_term_v(effects, z, temp)
    sd = effects.solid_diffusion
    if sd is not None:  # the terminals see the equilibrium potential of the particles' surface
        ocv = ocv + _surface_ocv_shift(p, sd, i, z, dt, eta_k, temp)
    clean = ocv + h_v - ohmic - np.sum(branch, axis=0)
    voltage = clean.copy()
    if noise_std > 0:
        voltage += float(noise_std) * np.random.default_rng(seed).standard_normal(clean.size)
    offset = 0.0 if effects.soc_drift is None else float(effects.soc_drift.offset_a)
    info = SimInfo(
        soc=z,
        current_a=i,
        measured_current_a=i + offset,
        temperature_c=temp,
        ocv_v=ocv,
        hysteresis_state=h_state,
        hysteresis_v=h_v,
        ohmic_v=ohmic,
        branch_v=branch,
        overvoltage_v=clean - ocv,
        voltage_clean_v=clean,
        r0_ohm=r0,
        heat_w=heat,
        iterations=iterations,
    )
    return voltage, info
