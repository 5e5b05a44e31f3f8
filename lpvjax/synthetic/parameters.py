"""The truth cell's parameters, for comparison with identified models: :class:`TrueParameters` and OCV."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import numpy as np
from jaxtyping import Float

from ..ocv import OCVTable, make_ocv_table
from ._evaluate import (
    arrhenius,
    entropic_term_v,
    r0_ohm,
    r_branch_ohm,
    table_ocv_v,
    tau_branch_s,
)
from .cell import CellParams
from .hidden_effects import Effects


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
    rd = [r_branch_ohm(params, j, z, temp, dis) for j in range(params.n_branches)]
    rc = [r_branch_ohm(params, j, z, temp, chg) for j in range(params.n_branches)]
    tau = [tau_branch_s(params, j, z, temp, effects) for j in range(params.n_branches)]
    sb = effects.missing_slow_branch
    if sb is not None:
        r_slow = sb.r_ohm * arrhenius(sb.r_ea_j_per_mol, temp, params.t_ref_c)
        rd.append(r_slow)
        rc.append(r_slow)
        tau.append(sb.tau_s * arrhenius(sb.tau_ea_j_per_mol, temp, params.t_ref_c))
    stack = lambda xs: np.stack(xs) if xs else np.zeros((0, z.size))
    return TrueParameters(
        temperature_c=float(temperature_c),
        soc=z,
        r0_discharge_ohm=r0_ohm(params, z, temp, dis),
        r0_charge_ohm=r0_ohm(params, z, temp, chg),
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
    return table_ocv_v(params.ocv, z, temp) + entropic_term_v(effects, z, temp)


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
