"""lpvjax: linear-parameter-varying battery models from cycler data.

Implements Hu & Yurkovich (J. Power Sources, 2011): subspace identification
of an LPV over-voltage model per temperature, its RC standard form, and its
interpolation over temperature; plus a differentiable simulator, a joint
optimistix refinement over all temperatures, and a discrepancy workflow that
names a missing effect (:mod:`lpvjax.effects`), adds it and refits.

Importing this package enables float64 in JAX (``jax_enable_x64``) for the
whole process; see :mod:`lpvjax._x64`.
"""

from . import _x64 as _x64
from . import _cache as _cache
from . import effects as effects
from . import synthetic as synthetic
from .campaign import Campaign as Campaign
from .campaign import load_campaign as load_campaign
from .campaign import save_campaign as save_campaign
from .data import Test as Test
from .data import make_test as make_test
from .data import resample as resample
from .data import soc as soc
from .diagnose import Diagnosis as Diagnosis
from .diagnose import diagnose as diagnose
from .diagnose import find_effects as find_effects
from .diagnose import repair as repair
from .effects import ExtendedModel as ExtendedModel
from .errors import DataError as DataError
from .errors import DataWarning as DataWarning
from .errors import ExcitationError as ExcitationError
from .errors import FitError as FitError
from .errors import LpvjaxError as LpvjaxError
from .errors import OrderError as OrderError
from .isothermal import EquivalentCircuit as EquivalentCircuit
from .isothermal import IsothermalModel as IsothermalModel
from .isothermal import IdentifyOptions as IdentifyOptions
from .isothermal import equivalent_circuit as equivalent_circuit
from .isothermal import identify_isothermal as identify_isothermal
from .iterative import identify_iterative as identify_iterative
from .kinetics import KineticsFit as KineticsFit
from .kinetics import effective_current as effective_current
from .kinetics import identify_kinetics as identify_kinetics
from .knot_search import KnotSearch as KnotSearch
from .knot_search import search_knots as search_knots
from .localise import localise as localise
from .model import LPVModel as LPVModel
from .model import from_isothermal as from_isothermal
from .ocv import OCVTable as OCVTable
from .ocv import extract_ocv as extract_ocv
from .ocv import make_ocv_table as make_ocv_table
from .ocv import overvoltage as overvoltage
from .pipeline import fit_campaign as fit_campaign
from .pipeline import validate_campaign as validate_campaign
from .pybamm_export import to_pybamm as to_pybamm
from .refine import RefineOptions as RefineOptions
from .refine import RefineResult as RefineResult
from .refine import Status as Status
from .refine import refine as refine
from .rests import leading_rests as leading_rests
from .rests import temperature_slopes as temperature_slopes
from .scheduling import check_excitation as check_excitation
from .scheduling import scheduling_input as scheduling_input
from .scheduling import spline_basis as spline_basis
from .serialization import load_model as load_model
from .serialization import save_model as save_model
from .simulate import simulate as simulate
from .standard_form import to_standard_form as to_standard_form
from .subspace import SubspaceError as SubspaceError
from .subspace import SubspaceResult as SubspaceResult
from .subspace import choose_order as choose_order
from .subspace import identify as identify

__version__ = "0.1.0"
