"""The truth cell as an lpvjax model (:func:`true_model`), for tests of lpvjax against the NumPy truth."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import numpy as np

from ._evaluate import arrhenius
from .a123 import CAMPAIGN_TEMPERATURES, a123_like_params
from .cell import CellParameterError, CellParams
from .hidden_effects import Effects
from .parameters import true_parameters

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
    sensor offset (:class:`lpvjax.effects.SocDrift`), solid diffusion (exact at the temperature
    knots).  For tests of the effects library
    against this independent NumPy simulator.
    """
    import jax.numpy as jnp

    from .. import effects as fx
    from ..model import LPVModel, node_weights, nodes_to_coef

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
    e = effects.ocv_temperature
    if e is not None:
        dudt = np.interp(nodes, np.asarray(e.soc_knots), np.asarray(e.dudt_v_per_k))
        out.append(fx.EntropicOCV(jnp.asarray(1e3 * dudt), float(e.t_ref_c)))
    bv = effects.current_dependent_resistance
    if bv is not None:
        f = min(max(bv.fraction, 1e-9), 1 - 1e-9)
        out.append(fx.ButlerVolmer(jnp.asarray(np.log(f / (1 - f))), float(bv.alpha)))
    sb = effects.missing_slow_branch
    if sb is not None:
        r_slow = sb.r_ohm * arrhenius(sb.r_ea_j_per_mol, temps, params.t_ref_c)
        tau_slow = sb.tau_s * arrhenius(sb.tau_ea_j_per_mol, temps, params.t_ref_c)
        if np.ptp(tau_slow) > 1e-9 * tau_slow[0]:
            raise CellParameterError("true_model: the slow branch's tau depends on temperature; lpvjax's "
                                     "missing_slow_branch effect has one tau (set tau_ea_j_per_mol = 0).")
        out.append(fx.SlowBranch(jnp.asarray(np.log(tau_slow[0])), jnp.asarray(np.log(1e3 * r_slow))))
    st = effects.soc_dependent_time_constants
    if st is not None:
        g = np.log(np.interp(nodes, np.asarray(st.soc_knots), np.asarray(st.factor)))
        eff = fx.SocTimeConstants(jnp.asarray(g), node_weights(base.knots, 0.5))
        base = eqx.tree_at(lambda m: m.log_tau, base,
                           base.log_tau + float(np.log(np.interp(0.5, st.soc_knots, st.factor))))
        out.append(eff)
    sh = effects.self_heating
    if sh is not None:
        out.append(fx.SelfHeating(jnp.log(jnp.asarray(sh.h_a_w_per_k)), jnp.log(jnp.asarray(sh.heat_capacity_j_per_k))))
    so = effects.soc_drift
    if so is not None:
        out.append(fx.SocDrift(jnp.asarray(100.0 * so.offset_a), jnp.asarray(0.0)))
    sd = effects.solid_diffusion
    if sd is not None:
        tau = sd.tau_s * arrhenius(sd.tau_ea_j_per_mol, temps, params.t_ref_c)
        out.append(fx.SolidDiffusion(jnp.asarray(np.log(tau)), jnp.asarray(np.log(sd.gain))))
    return fx.ExtendedModel(base, tuple(out)) if out else base
