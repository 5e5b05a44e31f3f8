"""The names of the model effects: one vocabulary for :mod:`lpvjax.effects` and :mod:`lpvjax.synthetic`.

An effect is something the plain LPV model of Hu & Yurkovich (2011) does not
contain.  :mod:`lpvjax.effects` names its candidate extensions with these
strings (``Effect.name``, the keys of ``lpvjax.effects.EFFECTS``, the model
file's ``"effects"`` list); :mod:`lpvjax.synthetic` names the hidden effects of
its truth cell with the same strings (the fields of
``lpvjax.synthetic.Effects``), so the effect a synthetic campaign hides is the
effect the discrepancy workflow should name.
"""

from __future__ import annotations

from typing import Final

#: Dynamic plus instantaneous OCV hysteresis (Plett's one-state model).
HYSTERESIS: Final = "hysteresis"
#: Temperature-dependent OCV, the entropic term ``dOCV/dT(SoC) (T - T_ref)``.
OCV_TEMPERATURE: Final = "ocv_temperature"
#: Current-dependent (Butler-Volmer, asinh) charge-transfer part of the series resistance.
CURRENT_DEPENDENT_RESISTANCE: Final = "current_dependent_resistance"
#: One RC branch more than the model has (a slow diffusion tail).
MISSING_SLOW_BRANCH: Final = "missing_slow_branch"
#: Branch time constants that depend on SoC.
SOC_DEPENDENT_TIME_CONSTANTS: Final = "soc_dependent_time_constants"
#: Joule self-heating through a lumped thermal state.
SELF_HEATING: Final = "self_heating"
#: Drift of the coulomb-counted SoC (a current-sensor offset, a capacity error).
SOC_DRIFT: Final = "soc_drift"

#: Solid-phase diffusion: the OCV the terminals see is that of the particles' surface SoC.
SOLID_DIFFUSION: Final = "solid_diffusion"

#: Every effect name, in the library's order.
EFFECT_NAMES: Final[tuple[str, ...]] = (
    HYSTERESIS,
    OCV_TEMPERATURE,
    CURRENT_DEPENDENT_RESISTANCE,
    MISSING_SLOW_BRANCH,
    SOC_DEPENDENT_TIME_CONSTANTS,
    SELF_HEATING,
    SOC_DRIFT,
    SOLID_DIFFUSION,
)

#: The effects ``lpvjax fit --refine`` adds after the refinement where the discrepancy workflow finds
#: them significant on the fit tests (``--effects`` changes the list): solid diffusion, which every
#: electrochemical cell has and the RC branches of the LPV model can follow only in part.
FIT_EFFECTS: Final[tuple[str, ...]] = (SOLID_DIFFUSION,)
