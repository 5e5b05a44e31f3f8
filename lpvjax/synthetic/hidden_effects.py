"""Configuration of the synthetic cell's hidden effects: what the plain LPV model does not contain.

Each effect is a small frozen ``equinox.Module`` of physical parameters (SI
units) with defaults sized for a 2.3 Ah LFP cell; :class:`Effects` says
which are on.  :mod:`lpvjax.synthetic.truth` simulates them.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import numpy as np

from .._effect_names import (
    CURRENT_DEPENDENT_RESISTANCE,
    HYSTERESIS,
    MISSING_SLOW_BRANCH,
    OCV_TEMPERATURE,
    SELF_HEATING,
    SOC_DEPENDENT_TIME_CONSTANTS,
    SOC_DRIFT,
    SOLID_DIFFUSION,
)
from .cell import CellParameterError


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


class SolidDiffusion(eqx.Module):
    """Solid-phase diffusion: the OCV at the terminals is that of the particles' surface SoC.

    ``V = OCV(z - dz) + ...`` with the lag ``dz[k+1] = a_k dz[k] + (1 - a_k) gain tau
    eta_k i_k / (3600 Q)``, ``a_k = exp(-dt_k / tau)``, from rest.  ``tau`` follows Arrhenius
    from ``tau_s`` at the cell's reference temperature.  Defaults: ``tau = 60 s``,
    ``gain = 2`` (a surface lag of 3.3 % of capacity in steady 1C at the reference
    temperature, reached within minutes), activation energy 20 kJ/mol.  That is about a third
    of what lpvjax fits to a PyBaMM DFN of the A123 cell (``Prada2013``: tau about 100 s,
    gain about 3), so that the surface of the synthetic step tests, which end at 10 % SoC,
    stays inside the OCV table at -5 degC.
    """

    tau_s: float = 60.0
    gain: float = 2.0
    tau_ea_j_per_mol: float = 20e3

    def __check_init__(self):
        _require(self, "tau_s", self.tau_s > 0, "a positive time constant in s")
        _require(self, "gain", self.gain > 0, "a positive gain")


#: The configuration class of each hidden effect, by its name (the vocabulary of
#: :mod:`lpvjax._effect_names`, shared with :mod:`lpvjax.effects`).
EFFECT_TYPES: dict[str, type[eqx.Module]] = {
    HYSTERESIS: Hysteresis,
    OCV_TEMPERATURE: EntropicOCV,
    CURRENT_DEPENDENT_RESISTANCE: ButlerVolmer,
    MISSING_SLOW_BRANCH: SlowBranch,
    SOC_DEPENDENT_TIME_CONSTANTS: SocTimeConstants,
    SELF_HEATING: SelfHeating,
    SOC_DRIFT: SensorOffset,
    SOLID_DIFFUSION: SolidDiffusion,
}

#: The hidden effects' former names -> their names now (deprecated: accepted with a
#: ``DeprecationWarning`` by :class:`Effects` and :meth:`Effects.only` for one release).
DEPRECATED_NAMES: dict[str, str] = {
    "entropic": OCV_TEMPERATURE,
    "butler_volmer": CURRENT_DEPENDENT_RESISTANCE,
    "slow_branch": MISSING_SLOW_BRANCH,
    "soc_time_constants": SOC_DEPENDENT_TIME_CONSTANTS,
    "sensor_offset": SOC_DRIFT,
}


def _current_name(name: str, where: str) -> str:
    """``name``, or the current name of a deprecated one (with a ``DeprecationWarning``)."""
    new = DEPRECATED_NAMES.get(name)
    if new is None:
        return name
    warnings.warn(
        f"{where}: the hidden effect {name!r} is now called {new!r} (the name lpvjax.effects gives it); "
        "the old name will be removed in the next release.",
        DeprecationWarning,
        stacklevel=4,
    )
    return new


class Effects(eqx.Module):
    """Which hidden effects the truth cell has (``None`` = off; all off by default).

    Each field is named after the :mod:`lpvjax.effects` extension that models the effect
    (:mod:`lpvjax._effect_names`) and holds its configuration: ``hysteresis``
    (:class:`Hysteresis`), ``ocv_temperature`` (:class:`EntropicOCV`),
    ``current_dependent_resistance`` (:class:`ButlerVolmer`), ``missing_slow_branch``
    (:class:`SlowBranch`), ``soc_dependent_time_constants`` (:class:`SocTimeConstants`),
    ``self_heating`` (:class:`SelfHeating`), ``soc_drift`` (:class:`SensorOffset`) and
    ``solid_diffusion`` (:class:`SolidDiffusion`).
    Use ``Effects(hysteresis=Hysteresis(m_v=0.02))`` for a tuned one,
    ``Effects.only("hysteresis", "self_heating")`` for defaults, and
    ``Effects.all()`` for every effect at its default magnitude.  The former names
    (:data:`DEPRECATED_NAMES`) are still accepted, with a ``DeprecationWarning``.
    """

    hysteresis: Hysteresis | None = None
    ocv_temperature: EntropicOCV | None = None
    current_dependent_resistance: ButlerVolmer | None = None
    missing_slow_branch: SlowBranch | None = None
    soc_dependent_time_constants: SocTimeConstants | None = None
    self_heating: SelfHeating | None = None
    soc_drift: SensorOffset | None = None
    solid_diffusion: SolidDiffusion | None = None

    def __init__(
        self,
        hysteresis: Hysteresis | None = None,
        ocv_temperature: EntropicOCV | None = None,
        current_dependent_resistance: ButlerVolmer | None = None,
        missing_slow_branch: SlowBranch | None = None,
        soc_dependent_time_constants: SocTimeConstants | None = None,
        self_heating: SelfHeating | None = None,
        soc_drift: SensorOffset | None = None,
        solid_diffusion: SolidDiffusion | None = None,
        **deprecated: eqx.Module | None,
    ):
        given = {
            HYSTERESIS: hysteresis,
            OCV_TEMPERATURE: ocv_temperature,
            CURRENT_DEPENDENT_RESISTANCE: current_dependent_resistance,
            MISSING_SLOW_BRANCH: missing_slow_branch,
            SOC_DEPENDENT_TIME_CONSTANTS: soc_dependent_time_constants,
            SELF_HEATING: self_heating,
            SOC_DRIFT: soc_drift,
            SOLID_DIFFUSION: solid_diffusion,
        }
        for old, cfg in deprecated.items():
            if old not in DEPRECATED_NAMES:
                raise TypeError(f"Effects() got an unexpected keyword argument {old!r}; the effects are "
                                f"{', '.join(EFFECT_TYPES)}.")
            new = _current_name(old, "Effects")
            if given[new] is not None:
                raise CellParameterError(f"Effects: {old!r} is the former name of {new!r}; give it once.")
            given[new] = cfg
        for name, cfg in given.items():
            setattr(self, name, cfg)

    def __check_init__(self):
        for name, cls in EFFECT_TYPES.items():
            val = getattr(self, name)
            if val is not None and not isinstance(val, cls):
                raise CellParameterError(
                    f"Effects.{name} must be a {cls.__name__} or None, got {type(val).__name__}."
                )

    @classmethod
    def only(cls, *names: str) -> Effects:
        """The named effects at their default magnitudes, the others off."""
        names = tuple(_current_name(n, "Effects.only") for n in names)
        unknown = [n for n in names if n not in EFFECT_TYPES]
        if unknown:
            raise CellParameterError(
                f"Effects.only: unknown effect(s) {unknown}; choose from {', '.join(EFFECT_TYPES)}."
            )
        return cls(**{n: EFFECT_TYPES[n]() for n in names})

    @classmethod
    def all(cls) -> Effects:
        """Every hidden effect at its default magnitude."""
        return cls.only(*EFFECT_TYPES)

    @property
    def enabled(self) -> tuple[str, ...]:
        """Names of the effects that are on."""
        return tuple(n for n in EFFECT_TYPES if getattr(self, n) is not None)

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
