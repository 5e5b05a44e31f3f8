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
into every Arrhenius term and the entropic term), :class:`SensorOffset`
(the recorded current is the true current plus a bias) and :class:`SolidDiffusion`
(the OCV at the particles' surface SoC, which lags the bulk under current).  Defaults are sized
for a 2.3 Ah LFP cell; see each class.  Each is switched on under the name of
the :mod:`lpvjax.effects` extension that models it (one vocabulary,
:mod:`lpvjax._effect_names`): ``hysteresis``, ``ocv_temperature``,
``current_dependent_resistance``, ``missing_slow_branch``,
``soc_dependent_time_constants``, ``self_heating``, ``soc_drift``,
``solid_diffusion``.

Everything but self-heating is solved without a loop over samples (the
linear recursions by a log-depth prefix scan); with self-heating the
temperature trajectory is found by a fixed-point (Picard) iteration of that
same vectorised solution, which converges to the sequential solution of the
causal model (to 1e-11 K; typically 5-20 iterations).

Layout
------
One job per module; this package only re-exports their public names.

- :mod:`~lpvjax.synthetic.cell`: :class:`CellParams` and :func:`make_cell_params`;
- :mod:`~lpvjax.synthetic.hidden_effects`: the hidden effects' configuration, :class:`Effects`;
- :mod:`~lpvjax.synthetic.truth`: the simulator, :func:`simulate_cell` and :class:`SimInfo`;
- :mod:`~lpvjax.synthetic.parameters`: the true parameters and OCV (:func:`true_parameters`,
  :func:`true_ocv`, :func:`true_ocv_table`);
- :mod:`~lpvjax.synthetic.a123`: the built-in A123-like cell;
- :mod:`~lpvjax.synthetic.campaign`: test campaigns (:func:`make_campaign`, :func:`write_campaign`);
- :mod:`~lpvjax.synthetic.bridge`: the truth as an lpvjax model (:func:`true_model`);
- ``_profiles`` (current profiles, re-exported here) and ``_evaluate`` (the cell's parameter
  tables evaluated at SoC, temperature and direction; package-internal);
- :mod:`~lpvjax.synthetic.dfn`: physics-based (PyBaMM) campaigns; not imported here, PyBaMM is
  an optional extra.
"""


from __future__ import annotations

from .._constants import FARADAY as FARADAY
from .._constants import KELVIN as KELVIN
from .._constants import R_GAS as R_GAS
from ._profiles import drive_cycle_profile as drive_cycle_profile
from ._profiles import hppc_profile as hppc_profile
from ._profiles import linear_recurrence as linear_recurrence
from ._profiles import pulse_profile as pulse_profile
from ._profiles import step_profile as step_profile
from .a123 import CAMPAIGN_TEMPERATURES as CAMPAIGN_TEMPERATURES
from .a123 import a123_like_ocv as a123_like_ocv
from .a123 import a123_like_params as a123_like_params
from .bridge import TRUE_MODEL_KNOTS as TRUE_MODEL_KNOTS
from .bridge import true_model as true_model
from .campaign import make_campaign as make_campaign
from .campaign import make_ocv_tests as make_ocv_tests
from .campaign import write_campaign as write_campaign
from .cell import CHARGE as CHARGE
from .cell import DISCHARGE as DISCHARGE
from .cell import CellParameterError as CellParameterError
from .cell import CellParams as CellParams
from .cell import make_cell_params as make_cell_params
from .hidden_effects import ButlerVolmer as ButlerVolmer
from .hidden_effects import Effects as Effects
from .hidden_effects import EntropicOCV as EntropicOCV
from .hidden_effects import Hysteresis as Hysteresis
from .hidden_effects import SelfHeating as SelfHeating
from .hidden_effects import SensorOffset as SensorOffset
from .hidden_effects import SlowBranch as SlowBranch
from .hidden_effects import SocTimeConstants as SocTimeConstants
from .hidden_effects import SolidDiffusion as SolidDiffusion
from .parameters import TrueParameters as TrueParameters
from .parameters import true_ocv as true_ocv
from .parameters import true_ocv_table as true_ocv_table
from .parameters import true_parameters as true_parameters
from .truth import SimInfo as SimInfo
from .truth import simulate_cell as simulate_cell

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
    "SolidDiffusion",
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
