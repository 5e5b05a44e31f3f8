"""Synthetic cells with known truth and switchable hidden effects.

This module is the *truth generator* of lpvjax: an RC equivalent-circuit
cell simulated exactly (numpy, no JAX), with hidden effects that the plain
LPV model of Hu & Yurkovich (2011) does not contain, current profiles like
the paper's, and a built-in "A123-like" test campaign.

The plain model
---------------
For sample ``k`` at time ``t_k`` with current ``i_k`` (A, positive on
discharge) holding over ``[t_k, t_{k+1})`` (zero-order hold, the convention
of :mod:`lpvjax.data`), SoC ``z_k`` (fraction) and cell temperature ``T_k``
(degC)::

    V_k = OCV(z_k, T_k) - R0(z_k, T_k, d_k) i_k - sum_j v_jk
    v_j,k+1 = lam_jk v_jk + R_j(z_k, T_k, d_k) (1 - lam_jk) i_k,
    lam_jk = exp(-(t_{k+1} - t_k) / tau_j(T_k))
    z_k+1 = z_k - eta_k i_k (t_{k+1} - t_k) / (3600 Q)

- the branch update is the exact ZOH discretisation over each sample's own
  ``dt`` (non-uniform sampling is exact), with the parameters frozen at
  their sample-``k`` values; every branch starts at 0 V (the cell has
  rested), so ``V_0 = OCV - R0 i_0``;
- ``eta_k`` is the coulombic efficiency when ``i_k < 0`` and 1 otherwise,
  exactly as :func:`lpvjax.data.soc` counts;
- direction ``d_k`` is *charge* when ``i_k < 0`` and *discharge* otherwise;
  at rest (``i_k = 0``) the discharge values are used, which multiply zero
  current, so the choice only matters for the self-heating term;
- ``R0``, ``R_j`` are tabulated at ``t_ref_c`` on ``soc_knots`` for each
  direction and interpolated linearly in SoC (constant beyond the end
  knots), so a linear-spline model with knots among ``soc_knots`` can
  represent them exactly; every resistance and time constant follows
  Arrhenius: ``X(T) = X_ref exp(Ea / R_gas (1 / T_K - 1 / T_ref_K))``;
- ``OCV(z, T)`` is the cell's :class:`~lpvjax.ocv.OCVTable`, linear in SoC
  and in temperature (linearly extrapolated outside the table's temperature
  range; a SoC outside its range is an error).

Hidden effects (:class:`Effects`, each off unless given)
--------------------------------------------------------
:class:`Hysteresis` (Plett's one-state model), :class:`EntropicOCV`
(``dOCV/dT(z) (T - T_ref)``), :class:`ButlerVolmer` (charge-transfer part of
``R0`` replaced by ``b asinh``), :class:`SlowBranch` (a third RC branch,
``tau ~ 2000 s``), :class:`SocTimeConstants` (``tau_j(z)``),
:class:`SelfHeating` (lumped thermal model feeding the cell temperature back
into every Arrhenius term and the entropic term) and :class:`SensorOffset`
(the recorded current is the true current plus a bias).  Defaults are sized
for a 2.3 Ah LFP cell; see each class.

Everything but self-heating is solved without a loop over samples (the
linear recursions by a log-depth prefix scan); with self-heating the
temperature trajectory is found by a fixed-point (Picard) iteration of that
same vectorised solution, which converges to the sequential solution of the
causal model (to 1e-11 K; typically 5-20 iterations).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import equinox as eqx
import numpy as np
from jaxtyping import Float

from ._profiles import (
    drive_cycle_profile,
    hppc_profile,
    linear_recurrence,
    pulse_profile,
    step_profile,
)
from ..campaign import Campaign, save_campaign
from ..data import Test, make_test
from ..errors import DataError, LpvjaxError
from ..ocv import OCVTable, make_ocv_table

__all__ = [
    "ButlerVolmer",
    "CellParameterError",
    "CellParams",
    "Effects",
    "EntropicOCV",
    "Hysteresis",
    "SelfHeating",
    "SensorOffset",
    "SimInfo",
    "SlowBranch",
    "SocTimeConstants",
    "TrueParameters",
    "a123_like_ocv",
    "a123_like_params",
    "drive_cycle_profile",
    "hppc_profile",
    "make_campaign",
    "make_cell_params",
    "make_ocv_tests",
    "pulse_profile",
    "simulate_cell",
    "step_profile",
    "true_model",
    "true_ocv",
    "true_ocv_table",
    "true_parameters",
    "write_campaign",
]

from .._constants import FARADAY as FARADAY
from .._constants import KELVIN as KELVIN
from .._constants import R_GAS as R_GAS

#: Index of the discharge / charge rows of the direction-dependent tables.
DISCHARGE, CHARGE = 0, 1
#: Temperatures (degC) of the built-in campaign.
CAMPAIGN_TEMPERATURES = (-5.0, 0.0, 5.0, 15.0, 25.0, 35.0, 45.0)


class CellParameterError(LpvjaxError):
    """A synthetic cell's parameters or an effect's configuration are invalid."""


# --------------------------------------------------------------------------
# cell parameters


class CellParams(eqx.Module):
    """Parameters of the truth RC cell (SI units, numpy float64).

    Attributes:
        capacity_ah: capacity Q (Ah) used for coulomb counting.
        coulombic_efficiency: eta, applied to charging current only.
        ocv: OCV (V) table over SoC x temperature (degC); it must cover SoC
            the simulation reaches.
        soc_knots: strictly increasing SoC knots of the resistance tables,
            shape (n_knots,); the tables are linear in between and constant
            beyond the end knots.
        r0_ohm: series resistance R0 (ohm) at ``t_ref_c``, shape
            (2, n_knots): row 0 discharge, row 1 charge.
        r_ohm: branch resistances R_j (ohm) at ``t_ref_c``, shape
            (n_branches, 2, n_knots) (direction rows as for ``r0_ohm``).
        tau_s: branch time constants tau_j (s) at ``t_ref_c``, shape (n_branches,).
        r0_ea_j_per_mol: Arrhenius activation energy of R0 (J/mol).
        r_ea_j_per_mol: activation energies of R_j (J/mol), shape (n_branches,).
        tau_ea_j_per_mol: activation energies of tau_j (J/mol), shape (n_branches,).
        t_ref_c: reference temperature (degC) of the tables.
        name: description of the cell.
    """

    capacity_ah: float
    coulombic_efficiency: float
    ocv: OCVTable
    soc_knots: np.ndarray
    r0_ohm: np.ndarray
    r_ohm: np.ndarray
    tau_s: np.ndarray
    r0_ea_j_per_mol: float
    r_ea_j_per_mol: np.ndarray
    tau_ea_j_per_mol: np.ndarray
    t_ref_c: float = 25.0
    name: str = eqx.field(default="synthetic RC cell", static=True)

    def __check_init__(self):
        k = np.asarray(self.soc_knots)
        n_b = np.asarray(self.tau_s).shape[0] if np.ndim(self.tau_s) == 1 else -1

        def bad(msg):
            raise CellParameterError(f"CellParams: {msg} (build it with make_cell_params).")

        if k.ndim != 1 or k.size < 1 or np.any(np.diff(k) <= 0) or not np.all(np.isfinite(k)):
            bad("soc_knots must be a 1-D strictly increasing array of finite SoC values")
        if n_b < 0:
            bad(f"tau_s must be 1-D (one time constant per branch), got shape {np.shape(self.tau_s)}")
        for name, arr, shape in (
            ("r0_ohm", self.r0_ohm, (2, k.size)),
            ("r_ohm", self.r_ohm, (n_b, 2, k.size)),
            ("r_ea_j_per_mol", self.r_ea_j_per_mol, (n_b,)),
            ("tau_ea_j_per_mol", self.tau_ea_j_per_mol, (n_b,)),
        ):
            if np.shape(arr) != shape:
                bad(f"{name} has shape {np.shape(arr)}, expected {shape} (branches x directions x knots)")
            if not np.all(np.isfinite(arr)):
                bad(f"{name} holds non-finite values")
        for name, arr in (("r0_ohm", self.r0_ohm), ("r_ohm", self.r_ohm), ("tau_s", self.tau_s)):
            if np.any(np.asarray(arr) <= 0) or not np.all(np.isfinite(arr)):
                bad(f"{name} must be positive and finite (ohm / s), got {np.asarray(arr)!r}")
        if not (np.isfinite(self.capacity_ah) and self.capacity_ah > 0):
            bad(f"capacity_ah = {self.capacity_ah!r} must be a positive number of Ah")
        if not (0.0 < self.coulombic_efficiency <= 1.0):
            bad(f"coulombic_efficiency = {self.coulombic_efficiency!r} must be in (0, 1]")

    @property
    def n_branches(self) -> int:
        """Number of RC branches of the plain model."""
        return int(np.asarray(self.tau_s).shape[0])


def make_cell_params(
    capacity_ah: float = 2.3,
    ocv: OCVTable | float = 3.3,
    r0_ohm=0.01,
    r_ohm=(),
    tau_s=(),
    *,
    soc_knots=None,
    coulombic_efficiency: float = 1.0,
    r0_ea_j_per_mol: float = 0.0,
    r_ea_j_per_mol=0.0,
    tau_ea_j_per_mol=0.0,
    t_ref_c: float = 25.0,
    name: str = "synthetic RC cell",
) -> CellParams:
    """Build validated :class:`CellParams`, broadcasting simple inputs.

    - ``ocv``: an :class:`~lpvjax.ocv.OCVTable`, or a number (V) for a flat
      OCV on SoC [0, 1] at every temperature.
    - ``r0_ohm`` (ohm): scalar (both directions, flat in SoC), shape (2,)
      (``[discharge, charge]``, flat), or (2, n_knots).
    - ``r_ohm`` (ohm): shape (n_branches,), (n_branches, 2) or
      (n_branches, 2, n_knots); ``tau_s`` (s): shape (n_branches,).
    - ``soc_knots``: needed only for SoC-dependent tables (default ``[0, 1]``).
    - activation energies (J/mol): scalar or one per branch; 0 means no
      temperature dependence.
    """
    tau = np.atleast_1d(np.asarray(tau_s, np.float64)).reshape(-1)
    n_b = tau.size
    r = np.asarray(r_ohm, np.float64)
    r0 = np.asarray(r0_ohm, np.float64)
    if soc_knots is None:
        if r0.ndim == 2 or r.ndim == 3:
            raise CellParameterError(
                "make_cell_params: SoC-dependent resistance tables need soc_knots (the SoC of each "
                "table column)."
            )
        knots = np.array([0.0, 1.0])
    else:
        knots = np.asarray(soc_knots, np.float64)
    n_k = knots.size
    if r0.ndim == 0:
        r0 = np.full((2, n_k), float(r0))
    elif r0.shape == (2,):
        r0 = np.repeat(r0[:, None], n_k, axis=1)
    if r.size == 0 and n_b == 0:
        r = np.zeros((0, 2, n_k))
    elif r.ndim == 1:
        r = np.broadcast_to(r[:, None, None], (r.shape[0], 2, n_k)).copy()
    elif r.ndim == 2:
        r = np.broadcast_to(r[:, :, None], (*r.shape, n_k)).copy()
    if r.shape[:1] != (n_b,):
        raise CellParameterError(
            f"make_cell_params: r_ohm describes {r.shape[0] if r.ndim else 1} branch(es) but tau_s "
            f"{n_b}; give one resistance and one time constant per RC branch."
        )
    if isinstance(ocv, OCVTable):
        table = ocv
    else:
        v = float(ocv)
        table = make_ocv_table([0.0, 1.0], 25.0, [v, v])
    return CellParams(
        capacity_ah=float(capacity_ah),
        coulombic_efficiency=float(coulombic_efficiency),
        ocv=table,
        soc_knots=knots,
        r0_ohm=r0,
        r_ohm=r,
        tau_s=tau,
        r0_ea_j_per_mol=float(r0_ea_j_per_mol),
        r_ea_j_per_mol=np.broadcast_to(np.asarray(r_ea_j_per_mol, np.float64), (n_b,)).copy(),
        tau_ea_j_per_mol=np.broadcast_to(np.asarray(tau_ea_j_per_mol, np.float64), (n_b,)).copy(),
        t_ref_c=float(t_ref_c),
        name=name,
    )


# --------------------------------------------------------------------------
# hidden effects


def _require(cfg, name: str, ok: bool, what: str) -> None:
    if not ok:
        raise CellParameterError(f"{type(cfg).__name__}.{name} = {getattr(cfg, name)!r}: give {what}.")


def _require_table(cfg, kname: str, knots, vname: str, values) -> None:
    k = np.asarray(knots, np.float64)
    if k.ndim != 1 or k.size < 1 or np.any(np.diff(k) <= 0):
        raise CellParameterError(f"{type(cfg).__name__}.{kname} must be strictly increasing SoC values.")
    if np.shape(values) != k.shape:
        raise CellParameterError(
            f"{type(cfg).__name__}.{vname} has {np.size(values)} values but {kname} {k.size}; give one per knot."
        )


class Hysteresis(eqx.Module):
    """Plett's one-state hysteresis: ``V += M h + M0 s``.

    ``h_{k+1} = a_k h_k - (1 - a_k) sign(i_k)`` with
    ``a_k = exp(-|eta_k i_k gamma dt_k / (3600 Q)|)``, so ``h`` tends to -1
    on discharge and +1 on charge (e-folding every ``1/gamma`` of SoC
    moved), and ``s_k = -sign(i_k)`` while current flows, held at rest.
    Saturated, the charge curve lies ``2 (M + M0)`` above the discharge
    curve.  Defaults: ``M = 15 mV``, ``M0 = 3 mV``, ``gamma = 40`` (LFP).
    The initial ``h`` is an argument of :func:`simulate_cell`.
    """

    m_v: float = 0.015
    m0_v: float = 0.003
    gamma: float = 40.0

    def __check_init__(self):
        _require(self, "gamma", self.gamma >= 0, "a non-negative rate (per unit SoC)")


class EntropicOCV(eqx.Module):
    """Entropic OCV term ``V += dOCV/dT(z) (T - t_ref_c)`` (T: cell temperature).

    ``dOCV/dT`` (V/K) is interpolated linearly on ``soc_knots``; the default
    LFP-like shape runs from -0.30 mV/K at empty through +0.20 mV/K at half
    charge to +0.15 mV/K at full (about +-4 mV at 5 or 45 degC).
    """

    soc_knots: tuple[float, ...] = (0.0, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9, 1.0)
    dudt_v_per_k: tuple[float, ...] = (-0.30e-3, -0.10e-3, 0.05e-3, 0.15e-3, 0.20e-3, 0.15e-3, 0.10e-3, 0.15e-3)
    t_ref_c: float = 25.0

    def __check_init__(self):
        _require_table(self, "soc_knots", self.soc_knots, "dudt_v_per_k", self.dudt_v_per_k)


class ButlerVolmer(eqx.Module):
    """Current-dependent charge-transfer resistance (symmetric Butler-Volmer).

    The part ``fraction * R0`` of the series resistance becomes the
    overpotential ``b asinh(fraction R0 i / b)`` with ``b = R_gas T_K /
    (alpha F)`` (i.e. ``b asinh(i / (2 i0))`` with exchange current
    ``i0 = b / (2 fraction R0)``): identical to ``fraction R0 i`` for small
    current, smaller in magnitude for large current.  Default
    ``fraction = 0.4``, ``alpha = 0.5``: for the A123-like cell at 50 % SoC
    4.6 mV less drop at 5C and 25 degC, 12 mV less at 2C and -5 degC.
    """

    fraction: float = 0.4
    alpha: float = 0.5

    def __check_init__(self):
        _require(self, "fraction", 0.0 <= self.fraction <= 1.0, "a fraction of R0 in [0, 1]")
        _require(self, "alpha", self.alpha > 0, "a positive transfer coefficient")


class SlowBranch(eqx.Module):
    """An extra slow RC branch (diffusion tail), independent of SoC and direction.

    Defaults: ``tau = 2000 s``, ``R = 3 mOhm`` at 25 degC, R activation
    energy 20 kJ/mol, tau activation energy 0.
    """

    tau_s: float = 2000.0
    r_ohm: float = 0.003
    r_ea_j_per_mol: float = 20e3
    tau_ea_j_per_mol: float = 0.0

    def __check_init__(self):
        _require(self, "tau_s", self.tau_s > 0, "a positive time constant in s")
        _require(self, "r_ohm", self.r_ohm >= 0, "a non-negative resistance in ohm")


class SocTimeConstants(eqx.Module):
    """SoC-dependent time constants ``tau_j(z, T) = tau_j(T) f(z)`` for every plain branch.

    ``f`` is interpolated linearly on ``soc_knots``; the default is 1 at
    50 % SoC, 1.8 at empty and 0.85 at full (slower relaxation at low SoC).
    """

    soc_knots: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.5, 0.8, 1.0)
    factor: tuple[float, ...] = (1.8, 1.45, 1.2, 1.05, 1.0, 0.9, 0.85)

    def __check_init__(self):
        _require_table(self, "soc_knots", self.soc_knots, "factor", self.factor)
        _require(self, "factor", min(self.factor) > 0, "positive multipliers of tau")


class SelfHeating(eqx.Module):
    """Lumped thermal model ``C_th dT/dt = P - hA (T - T_amb)``.

    ``P = i * (ohmic drop) + sum_j v_j^2 / R_j`` (W) is the Joule heat of
    every resistor of the circuit (reversible heat is neglected).  The
    update is exact for ZOH heat over each sample.  The cell temperature
    feeds every Arrhenius term and the entropic term.  Defaults, an A123
    26650 in a chamber: ``C_th = 80 J/K`` (76 g x 1050 J/(kg K)),
    ``hA = 0.08 W/K`` (thermal time constant 1000 s; the A123-like cell
    warms by about 1.1 K in steady 1C discharge at 25 degC, by 1.0 K after a
    70 % SoC 1C discharge).
    """

    heat_capacity_j_per_k: float = 80.0
    h_a_w_per_k: float = 0.08

    def __check_init__(self):
        _require(self, "heat_capacity_j_per_k", self.heat_capacity_j_per_k > 0, "a positive heat capacity (J/K)")
        _require(self, "h_a_w_per_k", self.h_a_w_per_k > 0, "a positive heat-transfer coefficient (W/K)")


class SensorOffset(eqx.Module):
    """Current-sensor bias: the recorded current is ``i_true + offset_a`` (A), rests included.

    Default 15 mA (0.0065C for 2.3 Ah): coulomb counting from the recorded
    current drifts by ``-offset t / (3600 Q)`` (about 2.7 % SoC over the
    4-hour step test).
    """

    offset_a: float = 0.015


_EFFECT_TYPES = {
    "hysteresis": Hysteresis,
    "entropic": EntropicOCV,
    "butler_volmer": ButlerVolmer,
    "slow_branch": SlowBranch,
    "soc_time_constants": SocTimeConstants,
    "self_heating": SelfHeating,
    "sensor_offset": SensorOffset,
}


class Effects(eqx.Module):
    """Which hidden effects the truth cell has (``None`` = off; all off by default).

    Use ``Effects(hysteresis=Hysteresis(m_v=0.02))`` for a tuned one,
    ``Effects.only("hysteresis", "self_heating")`` for defaults, and
    ``Effects.all()`` for every effect at its default magnitude.
    """

    hysteresis: Hysteresis | None = None
    entropic: EntropicOCV | None = None
    butler_volmer: ButlerVolmer | None = None
    slow_branch: SlowBranch | None = None
    soc_time_constants: SocTimeConstants | None = None
    self_heating: SelfHeating | None = None
    sensor_offset: SensorOffset | None = None

    def __check_init__(self):
        for name, cls in _EFFECT_TYPES.items():
            val = getattr(self, name)
            if val is not None and not isinstance(val, cls):
                raise CellParameterError(
                    f"Effects.{name} must be a {cls.__name__} or None, got {type(val).__name__}."
                )

    @classmethod
    def only(cls, *names: str) -> Effects:
        """The named effects at their default magnitudes, the others off."""
        unknown = [n for n in names if n not in _EFFECT_TYPES]
        if unknown:
            raise CellParameterError(
                f"Effects.only: unknown effect(s) {unknown}; choose from {', '.join(_EFFECT_TYPES)}."
            )
        return cls(**{n: _EFFECT_TYPES[n]() for n in names})

    @classmethod
    def all(cls) -> Effects:
        """Every hidden effect at its default magnitude."""
        return cls.only(*_EFFECT_TYPES)

    @property
    def enabled(self) -> tuple[str, ...]:
        """Names of the effects that are on."""
        return tuple(n for n in _EFFECT_TYPES if getattr(self, n) is not None)

    def to_dict(self) -> dict:
        """JSON-ready ``{effect: {field: value}}`` of the effects that are on."""
        out = {}
        for n in self.enabled:
            cfg = getattr(self, n)
            out[n] = {
                f.name: (list(v) if isinstance(v, tuple) else float(v))
                for f in dataclasses.fields(cfg)
                for v in (getattr(cfg, f.name),)
            }
        return out


# --------------------------------------------------------------------------
# parameter evaluation (numpy, vectorised)


def _arrhenius(ea_j_per_mol, temperature_c, t_ref_c: float):
    """Arrhenius factor ``exp(Ea / R_gas (1 / T_K - 1 / T_ref_K))``."""
    return np.exp(
        np.asarray(ea_j_per_mol, np.float64)
        / R_GAS
        * (1.0 / (np.asarray(temperature_c, np.float64) + KELVIN) - 1.0 / (t_ref_c + KELVIN))
    )


def _by_direction(knots: np.ndarray, table: np.ndarray, z: np.ndarray, charge: np.ndarray) -> np.ndarray:
    """Interpolate a (2, n_knots) discharge/charge table at z, choosing the row by direction."""
    return np.where(charge, np.interp(z, knots, table[CHARGE]), np.interp(z, knots, table[DISCHARGE]))


def _r0(p: CellParams, z, temp_c, charge) -> np.ndarray:
    return _by_direction(p.soc_knots, p.r0_ohm, z, charge) * _arrhenius(p.r0_ea_j_per_mol, temp_c, p.t_ref_c)


def _r_branch(p: CellParams, j: int, z, temp_c, charge) -> np.ndarray:
    return _by_direction(p.soc_knots, p.r_ohm[j], z, charge) * _arrhenius(
        p.r_ea_j_per_mol[j], temp_c, p.t_ref_c
    )


def _tau_branch(p: CellParams, j: int, z, temp_c, effects: Effects) -> np.ndarray:
    tau = p.tau_s[j] * _arrhenius(p.tau_ea_j_per_mol[j], temp_c, p.t_ref_c) * np.ones_like(z)
    st = effects.soc_time_constants
    if st is not None:
        tau = tau * np.interp(z, np.asarray(st.soc_knots), np.asarray(st.factor))
    return tau


def _ocv(table: OCVTable, z: np.ndarray, temp_c: np.ndarray) -> np.ndarray:
    """OCV (V): linear in SoC, linear (and linearly extrapolated) in temperature."""
    s, tg, v = (np.asarray(x, np.float64) for x in (table.soc, table.temperature_c, table.ocv_v))
    if tg.size == 1:
        return np.interp(z, s, v[0])
    temp_c = np.broadcast_to(temp_c, z.shape)
    j = np.clip(np.searchsorted(tg, temp_c, side="right") - 1, 0, tg.size - 2)
    w = (temp_c - tg[j]) / (tg[j + 1] - tg[j])
    if np.ptp(temp_c) == 0:  # isothermal: interpolate the two rows once
        return np.interp(z, s, v[j[0]] * (1 - w[0]) + v[j[0] + 1] * w[0])
    rows = np.stack([np.interp(z, s, row) for row in v])  # (n_T, N)
    n = np.arange(z.size)
    return rows[j, n] * (1 - w) + rows[j + 1, n] * w


def _entropic(effects: Effects, z, temp_c) -> np.ndarray:
    e = effects.entropic
    if e is None:
        return np.zeros_like(z)
    return np.interp(z, np.asarray(e.soc_knots), np.asarray(e.dudt_v_per_k)) * (temp_c - e.t_ref_c)


# --------------------------------------------------------------------------
# simulator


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


def _electrical(p: CellParams, effects: Effects, i, z, charge, dt, temp_c):
    """Ohmic drop, branch voltages and Joule heat for a given cell-temperature trajectory."""
    r0 = _r0(p, z, temp_c, charge)
    bv = effects.butler_volmer
    if bv is None:
        ohmic = r0 * i
    else:
        b = R_GAS * (temp_c + KELVIN) / (bv.alpha * FARADAY)
        ohmic = (1.0 - bv.fraction) * r0 * i + b * np.arcsinh(bv.fraction * r0 * i / b)
    rs, taus = [], []
    for j in range(p.n_branches):
        rs.append(_r_branch(p, j, z, temp_c, charge))
        taus.append(_tau_branch(p, j, z, temp_c, effects))
    sb = effects.slow_branch
    if sb is not None:
        rs.append(sb.r_ohm * _arrhenius(sb.r_ea_j_per_mol, temp_c, p.t_ref_c) * np.ones_like(z))
        taus.append(sb.tau_s * _arrhenius(sb.tau_ea_j_per_mol, temp_c, p.t_ref_c) * np.ones_like(z))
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
    ocv = _ocv(p.ocv, z, temp) + _entropic(effects, z, temp)
    clean = ocv + h_v - ohmic - np.sum(branch, axis=0)
    voltage = clean.copy()
    if noise_std > 0:
        voltage += float(noise_std) * np.random.default_rng(seed).standard_normal(clean.size)
    offset = 0.0 if effects.sensor_offset is None else float(effects.sensor_offset.offset_a)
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


# --------------------------------------------------------------------------
# the truth, for comparison with identified models


class TrueParameters(eqx.Module):
    """True equivalent-circuit parameters at one temperature, on a SoC grid (SI units).

    Branches are ordered as in the cell, then the slow branch (if on).

    Attributes:
        temperature_c: the temperature (degC).
        soc: SoC grid, shape (n_z,).
        r0_discharge_ohm, r0_charge_ohm: series resistance (ohm), shape (n_z,);
            small-signal value when Butler-Volmer is on.
        r_discharge_ohm, r_charge_ohm: branch resistances (ohm), shape (n_b, n_z).
        tau_s: branch time constants (s), shape (n_b, n_z) (constant rows unless
            SoC-dependent time constants are on).
        ocv_v: OCV(z, T) + entropic term (V), shape (n_z,).
        capacity_ah, coulombic_efficiency: as in the cell.
    """

    temperature_c: float
    soc: np.ndarray
    r0_discharge_ohm: np.ndarray
    r0_charge_ohm: np.ndarray
    r_discharge_ohm: np.ndarray
    r_charge_ohm: np.ndarray
    tau_s: np.ndarray
    ocv_v: np.ndarray
    capacity_ah: float
    coulombic_efficiency: float

    def eigenvalues(self, dt_s: float = 1.0) -> np.ndarray:
        """Discrete-time poles ``exp(-dt / tau)`` for period ``dt_s`` (s), shape (n_b, n_z)."""
        return np.exp(-float(dt_s) / self.tau_s)

    def capacitance_f(self, charge: bool = False) -> np.ndarray:
        """Branch capacitances ``tau / R`` (F), shape (n_b, n_z), for one direction."""
        return self.tau_s / (self.r_charge_ohm if charge else self.r_discharge_ohm)


def true_parameters(
    params: CellParams,
    temperature_c: float,
    soc_grid: Float[np.ndarray, " n_z"] | None = None,
    *,
    effects: Effects | None = None,
) -> TrueParameters:
    """The cell's true R0, R_j, tau_j and OCV at ``temperature_c`` (degC) on ``soc_grid``.

    ``soc_grid`` defaults to 0:0.05:1.  With ``effects`` the slow branch (if
    on) is appended, SoC-dependent time constants and the entropic OCV term
    are included; hysteresis, Butler-Volmer curvature, self-heating and the
    sensor offset have no counterpart here.
    """
    effects = Effects() if effects is None else effects
    z = np.linspace(0.0, 1.0, 21) if soc_grid is None else np.asarray(soc_grid, np.float64)
    temp = np.full_like(z, float(temperature_c))
    dis, chg = np.zeros(z.shape, bool), np.ones(z.shape, bool)
    rd = [_r_branch(params, j, z, temp, dis) for j in range(params.n_branches)]
    rc = [_r_branch(params, j, z, temp, chg) for j in range(params.n_branches)]
    tau = [_tau_branch(params, j, z, temp, effects) for j in range(params.n_branches)]
    sb = effects.slow_branch
    if sb is not None:
        r_slow = sb.r_ohm * _arrhenius(sb.r_ea_j_per_mol, temp, params.t_ref_c)
        rd.append(r_slow)
        rc.append(r_slow)
        tau.append(sb.tau_s * _arrhenius(sb.tau_ea_j_per_mol, temp, params.t_ref_c))
    stack = lambda xs: np.stack(xs) if xs else np.zeros((0, z.size))
    return TrueParameters(
        temperature_c=float(temperature_c),
        soc=z,
        r0_discharge_ohm=_r0(params, z, temp, dis),
        r0_charge_ohm=_r0(params, z, temp, chg),
        r_discharge_ohm=stack(rd),
        r_charge_ohm=stack(rc),
        tau_s=stack(tau),
        ocv_v=true_ocv(params, temperature_c, z, effects=effects),
        capacity_ah=params.capacity_ah,
        coulombic_efficiency=params.coulombic_efficiency,
    )


def true_ocv(
    params: CellParams,
    temperature_c: float,
    soc_grid: Float[np.ndarray, " n_z"] | None = None,
    *,
    effects: Effects | None = None,
) -> np.ndarray:
    """True equilibrium OCV (V) at ``temperature_c`` (degC): table plus entropic term, no hysteresis.

    ``soc_grid`` defaults to the cell's OCV-table grid.
    """
    effects = Effects() if effects is None else effects
    z = np.asarray(params.ocv.soc, np.float64) if soc_grid is None else np.asarray(soc_grid, np.float64)
    temp = np.full_like(z, float(temperature_c))
    return _ocv(params.ocv, z, temp) + _entropic(effects, z, temp)


def true_ocv_table(
    params: CellParams,
    temperatures_c: Sequence[float],
    *,
    effects: Effects | None = None,
    soc_grid: Float[np.ndarray, " n_z"] | None = None,
) -> OCVTable:
    """:class:`~lpvjax.ocv.OCVTable` of :func:`true_ocv` at each of ``temperatures_c`` (sorted)."""
    temps = np.array(sorted(float(x) for x in temperatures_c))
    z = np.asarray(params.ocv.soc, np.float64) if soc_grid is None else np.asarray(soc_grid, np.float64)
    return make_ocv_table(z, temps, np.stack([true_ocv(params, t, z, effects=effects) for t in temps]))


# --------------------------------------------------------------------------
# the built-in A123-like cell


def a123_like_ocv(z: Float[np.ndarray, ...]) -> np.ndarray:
    """Plausible LFP OCV curve (V) at SoC ``z``: 2.50 V empty, flat 3.27-3.35 V, 3.60 V full.

    A smooth fit to the shape of the A123 26650 curve (two small plateau
    steps near 35 % and 72 % SoC, steep ends); strictly increasing.
    """
    z = np.asarray(z, np.float64)
    with np.errstate(over="ignore"):
        return (
            3.28068
            + 0.05671 * z
            - 0.28717 * np.exp(-z / 0.00647)
            + 0.24885 * np.exp(-(1.0 - z) / 0.01262)
            + 0.00501 * np.tanh((z - 0.35) / 0.04)
            + 0.00862 * np.tanh((z - 0.72) / 0.03)
            - 0.47988 * np.exp(-z / 0.06647)
        )


#: SoC knots of the A123-like resistance tables.
_A123_KNOTS = np.round(np.linspace(0.0, 1.0, 11), 12)
# SoC shape of the resistances (multiplier of the mid-SoC value): rise at low SoC,
# and for charge also at high SoC.
_R0_SHAPE = np.array([
    [1.60, 1.25, 1.10, 1.03, 1.00, 1.00, 1.00, 1.00, 1.00, 1.02, 1.05],  # discharge
    [1.50, 1.20, 1.08, 1.02, 1.00, 1.00, 1.00, 1.02, 1.06, 1.15, 1.35],  # charge
])
_R_SHAPE = np.array([
    [2.20, 1.50, 1.20, 1.05, 1.00, 1.00, 1.00, 1.00, 1.02, 1.05, 1.10],
    [2.00, 1.40, 1.15, 1.05, 1.00, 1.00, 1.00, 1.03, 1.10, 1.25, 1.60],
])


def a123_like_params(temperatures_c: Sequence[float] = CAMPAIGN_TEMPERATURES) -> CellParams:
    """Parameters of the built-in "A123-like" 2.3 Ah LFP cell (two RC branches).

    At 25 degC and mid SoC (values scale with an SoC shape that rises below
    30 % SoC, and on charge also above 70 %, see ``soc_knots``/tables):

    =========  =========  ========  ==========================================
    quantity   discharge  charge    temperature dependence (Ea, J/mol)
    =========  =========  ========  ==========================================
    R0         10.0 mOhm  9.5 mOhm  28 kJ/mol (x3.5 at -5 degC, x0.49 at 45)
    R1         3.0 mOhm   2.6 mOhm  35 kJ/mol (x4.9 at -5 degC)
    R2         4.0 mOhm   3.5 mOhm  25 kJ/mol (x3.1 at -5 degC)
    tau1       15 s                 10 kJ/mol (23.5 s at -5 degC)
    tau2       120 s                6 kJ/mol (157 s at -5 degC)
    =========  =========  ========  ==========================================

    Capacity 2.3 Ah, coulombic efficiency 0.995.  The OCV is
    :func:`a123_like_ocv` tabulated on SoC 0:0.005:1 at each of
    ``temperatures_c`` (identical rows: the plain cell's OCV does not depend
    on temperature; :class:`EntropicOCV` adds that as a hidden effect).
    """
    temps = np.array(sorted({float(t) for t in temperatures_c}))
    grid = np.round(np.linspace(0.0, 1.0, 201), 12)
    table = make_ocv_table(grid, temps, np.tile(a123_like_ocv(grid), (temps.size, 1)))
    r0 = np.array([[0.0100], [0.0095]]) * _R0_SHAPE
    r = np.stack([np.array([[0.0030], [0.0026]]) * _R_SHAPE, np.array([[0.0040], [0.0035]]) * _R_SHAPE])
    return make_cell_params(
        capacity_ah=2.3,
        ocv=table,
        r0_ohm=r0,
        r_ohm=r,
        tau_s=(15.0, 120.0),
        soc_knots=_A123_KNOTS,
        coulombic_efficiency=0.995,
        r0_ea_j_per_mol=28e3,
        r_ea_j_per_mol=(35e3, 25e3),
        tau_ea_j_per_mol=(10e3, 6e3),
        t_ref_c=25.0,
        name="A123-like synthetic LFP cell, 2.3 Ah (lpvjax.synthetic)",
    )


# --------------------------------------------------------------------------
# campaigns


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
        effects = dataclasses.replace(effects, sensor_offset=None)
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


# --------------------------------------------------------------------------
# the truth as an lpvjax model


#: SoC knots of :func:`true_model` (the cell's resistance tables are piecewise linear on 0:0.1:1).
TRUE_MODEL_KNOTS = tuple(np.round(np.arange(0.1, 0.95, 0.1), 10))


def true_model(
    params: CellParams | None = None,
    temperatures: Sequence[float] = CAMPAIGN_TEMPERATURES,
    *,
    effects: Effects | None = None,
    knots: Sequence[float] = TRUE_MODEL_KNOTS,
):
    """The truth cell as an lpvjax model: an :class:`~lpvjax.model.LPVModel` (or, with ``effects``,
    an :class:`~lpvjax.effects.ExtendedModel` with their lpvjax counterparts).

    The model holds the true R0, R_j and tau_j at the SoC nodes (``knots`` and 1) and at
    ``temperatures`` (Arrhenius interpolation between them, exact for this cell's
    parameters); it equals the cell wherever SoC stays at or above the first knot and the
    cell's tables are linear between the nodes (true for :func:`a123_like_params` and the
    default knots).  Counterparts of ``effects``: Plett hysteresis (exact; ``h0`` -1 held as
    -0.999999), entropic OCV (``dOCV/dT`` sampled at the nodes: exact when its table is
    linear between them), Butler-Volmer (exact), the slow branch (exact at the temperature
    knots), SoC-dependent time constants (the factor's logarithm sampled at the nodes),
    self-heating (the quasi-static reading of :class:`lpvjax.effects.SelfHeating`), the
    sensor offset (:class:`lpvjax.effects.SocDrift`).  For tests of the effects library
    against this independent NumPy simulator.
    """
    import jax.numpy as jnp

    from .. import effects as fx
    from ..model import LPVModel, nodes_to_coef

    params = a123_like_params(temperatures) if params is None else params
    effects = Effects() if effects is None else effects
    temps = np.asarray(temperatures, np.float64)
    kn = np.asarray(knots, np.float64)
    nodes = np.concatenate([kn, [1.0]])
    tp = [true_parameters(params, float(t), nodes) for t in temps]
    log_tau = np.log(np.stack([p.tau_s[:, 0] for p in tp]))  # plain branches: tau independent of SoC
    r = np.stack([np.stack([p.r_charge_ohm, p.r_discharge_ohm], axis=1) for p in tp])  # (n_T, n, 2, s1)
    r0 = np.stack([np.stack([p.r0_charge_ohm, p.r0_discharge_ohm]) for p in tp])  # (n_T, 2, s1)
    base = LPVModel(jnp.asarray(temps), jnp.asarray(kn), jnp.asarray(log_tau),
                    nodes_to_coef(jnp.asarray(r), jnp.asarray(kn)), nodes_to_coef(jnp.asarray(r0), jnp.asarray(kn)),
                    "arrhenius", (float(kn[0]), 1.0))
    out = []
    h = effects.hysteresis
    if h is not None:
        nt = temps.size
        out.append(fx.Hysteresis(jnp.full(nt, 1e3 * h.m_v), jnp.full(nt, 1e3 * h.m0_v), jnp.log(jnp.asarray(h.gamma)),
                                 jnp.arctanh(jnp.asarray(-0.999999))))
    e = effects.entropic
    if e is not None:
        dudt = np.interp(nodes, np.asarray(e.soc_knots), np.asarray(e.dudt_v_per_k))
        out.append(fx.EntropicOCV(jnp.asarray(1e3 * dudt), float(e.t_ref_c)))
    bv = effects.butler_volmer
    if bv is not None:
        f = min(max(bv.fraction, 1e-9), 1 - 1e-9)
        out.append(fx.ButlerVolmer(jnp.asarray(np.log(f / (1 - f))), float(bv.alpha)))
    sb = effects.slow_branch
    if sb is not None:
        r_slow = sb.r_ohm * _arrhenius(sb.r_ea_j_per_mol, temps, params.t_ref_c)
        tau_slow = sb.tau_s * _arrhenius(sb.tau_ea_j_per_mol, temps, params.t_ref_c)
        if np.ptp(tau_slow) > 1e-9 * tau_slow[0]:
            raise CellParameterError("true_model: the slow branch's tau depends on temperature; lpvjax's "
                                     "missing_slow_branch effect has one tau (set tau_ea_j_per_mol = 0).")
        out.append(fx.SlowBranch(jnp.asarray(np.log(tau_slow[0])), jnp.asarray(np.log(1e3 * r_slow))))
    st = effects.soc_time_constants
    if st is not None:
        g = np.log(np.interp(nodes, np.asarray(st.soc_knots), np.asarray(st.factor)))
        eff = fx.SocTimeConstants(jnp.asarray(g), fx._hat_weights(base, 0.5))
        base = eqx.tree_at(lambda m: m.log_tau, base,
                           base.log_tau + float(np.log(np.interp(0.5, st.soc_knots, st.factor))))
        out.append(eff)
    sh = effects.self_heating
    if sh is not None:
        out.append(fx.SelfHeating(jnp.log(jnp.asarray(sh.h_a_w_per_k)), jnp.log(jnp.asarray(sh.heat_capacity_j_per_k))))
    so = effects.sensor_offset
    if so is not None:
        out.append(fx.SocDrift(jnp.asarray(100.0 * so.offset_a), jnp.asarray(0.0)))
    return fx.ExtendedModel(base, tuple(out)) if out else base
