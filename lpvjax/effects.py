"""Candidate model extensions for the discrepancy workflow (:mod:`lpvjax.diagnose`).

An :class:`Effect` is a small ``equinox.Module`` of parameters that changes
what the LPV model predicts for a test.  :class:`ExtendedModel` is an
:class:`~lpvjax.model.LPVModel` plus a tuple of effects; the simulator
(:func:`lpvjax.simulate.simulate`) and the refinement (:func:`lpvjax.refine`)
accept it, and refinement fits the base model and every effect's
parameters jointly.

Every effect enters through one of two hooks, applied in ``stage`` order:

- ``log_tau_shift(sig)``: a per-sample shift of every branch's log time
  constant (SoC-dependent time constants), handled inside the base
  model's response with exact forward sensitivities;
- ``apply(y, sig, theta, ocv)``: a map of the predicted over-voltage ``y``
  (V), stage 0 adds to the electrical response (a slow branch,
  Butler-Volmer), stage 1 transforms it (self-heating), stage 2 adds
  equilibrium terms the OCV table lacks (hysteresis, entropic OCV, SoC
  drift).

``sig`` is the test's :class:`Signals` (current, SoC, time, temperature,
...), ``theta`` its base parameters at its temperature
``(log_tau (n,), R nodes (n, 2, s+1), R0 nodes (2, s+1), x0 (n,))``.
Parameters are stored in scaled units (mV, log s, percent) so that
Levenberg-Marquardt sees numbers of order one; :meth:`Effect.physical`
gives them in SI units.  Temperature-dependent parameters have one value per
temperature knot of the model, interpolated like the model's own.

The library (:data:`EFFECTS`): ``hysteresis``, ``ocv_temperature``,
``current_dependent_resistance``, ``missing_slow_branch``,
``soc_dependent_time_constants``, ``self_heating``, ``soc_drift``,
``solid_diffusion`` (the
names are defined once, in :mod:`lpvjax._effect_names`, and shared with the
hidden effects of :mod:`lpvjax.synthetic`).
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._constants import FARADAY, KELVIN, R_GAS
from ._effect_names import (
    CURRENT_DEPENDENT_RESISTANCE,
    HYSTERESIS,
    MISSING_SLOW_BRANCH,
    OCV_TEMPERATURE,
    SELF_HEATING,
    SOC_DEPENDENT_TIME_CONSTANTS,
    SOC_DRIFT,
    SOLID_DIFFUSION,
)
from ._recurrence import linear_scan
from ._sensitivity import isothermal_response
from .errors import LpvjaxError
from .model import LPVModel, node_weights

__all__ = [
    "EFFECTS",
    "Effect",
    "ExtendedModel",
    "Signals",
    "effect_class",
    "response",
]


class Signals(eqx.Module):
    """One test's inputs as the effects see them; arrays over samples (N,), padded past the test's end.

    Attributes:
        dt: hold time of each sample (s).
        current: recorded current (A, positive on discharge).
        z: coulomb-counted SoC.
        elapsed: time since the test's first sample (s).
        h: SoC node basis times the direction one-hot, (N, 2, s+1).
        mask: 1 on the test's samples, 0 on padding.
        temperature_c: the test's temperature (degC), scalar.
        initial_soc, capacity_ah, coulombic_efficiency: the test's, scalars.
        t_index, t_weight: the test's place on the model's temperature grid.
        dlogr0_dt, dlogrb_dt: ``-d ln R / dT`` (1/K) of the starting model's series resistance
            and of its summed branch resistances at this temperature (SoC 0.5, discharge): how
            much less resistance a warmer cell has.
    """

    dt: Array
    current: Array
    z: Array
    elapsed: Array
    h: Array
    mask: Array
    temperature_c: Array
    initial_soc: Array
    capacity_ah: Array
    coulombic_efficiency: Array
    t_index: Array
    t_weight: Array
    dlogr0_dt: Array
    dlogrb_dt: Array

    def at_temperature(self, table: Array) -> Array:
        """Interpolate a per-temperature-knot table (n_T, ...) at this test (the model's weights)."""
        if table.shape[0] == 1:
            return table[0]
        b = jnp.minimum(self.t_index + 1, table.shape[0] - 1)
        return table[self.t_index] * (1.0 - self.t_weight) + table[b] * self.t_weight

    @property
    def soc_basis(self) -> Array:
        """Hat functions of SoC on the model's nodes, (N, s+1) (direction summed out)."""
        return self.h.sum(axis=1)


def _r0_t(sig: Signals, theta) -> Array:
    """Small-signal series resistance (ohm) at each sample."""
    return jnp.einsum("tds,ds->t", sig.h, theta[2])


def _rc_response(dt: Array, current: Array, tau: Array, r: Array) -> Array:
    """Voltage (V) of one RC branch (time constant ``tau`` s, resistance ``r`` ohm) from rest, ZOH exact."""
    lam = jnp.exp(-dt / tau)
    return linear_scan(lam, r * (1.0 - lam) * current, jnp.zeros(()))


class Effect(eqx.Module):
    """Abstract base of a model extension (see the module docstring).

    A concrete effect is an ``equinox.Module`` whose fields are its parameters (in the scaled
    units of the module docstring).  It must set three class variables:

    - ``name``: its library name, one of :data:`lpvjax._effect_names.EFFECT_NAMES`;
    - ``stage``: when :func:`response` applies it (0: adds to the electrical response,
      1: transforms it, 2: adds an equilibrium term);
    - ``summary``: one line for reports;

    and implement both hooks, :meth:`log_tau_shift` and :meth:`apply` (an effect that acts
    through one of them makes the other the identity: ``None``, resp. ``y``), and
    :meth:`physical` and :meth:`starts`.  :meth:`check_data` is optional (by default any data
    will do), and so is :meth:`soc_smoothness` (by default no prior).  A class that misses
    one of the others cannot be instantiated (``TypeError``).
    """

    name: eqx.AbstractClassVar[str]
    stage: eqx.AbstractClassVar[int]
    summary: eqx.AbstractClassVar[str]
    #: Parameters that may also be given as one scalar for every temperature knot (a model file
    #: written before they became per-temperature, or a value shared on purpose).
    scalar_allowed: ClassVar[tuple[str, ...]] = ()
    #: Whether :func:`lpvjax.diagnose.diagnose` confirms this effect by a full joint refit whatever
    #: its linearised score: for an effect whose gain shows only once the base model's time
    #: constants move (the linearised score holds them fixed).
    confirm_always: ClassVar[bool] = False

    @abc.abstractmethod
    def log_tau_shift(self, sig: Signals) -> Array | None:
        """Per-sample shift of every branch's log time constant (ln s), (N,); ``None`` for no shift."""

    @abc.abstractmethod
    def apply(self, y: Array, sig: Signals, theta, ocv) -> Array:
        """The predicted over-voltage (V), (N,), with this effect, from ``y`` (V) without it.

        ``theta`` are the base parameters at the test's temperature and ``ocv`` the OCV table
        (see the module docstring).
        """

    @abc.abstractmethod
    def physical(self) -> dict[str, float | list[float]]:
        """The parameters in SI units (V, s, ohm, W/K, J/K, A, fractions) for reports."""

    @classmethod
    @abc.abstractmethod
    def starts(cls, model: LPVModel) -> tuple[Effect, ...]:
        """Starting points for fitting this effect to a ``model``'s residual (multi-start)."""

    def check_data(self, tests) -> str | None:
        """Why these tests cannot identify this effect (a sentence saying what to add), or ``None``."""
        return None

    def soc_smoothness(self) -> Array:
        """Residuals of a smoothness prior across SoC nodes (in the parameter's scaled unit),
        weighed by refinement's ``smooth_soc`` as the resistances' second differences are; empty
        for an effect without SoC-node parameters.  Where the data are silent (a node below
        every fit test's SoC) it sets the value; elsewhere the data outweigh it."""
        return jnp.zeros((0,))

    def implausible(self) -> str | None:
        """Why these fitted parameters are physically implausible (a sentence saying what to
        check), or ``None``.  The discrepancy workflow names no effect whose fit is implausible:
        such a fit absorbs model error instead of explaining it."""
        return None

    def caveats(self, knots) -> tuple[str, ...]:
        """Fitted values that are physically doubtful but do not make the effect implausible
        (``knots``: the model's SoC knots): each a sentence naming the node and the value.  An
        effect that is right where the tests have data can take extreme values at a node they
        hardly constrain; the workflow still names it, and its reports print these as warnings."""
        return ()

    def rest_slope_mv_per_k(self, soc: float, knots) -> float | None:
        """The temperature slope (mV/K) this effect gives the voltage of a relaxed cell at
        ``soc`` (``knots``: the model's SoC knots), or ``None`` for an effect that leaves the
        rested voltage alone.  :func:`lpvjax.diagnose` compares it with the slope that the
        tests' opening rests measure (:mod:`lpvjax.rests`)."""
        return None

    @property
    def n_parameters(self) -> int:
        """Number of scalar parameters (the size of every array leaf)."""
        return int(sum(np.size(x) for x in jax.tree.leaves(self)))


def _per_temperature(model: LPVModel, value: float) -> Array:
    return jnp.full(np.asarray(model.temperatures_c).shape, float(value))


def _n_nodes(model: LPVModel) -> int:
    return int(np.asarray(model.knots).size) + 1


def _node_socs(knots) -> np.ndarray:
    """The SoC of each node of the spline on ``knots``: the knots and SoC 1."""
    return np.append(np.asarray(knots, np.float64), 1.0)


def _list(x) -> float | list[float]:
    a = np.asarray(x, np.float64)
    return float(a) if a.ndim == 0 else a.tolist()


# --------------------------------------------------------------------------
# the library


#: A dynamic hysteresis M below -this (mV) at any temperature knot is implausible (M >= 0 by definition).
MAX_NEGATIVE_HYSTERESIS_MV = 1.0
#: A hysteresis rate gamma below this (the state settling over more than a full discharge) is implausible.
MIN_HYSTERESIS_GAMMA = 1.0


class Hysteresis(Effect):
    """Plett's one-state dynamic hysteresis plus an instantaneous term: ``y += M h + M0 s``.

    ``h[k+1] = a_k h[k] - (1 - a_k) sign(i_k)``, ``a_k = exp(-|eta i_k| gamma dt_k / (3600 Q))``
    (``h`` tends to -1 on discharge, +1 on charge, e-folding every ``1/gamma``
    of SoC moved); ``s`` is ``-sign`` of the last non-zero current
    (``sign(h0)`` before any).  ``M``, ``M0`` (mV) per temperature knot;
    ``gamma`` and the tests' common initial state ``h0 = tanh(h0_atanh)``
    shared.
    """

    m_mv: Float[Array, " n_T"]
    m0_mv: Float[Array, " n_T"]
    log_gamma: Array
    h0_atanh: Array
    name: ClassVar[str] = HYSTERESIS
    stage: ClassVar[int] = 2
    summary: ClassVar[str] = "dynamic + instantaneous hysteresis (Plett)"

    def apply(self, y, sig, theta, ocv):
        gamma = jnp.exp(self.log_gamma)
        h0 = jnp.tanh(self.h0_atanh)
        i = sig.current
        eta = jnp.where(i < 0.0, sig.coulombic_efficiency, 1.0)
        a = jnp.exp(-jnp.abs(eta * i) * gamma * sig.dt / (3600.0 * sig.capacity_ah))
        sgn = jnp.sign(i)

        def step(carry, inp):
            h, s = carry[0], carry[1]
            ak, sk = inp
            s_now = jnp.where(sk != 0.0, -sk, s)
            return jnp.stack([ak * h - (1.0 - ak) * sk, s_now]), jnp.stack([h, s_now])

        _, hs = jax.lax.scan(step, jnp.stack([h0, jnp.sign(h0)]), (a, sgn))
        m, m0 = sig.at_temperature(self.m_mv), sig.at_temperature(self.m0_mv)
        return y + 1e-3 * (m * hs[:, 0] + m0 * hs[:, 1])

    def implausible(self):
        m = np.asarray(self.m_mv, np.float64)
        gamma = float(np.exp(self.log_gamma))
        if m.min() < -MAX_NEGATIVE_HYSTERESIS_MV:
            return (f"the dynamic hysteresis M is negative ({m.min():.3g} mV at temperature knot {int(m.argmin())}): "
                    "the charge branch would lie below the discharge branch, so the term absorbs an offset "
                    "(OCV table, its temperature dependence) rather than hysteresis")
        if gamma < MIN_HYSTERESIS_GAMMA:
            return (f"the hysteresis state settles only every {1.0 / gamma:.3g} of SoC moved (gamma {gamma:.3g}), "
                    "beyond a full discharge: it acts as a slow drift or offset, not hysteresis")
        return None

    def physical(self):
        return {"M_v": _list(1e-3 * self.m_mv), "M0_v": _list(1e-3 * self.m0_mv),
                "gamma": float(jnp.exp(self.log_gamma)), "h0": float(jnp.tanh(self.h0_atanh))}

    @classmethod
    def starts(cls, model):
        return tuple(
            cls(_per_temperature(model, 5.0), _per_temperature(model, 1.0), jnp.asarray(np.log(g)), jnp.asarray(0.0))
            for g in (10.0, 100.0)
        )

    def check_data(self, tests):
        if not any(np.any(t.current_a < 0) for t in tests) or not any(np.any(t.current_a > 0) for t in tests):
            return "hysteresis needs tests that both charge and discharge; add tests with both directions."
        return None

    def log_tau_shift(self, sig):
        return None  # acts through apply only


#: :meth:`EntropicOCV.caveats`: an entropic coefficient beyond this (mV/K) at an SoC node is
#: warned.  Cells' measured dOCV/dT lie within about +-1 mV/K (graphite, LFP, NMC, NCA); the
#: bound leaves room for the steep ends of the OCV.
MAX_ENTROPIC_MV_PER_K = 2.0


class EntropicOCV(Effect):
    """Temperature-dependent OCV: ``y += dOCV/dT(z) (T - reference_c)``, ``dOCV/dT`` (mV/K) on the SoC nodes.

    For an OCV table that is right at ``reference_c`` only (e.g. measured at
    25 degC and used at every temperature); ``dOCV/dT`` is linear between the
    model's SoC nodes (its knots and 1), constant below the first.
    """

    dudt_mv_per_k: Float[Array, " s1"]
    reference_c: float = eqx.field(static=True, default=25.0)
    name: ClassVar[str] = OCV_TEMPERATURE
    stage: ClassVar[int] = 2
    summary: ClassVar[str] = "entropic OCV term dOCV/dT(SoC) (T - T_ref)"

    def apply(self, y, sig, theta, ocv):
        return y + 1e-3 * (sig.soc_basis @ self.dudt_mv_per_k) * (sig.temperature_c - self.reference_c)

    def physical(self):
        return {"dOCV_dT_v_per_k": _list(1e-3 * self.dudt_mv_per_k), "reference_c": self.reference_c}

    @classmethod
    def starts(cls, model):
        return (cls(jnp.zeros(_n_nodes(model))),)

    def check_data(self, tests):
        if len({t.temperature_c for t in tests}) < 2:
            return ("the entropic term needs fit tests at two or more temperatures (at one temperature it "
                    "cannot be told from an error of the OCV table); add tests at other temperatures.")
        if all(abs(t.temperature_c - self.reference_c) < 1.0 for t in tests):
            return (f"the entropic term is zero at its reference temperature {self.reference_c:g} degC and every test "
                    "is there; add tests at other temperatures.")
        return None

    def caveats(self, knots):
        d = np.asarray(self.dudt_mv_per_k, np.float64)
        return tuple(
            f"{OCV_TEMPERATURE}: dOCV/dT = {v:+.2f} mV/K at SoC node {z:g} is beyond the +-{MAX_ENTROPIC_MV_PER_K:g} mV/K "
            "of Li-ion cells; the fit tests hardly constrain it there (check the SoC range they cover at each "
            "temperature), so the model's OCV there is extrapolation"
            for z, v in zip(_node_socs(knots), d, strict=True) if abs(v) > MAX_ENTROPIC_MV_PER_K)

    def rest_slope_mv_per_k(self, soc, knots):  # linear between nodes, constant beyond
        return float(np.interp(float(soc), _node_socs(knots), np.asarray(self.dudt_mv_per_k, np.float64)))

    def soc_smoothness(self):
        d = self.dudt_mv_per_k  # second differences (mV/K): a node no test reaches is extrapolated linearly
        return d[2:] - 2.0 * d[1:-1] + d[:-2] if d.shape[0] >= 3 else jnp.zeros((0,))

    def log_tau_shift(self, sig):
        return None  # acts through apply only


class ButlerVolmer(Effect):
    """Current-dependent series resistance: the part ``f R0`` of R0 follows Butler-Volmer.

    The instantaneous drop becomes ``(1 - f) R0 i + b asinh(f R0 i / b)``,
    ``b = R_gas T / (alpha F)``: the same as ``R0 i`` for small currents,
    less at large ones (``y`` gains ``f R0 i - b asinh(f R0 i / b)``).  ``R0``
    is the model's, at each sample's SoC, direction and temperature;
    ``f = sigmoid(fraction_logit)`` per temperature knot (the charge-transfer share of R0
    changes with temperature), interpolated between knots like the model's weights; a
    scalar ``fraction_logit`` is one ``f`` for every temperature.  ``alpha`` (default 0.5,
    symmetric) is fixed: with one free shape parameter ``f`` and ``alpha`` are not
    separately identifiable from voltage.
    """

    fraction_logit: Float[Array, " n_T"]
    alpha: float = eqx.field(static=True, default=0.5)
    name: ClassVar[str] = CURRENT_DEPENDENT_RESISTANCE
    stage: ClassVar[int] = 0
    summary: ClassVar[str] = "Butler-Volmer (asinh) charge-transfer resistance"
    scalar_allowed: ClassVar[tuple[str, ...]] = ("fraction_logit",)

    def apply(self, y, sig, theta, ocv):
        f = jax.nn.sigmoid(self.fraction_logit)
        f = sig.at_temperature(f) if f.ndim else f
        b = R_GAS * (sig.temperature_c + KELVIN) / (self.alpha * FARADAY)
        u = f * _r0_t(sig, theta) * sig.current
        return y + u - b * jnp.arcsinh(u / b)

    def physical(self):
        return {"fraction_of_r0": _list(jax.nn.sigmoid(self.fraction_logit)), "alpha": self.alpha}

    @classmethod
    def starts(cls, model):
        return (cls(_per_temperature(model, 0.0)),)

    def log_tau_shift(self, sig):
        return None  # acts through apply only


class SlowBranch(Effect):
    """One more RC branch (the model's order was too low): ``y -= x``, ``tau`` shared, ``R`` per temperature knot.

    Independent of SoC and current direction (a diffusion tail);
    ``x[k+1] = exp(-dt/tau) x[k] + R (1 - exp(-dt/tau)) i_k``, from rest.
    """

    log_tau_s: Array
    log_r_mohm: Float[Array, " n_T"]
    name: ClassVar[str] = MISSING_SLOW_BRANCH
    stage: ClassVar[int] = 0
    summary: ClassVar[str] = "an extra slow RC branch (order too low)"

    def apply(self, y, sig, theta, ocv):
        r = 1e-3 * jnp.exp(sig.at_temperature(self.log_r_mohm))
        return y - _rc_response(sig.dt, sig.current, jnp.exp(self.log_tau_s), r)

    def physical(self):
        return {"tau_s": float(jnp.exp(self.log_tau_s)), "R_ohm": _list(1e-3 * jnp.exp(self.log_r_mohm))}

    @classmethod
    def starts(cls, model):
        slowest = float(np.exp(np.max(np.asarray(model.log_tau))))
        return tuple(cls(jnp.asarray(np.log(f * slowest)), _per_temperature(model, 0.0)) for f in (3.0, 30.0))

    def log_tau_shift(self, sig):
        return None  # acts through apply only


#: Largest change of the time constants across SoC that :class:`SocTimeConstants` may fit and still
#: be named (either way).
MAX_TAU_FACTOR = 10.0


class SocTimeConstants(Effect):
    """SoC-dependent time constants: every branch's ``tau`` times ``exp(g(z) - g(pin_soc))``.

    ``g`` is linear between the model's SoC nodes; it is pinned to 0 at
    ``pin_soc`` (default 0.5), where the base model's time constants hold,
    so that it does not compete with them.
    """

    log_factor: Float[Array, " s1"]
    pin: tuple[float, ...] = eqx.field(static=True)
    name: ClassVar[str] = SOC_DEPENDENT_TIME_CONSTANTS
    stage: ClassVar[int] = 0
    summary: ClassVar[str] = "time constants scheduled on SoC"

    def log_tau_shift(self, sig):
        return sig.soc_basis @ self.log_factor - jnp.asarray(self.pin) @ self.log_factor

    def physical(self):
        g = np.asarray(self.log_factor)
        return {"tau_factor_at_nodes": np.exp(g - np.asarray(self.pin) @ g).tolist()}

    def implausible(self):
        f = np.asarray(self.physical()["tau_factor_at_nodes"])
        worst = float(f[np.argmax(np.abs(np.log(f)))])
        if not MAX_TAU_FACTOR ** -1 <= worst <= MAX_TAU_FACTOR:
            return (f"the time constants change {worst:.3g}x across SoC (beyond {MAX_TAU_FACTOR:g}x either way): "
                    "the factor absorbs model error rather than a diffusion time constant that changes with SoC")
        return None

    @classmethod
    def starts(cls, model):
        return (cls(jnp.zeros(_n_nodes(model)), node_weights(model.knots, 0.5)),)

    def apply(self, y, sig, theta, ocv):
        return y  # acts through log_tau_shift only


class SelfHeating(Effect):
    """Self-heating: a lumped thermal state ``C_th dT/dt = P - hA (T - T_amb)`` warms the cell.

    ``P = -i y`` (W) is the electrical power into the over-voltage (Joule
    heat of the series resistance and of the branches, in the mean).  The
    warmer cell has less resistance: the ohmic part ``-R0 i`` of the
    over-voltage is scaled by ``exp(-k0 dT)``, the rest by ``exp(-kb dT)``,
    with the starting model's ``k = -d ln R / dT`` (:class:`Signals`) —
    quasi-static: exact for the ohmic part, a good reading for branches
    faster than the thermal time constant ``C_th / hA``.  Parameters ``hA``
    (W/K) and ``C_th`` (J/K), log-scaled.
    """

    log_ha: Array
    log_cth: Array
    name: ClassVar[str] = SELF_HEATING
    stage: ClassVar[int] = 1
    summary: ClassVar[str] = "I^2 R self-heating through a lumped thermal state"

    def temperature_rise(self, y: Array, sig: Signals) -> Array:
        """Cell temperature above ambient (K) at each sample, for electrical over-voltage ``y`` (V)."""
        ha, cth = jnp.exp(self.log_ha), jnp.exp(self.log_cth)
        heat = -sig.current * y  # W
        return _rc_response(sig.dt, heat, cth / ha, 1.0 / ha)  # the thermal state is an RC branch

    def apply(self, y, sig, theta, ocv):
        rise = self.temperature_rise(y, sig)
        ohmic = -_r0_t(sig, theta) * sig.current
        return ohmic * jnp.exp(-sig.dlogr0_dt * rise) + (y - ohmic) * jnp.exp(-sig.dlogrb_dt * rise)

    def physical(self):
        ha, cth = float(jnp.exp(self.log_ha)), float(jnp.exp(self.log_cth))
        return {"hA_w_per_k": ha, "heat_capacity_j_per_k": cth, "thermal_time_constant_s": cth / ha}

    @classmethod
    def starts(cls, model):
        return tuple(cls(jnp.asarray(np.log(ha)), jnp.asarray(np.log(ha * 1000.0))) for ha in (0.1, 1.0))

    def log_tau_shift(self, sig):
        return None  # acts through apply only


#: Largest capacity error that :class:`SocDrift` may fit and still be named (fraction): a
#: cycler's coulomb count and a measured capacity agree far better than this.
MAX_CAPACITY_ERROR = 0.10


class SocDrift(Effect):
    """SoC drift of coulomb counting: a current-sensor offset and a capacity error.

    The recorded current is the true one plus ``offset`` (A) and the
    capacity used for counting is ``(1 + capacity_error)`` times the true
    one, so the true SoC is ``z + offset t / (3600 Q) + capacity_error (z - z0)``
    and the prediction gains ``OCV(z_true) - OCV(z)`` plus the model's
    response to the missing constant current ``-offset`` from rest,
    ``offset (R0 + sum_k R_k (1 - exp(-t / tau_k)))`` (resistances at each
    sample).  Parameters in units of 10 mA and percent.
    """

    offset_10ma: Array
    capacity_error_pct: Array
    name: ClassVar[str] = SOC_DRIFT
    stage: ClassVar[int] = 2
    summary: ClassVar[str] = "coulomb-counting drift (current offset, capacity error)"

    def soc_error(self, sig: Signals) -> Array:
        """True minus counted SoC at each sample."""
        off = 0.01 * self.offset_10ma
        return off * sig.elapsed / (3600.0 * sig.capacity_ah) + 0.01 * self.capacity_error_pct * (sig.z - sig.initial_soc)

    def apply(self, y, sig, theta, ocv):
        temp = jnp.full_like(sig.z, sig.temperature_c)
        dz = self.soc_error(sig)
        shift = ocv(sig.z + dz, temp, extrapolate=True) - ocv(sig.z, temp, extrapolate=True)
        tau = jnp.exp(theta[0])  # (n,)
        rk = jnp.einsum("tds,kds->tk", sig.h, theta[1])
        step = _r0_t(sig, theta) + jnp.sum(rk * (1.0 - jnp.exp(-sig.elapsed[:, None] / tau)), axis=1)
        return y + shift + step * 0.01 * self.offset_10ma

    def physical(self):
        return {"current_offset_a": 0.01 * float(self.offset_10ma), "capacity_error": 0.01 * float(self.capacity_error_pct)}

    def implausible(self):
        err = 0.01 * float(self.capacity_error_pct)
        if abs(err) > MAX_CAPACITY_ERROR:
            return (f"a capacity error of {100 * err:+.1f} % (beyond +-{100 * MAX_CAPACITY_ERROR:g} %): either the "
                    "campaign's capacity_ah is wrong (measure it, e.g. with a C/20 discharge) or the drift absorbs "
                    "model error")
        return None

    @classmethod
    def starts(cls, model):
        return (cls(jnp.asarray(0.0), jnp.asarray(0.0)),)

    def log_tau_shift(self, sig):
        return None  # acts through apply only


#: Largest steady-state lag of the surface SoC behind the bulk at 1C (fraction of capacity) that
#: :class:`SolidDiffusion` may fit and still be named.
MAX_SURFACE_LAG_PER_C = 0.5


class SolidDiffusion(Effect):
    """OCV at the particles' surface SoC (solid-phase diffusion): ``y += OCV(z - dz) - OCV(z)``.

    Under current the surface of the active material runs ahead of its bulk (emptier on
    discharge, fuller on charge), and the equilibrium potential at the terminals is the
    surface's.  The lag ``dz`` (fraction of capacity) is one diffusion state per test, from
    rest: ``dz[k+1] = a_k dz[k] + (1 - a_k) g tau eta_k i_k / (3600 Q)``, ``a_k = exp(-dt_k /
    tau)``, so that in steady current the surface lags by the charge of ``g tau`` seconds.
    ``tau`` (s) per temperature knot (diffusion slows when cold), ``g`` shared (a geometry
    ratio).  Linearised, it is one more RC branch whose resistance follows the OCV slope
    ``dOCV/dz``; the model's own branches, scheduled on SoC through knots, cannot follow the
    slope where it changes faster than the knot spacing (the ends of an LFP plateau) nor its
    non-linearity in the lag at high current.
    """

    log_tau_s: Float[Array, " n_T"]
    log_gain: Array
    name: ClassVar[str] = SOLID_DIFFUSION
    stage: ClassVar[int] = 2
    summary: ClassVar[str] = "OCV at the particle-surface SoC (solid-phase diffusion)"
    scalar_allowed: ClassVar[tuple[str, ...]] = ("log_tau_s",)
    #: Its linear part is an RC branch like the model's own, which absorbed it in the fit: the
    #: gain appears only when those branches' time constants are refitted with it.
    confirm_always: ClassVar[bool] = True

    def surface_lag(self, sig: Signals) -> Array:
        """Bulk minus surface SoC (fraction of capacity) at each sample, (N,)."""
        tau = jnp.exp(sig.at_temperature(self.log_tau_s) if self.log_tau_s.ndim else self.log_tau_s)
        lam = jnp.exp(-sig.dt / tau)
        eta = jnp.where(sig.current < 0.0, sig.coulombic_efficiency, 1.0)
        rate = eta * sig.current / (3600.0 * sig.capacity_ah)  # SoC per second
        return linear_scan(lam, (1.0 - lam) * jnp.exp(self.log_gain) * tau * rate, jnp.zeros(()))

    def apply(self, y, sig, theta, ocv):
        temp = jnp.full_like(sig.z, sig.temperature_c)
        dz = self.surface_lag(sig)
        return y + ocv(sig.z - dz, temp, extrapolate=True) - ocv(sig.z, temp, extrapolate=True)

    def lag_per_c(self) -> np.ndarray:
        """The steady-state surface lag at 1C, ``g tau / 3600`` (fraction of capacity), per temperature knot."""
        return np.exp(np.asarray(self.log_gain)) * np.exp(np.atleast_1d(np.asarray(self.log_tau_s))) / 3600.0

    def physical(self):
        return {"tau_s": _list(jnp.exp(self.log_tau_s)), "gain": float(jnp.exp(self.log_gain)),
                "lag_at_1c": _list(self.lag_per_c())}

    def implausible(self):
        lag = self.lag_per_c()
        if float(lag.max()) > MAX_SURFACE_LAG_PER_C:
            return (f"a surface-SoC lag of {lag.max():.2f} of capacity at 1C (beyond {MAX_SURFACE_LAG_PER_C:g} at "
                    f"temperature knot {int(lag.argmax())}): no cell's particles lag that far; the diffusion state "
                    "absorbs model error (an OCV-table error, a missing slow branch)")
        return None

    @classmethod
    def starts(cls, model):
        return tuple(cls(_per_temperature(model, np.log(t)), jnp.asarray(0.0)) for t in (100.0, 1000.0))

    def log_tau_shift(self, sig):
        return None  # acts through apply only


#: The library of candidate effects, by name.
EFFECTS: dict[str, type[Effect]] = {
    cls.name: cls
    for cls in (Hysteresis, EntropicOCV, ButlerVolmer, SlowBranch, SocTimeConstants, SelfHeating, SocDrift,
                SolidDiffusion)
}


def effect_class(name: str) -> type[Effect]:
    """The effect class of a library name; an unknown name is an error that lists the library."""
    try:
        return EFFECTS[name]
    except KeyError:
        import difflib

        close = difflib.get_close_matches(str(name), EFFECTS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise LpvjaxError(f"unknown effect {name!r}; choose from {', '.join(EFFECTS)}.{hint}") from None


# --------------------------------------------------------------------------
# the extended model and its response


class ExtendedModel(eqx.Module):
    """An :class:`~lpvjax.model.LPVModel` with extensions (:class:`Effect`), simulated and refined as one.

    The base model's grid reads through as properties (``temperatures_c``, ``knots``,
    ``soc_range``, ``temperature_range``, ``interpolation``, ``order``); its parameters and
    methods, which leave the effects out, are those of ``base``.
    """

    base: LPVModel
    effects: tuple[Effect, ...]

    def __check_init__(self):
        names = [e.name for e in self.effects]
        if len(set(names)) != len(names):
            raise LpvjaxError(f"ExtendedModel: effects {names} repeat one; each effect may appear once.")

    @property
    def temperatures_c(self) -> Float[Array, " n_T"]:
        """The base model's temperature knots (degC)."""
        return self.base.temperatures_c

    @property
    def knots(self) -> Float[Array, " s"]:
        """The base model's SoC spline knots (fractions)."""
        return self.base.knots

    @property
    def soc_range(self) -> tuple[float, float]:
        """SoC range (fractions) the base model was identified on."""
        return self.base.soc_range

    @property
    def temperature_range(self) -> tuple[float, float]:
        """Temperature range (degC) of the base model's knots."""
        return self.base.temperature_range

    @property
    def interpolation(self) -> str:
        """How the base model interpolates over temperature (``"arrhenius"`` or ``"linear"``)."""
        return self.base.interpolation

    @property
    def order(self) -> int:
        """Number of RC branches of the base model (the effects' own states not counted)."""
        return self.base.order

    @property
    def effect_names(self) -> tuple[str, ...]:
        """Library names of the effects, in order."""
        return tuple(e.name for e in self.effects)

    def with_effect(self, effect: Effect) -> ExtendedModel:
        """This model plus ``effect`` (replacing an effect of the same name)."""
        return ExtendedModel(self.base, tuple(e for e in self.effects if e.name != effect.name) + (effect,))


def split_model(model) -> tuple[LPVModel, tuple[Effect, ...]]:
    """``(base LPVModel, effects)`` of a plain or extended model."""
    if isinstance(model, ExtendedModel):
        return model.base, model.effects
    if isinstance(model, LPVModel):
        return model, ()
    raise LpvjaxError(f"expected an LPVModel or ExtendedModel, got {type(model).__name__}.")


def response(theta, sig: Signals, effects: tuple[Effect, ...], ocv) -> Float[Array, " N"]:
    """Predicted over-voltage (V) of one test: the base response with every effect applied.

    ``theta`` are the base parameters at the test's temperature (see the
    module docstring); pure and differentiable (forward mode).
    """
    shifts = [s for e in effects if (s := e.log_tau_shift(sig)) is not None]
    if shifts:
        n = theta[0].shape[0]
        theta = (*theta[:4], jnp.broadcast_to(sum(shifts)[:, None], (sig.dt.shape[0], n)))
    y = isothermal_response(theta, sig.dt, sig.current, sig.h)
    for e in sorted(effects, key=lambda e: e.stage):
        y = e.apply(y, sig, theta, ocv)
    return y
