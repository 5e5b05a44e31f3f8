"""The built-in "A123-like" 2.3 Ah LFP cell: its OCV curve and parameters."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from jaxtyping import Float

from ..ocv import make_ocv_table
from .cell import CellParams, make_cell_params

#: Temperatures (degC) of the built-in campaign.
CAMPAIGN_TEMPERATURES = (-5.0, 0.0, 5.0, 15.0, 25.0, 35.0, 45.0)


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
# SoC shape of the resistances (multiplier of the mid-SoC value), rows charge, discharge (as
# everywhere in lpvjax): rise at low SoC, and for charge also at high SoC.
_R0_SHAPE = np.array([
    [1.50, 1.20, 1.08, 1.02, 1.00, 1.00, 1.00, 1.02, 1.06, 1.15, 1.35],  # charge
    [1.60, 1.25, 1.10, 1.03, 1.00, 1.00, 1.00, 1.00, 1.00, 1.02, 1.05],  # discharge
])
_R_SHAPE = np.array([
    [2.00, 1.40, 1.15, 1.05, 1.00, 1.00, 1.00, 1.03, 1.10, 1.25, 1.60],  # charge
    [2.20, 1.50, 1.20, 1.05, 1.00, 1.00, 1.00, 1.00, 1.02, 1.05, 1.10],  # discharge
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
    r0 = np.array([[0.0095], [0.0100]]) * _R0_SHAPE  # rows: charge, discharge
    r = np.stack([np.array([[0.0026], [0.0030]]) * _R_SHAPE, np.array([[0.0035], [0.0040]]) * _R_SHAPE])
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
