"""Parameters of the synthetic truth cell: :class:`CellParams`, built and validated by :func:`make_cell_params`.

The cell is an RC equivalent circuit (series resistance ``R0``, RC branches
``R_j``, ``tau_j``) with direction- and SoC-dependent resistance tables at a
reference temperature and Arrhenius temperature dependence; see
:mod:`lpvjax.synthetic.truth` for how it is simulated.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ..errors import CellParameterError as CellParameterError
from ..ocv import OCVTable, make_ocv_table

from .._constants import CHARGE as CHARGE
from .._constants import DISCHARGE as DISCHARGE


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
            (2, n_knots): row :data:`CHARGE` (0) charge, row :data:`DISCHARGE` (1)
            discharge, as everywhere in lpvjax.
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
      (``[charge, discharge]``, flat), or (2, n_knots).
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
