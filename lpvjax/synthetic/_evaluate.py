"""The truth cell's parameters at given SoC, temperature and direction (numpy, vectorised).

Package-internal (used by :mod:`~lpvjax.synthetic.truth`,
:mod:`~lpvjax.synthetic.parameters` and :mod:`~lpvjax.synthetic.bridge`).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike

from .._constants import KELVIN, R_GAS
from ..ocv import OCVTable
from .cell import CHARGE, DISCHARGE, CellParams
from .hidden_effects import Effects


def arrhenius(ea_j_per_mol: ArrayLike, temperature_c: ArrayLike, t_ref_c: float) -> np.ndarray:
    """Arrhenius factor ``exp(Ea / R_gas (1 / T_K - 1 / T_ref_K))`` (dimensionless; Ea in J/mol, T in degC)."""
    return np.exp(
        np.asarray(ea_j_per_mol, np.float64)
        / R_GAS
        * (1.0 / (np.asarray(temperature_c, np.float64) + KELVIN) - 1.0 / (t_ref_c + KELVIN))
    )


def by_direction(knots: np.ndarray, table: np.ndarray, z: np.ndarray, charge: np.ndarray) -> np.ndarray:
    """Interpolate a (2, n_knots) direction table at SoC ``z``, choosing the row by direction.

    ``charge`` (bool, like ``z``) picks row :data:`~lpvjax.synthetic.cell.CHARGE`, else row
    :data:`~lpvjax.synthetic.cell.DISCHARGE`; linear in SoC, constant beyond the end knots.
    """
    return np.where(charge, np.interp(z, knots, table[CHARGE]), np.interp(z, knots, table[DISCHARGE]))


def r0_ohm(p: CellParams, z: np.ndarray, temp_c: np.ndarray, charge: np.ndarray) -> np.ndarray:
    """Series resistance R0 (ohm) at SoC ``z``, cell temperature ``temp_c`` (degC) and direction."""
    return by_direction(p.soc_knots, p.r0_ohm, z, charge) * arrhenius(p.r0_ea_j_per_mol, temp_c, p.t_ref_c)


def r_branch_ohm(p: CellParams, j: int, z: np.ndarray, temp_c: np.ndarray, charge: np.ndarray) -> np.ndarray:
    """Resistance R_j (ohm) of plain branch ``j`` at SoC ``z``, temperature ``temp_c`` (degC) and direction."""
    return by_direction(p.soc_knots, p.r_ohm[j], z, charge) * arrhenius(
        p.r_ea_j_per_mol[j], temp_c, p.t_ref_c
    )


def tau_branch_s(p: CellParams, j: int, z: np.ndarray, temp_c: np.ndarray, effects: Effects) -> np.ndarray:
    """Time constant tau_j (s) of plain branch ``j`` at SoC ``z`` and temperature ``temp_c`` (degC).

    Includes the SoC factor of :class:`~lpvjax.synthetic.hidden_effects.SocTimeConstants` when on.
    """
    tau = p.tau_s[j] * arrhenius(p.tau_ea_j_per_mol[j], temp_c, p.t_ref_c) * np.ones_like(z)
    st = effects.soc_dependent_time_constants
    if st is not None:
        tau = tau * np.interp(z, np.asarray(st.soc_knots), np.asarray(st.factor))
    return tau


def table_ocv_v(table: OCVTable, z: np.ndarray, temp_c: np.ndarray) -> np.ndarray:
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


def entropic_term_v(effects: Effects, z: np.ndarray, temp_c: np.ndarray) -> np.ndarray:
    """Entropic OCV term ``dOCV/dT(z) (T - T_ref)`` (V); zeros when the effect is off."""
    e = effects.ocv_temperature
    if e is None:
        return np.zeros_like(z)
    return np.interp(z, np.asarray(e.soc_knots), np.asarray(e.dudt_v_per_k)) * (temp_c - e.t_ref_c)
