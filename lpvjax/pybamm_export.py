"""Export an :class:`~lpvjax.model.LPVModel` to PyBaMM's Thevenin equivalent-circuit model.

Optional: needs the ``pybamm`` extra (``pip install "lpvjax[pybamm]"``).
PyBaMM is imported only inside these functions, never by the rest of lpvjax.

- :func:`to_pybamm` builds a ``pybamm.ParameterValues`` for
  ``pybamm.equivalent_circuit.Thevenin``: R0, R_k and C_k as PyBaMM
  expressions of SoC, cell temperature and current direction, the OCV at the
  ambient temperature, capacity, initial SoC and initial branch voltages, and
  an isothermal cell at the ambient temperature.
- :func:`pybamm_model` builds the matching Thevenin model (``model.order`` RC
  elements, SoC equation with the coulombic efficiency on charge).
- :func:`pybamm_current` turns a sampled (zero-order-hold) current into
  PyBaMM's ``"Current function [A]"``; :func:`simulate_pybamm` runs one
  :class:`~lpvjax.data.Test` through PyBaMM and returns a
  :class:`~lpvjax.simulate.Simulation` like :func:`lpvjax.simulate`.

Conventions: PyBaMM's ECM, like lpvjax, takes current positive on discharge
(``dSoC/dt = -I / (3600 Q)``, ``V = OCV - R0 I + sum_k v_k``).  Its RC-element
voltage ``v_k`` (``"Element-k overpotential [V]"``, ``dv/dt = -v/tau - R I/tau``)
is the negative of lpvjax's branch state ``x_k`` (positive on discharge).

What is exact and what is approximated (compared with :func:`lpvjax.simulate`):

- R0, R_k and tau_k are PyBaMM expressions with the model's own numbers and
  formulas: the SoC spline ``c_0 + sum_j c_j max(z - rho_j, 0)``, the
  coefficient set chosen by the sign of the current (discharge for ``I > 0``,
  charge for ``I <= 0``, as in lpvjax; at ``I = 0`` the choice has no effect,
  since the ohmic drop and the branch drive vanish and tau_k does not depend on
  direction), and the interpolation over temperature (Arrhenius: log node
  resistances and log tau linear in 1/T; or linear in T), with the end
  segments extended beyond the temperature grid as lpvjax's
  ``extrapolate=True`` does.  ``C_k = tau_k / R_k`` is built from the same
  ``R_k`` expression, so PyBaMM's ``tau = R_k C_k`` is tau_k to rounding.
- OCV: PyBaMM's ECM OCV is a function of SoC only.  The export is the
  OCV table's curve at the ambient temperature (linear in temperature between
  table rows, as :class:`~lpvjax.ocv.OCVTable` does) on the table's SoC
  points, linearly interpolated in SoC (``pybamm.Interpolant``, linear) --
  the table's own interpolation, so exact at that temperature.  It does not
  follow the cell temperature; the entropic coefficient is set to 0.
- Coulombic efficiency: PyBaMM's stock ECM counts charge without one.  The
  model from :func:`pybamm_model` replaces its SoC equation by lpvjax's,
  ``dz/dt = -eta I / (3600 Q)`` with ``eta`` (parameter
  ``"Coulombic efficiency on charge"``) applied for ``I < 0`` only; a stock
  Thevenin model ignores that parameter (exact only for ``eta = 1``).
- Time: lpvjax discretises each sample exactly (zero-order hold) with the
  resistances frozen at the SoC at the sample's start; PyBaMM integrates the
  ODE (IDA, to its tolerances) with resistances following the SoC
  continuously.  The difference is of order
  ``dt |dz/dt| |dR/dz| |I|``: microvolts at 1 s and a few C.
- Temperature: isothermal.  The cell's thermal mass is set huge
  (``"Cell thermal mass [J/K]"`` = 1e30) so the cell stays at its initial
  temperature, the ambient; set the thermal keys of the returned parameters
  to the cell's values to let it heat (the resistances then follow the cell
  temperature, the OCV does not).
- Limits: PyBaMM stops at SoC 0 and 1 and at the voltage cut-offs; it does
  not check the SoC range the model was identified on (lpvjax's
  :func:`~lpvjax.simulate.simulate` does; :func:`simulate_pybamm` checks
  the test before running it).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike

from .data import Test, soc
from .errors import LpvjaxError
from .model import SOC_MARGIN, LPVModel, check_soc, check_temperatures, node_matrix
from .ocv import OCVTable, check_coverage

#: Install hint used in the error raised when PyBaMM is missing.
INSTALL_HINT = 'pip install "lpvjax[pybamm]"'
#: PyBaMM parameter holding the coulombic efficiency applied on charge (read by :func:`pybamm_model`).
ETA_PARAMETER = "Coulombic efficiency on charge"
#: Thermal mass (J/K) that keeps the exported cell at the ambient temperature.
ISOTHERMAL_MASS = 1e30
_KELVIN = 273.15


def _import_pybamm(what: str):
    try:
        import pybamm
    except ImportError as err:
        raise LpvjaxError(
            f"{what} needs PyBaMM, which is not installed (or failed to import: {err}). "
            f"Install it with: {INSTALL_HINT}"
        ) from err
    return pybamm


# --------------------------------------------------------------------------
# the model


def _plain_only(model, what: str) -> None:
    """An extended model's effects have no Thevenin counterpart: refuse rather than drop them."""
    from .effects import ExtendedModel

    if isinstance(model, ExtendedModel):
        raise LpvjaxError(
            f"{what}: the model has effects {list(model.effect_names)}, which PyBaMM's Thevenin model cannot "
            "represent; export its base model explicitly (model.base) and know that the effects are left out."
        )


def pybamm_model(model: LPVModel, *, name: str = "lpvjax Thevenin model"):
    """PyBaMM Thevenin model with ``model.order`` RC elements, ready for :func:`to_pybamm`'s parameters.

    It is ``pybamm.equivalent_circuit.Thevenin(options={"number of rc
    elements": n})`` with one change: the SoC equation applies the coulombic
    efficiency on charge, ``dz/dt = -eta I / (3600 Q)`` with ``eta`` =
    ``"Coulombic efficiency on charge"`` for ``I < 0`` and 1 otherwise
    (lpvjax's coulomb counting).  Raises :class:`~lpvjax.errors.LpvjaxError`
    if PyBaMM is missing.
    """
    _plain_only(model, "pybamm_model")
    pybamm = _import_pybamm("pybamm_model")
    n = int(model.order)
    if n < 1:
        raise LpvjaxError(f"pybamm_model: the model has order {n}; PyBaMM's Thevenin model needs an RC branch.")
    ecm = pybamm.equivalent_circuit.Thevenin(name=name, options={"number of rc elements": n}, build=False)
    ecm.submodels["Open-circuit voltage"] = _ocv_element(pybamm)(ecm.param, ecm.options)
    ecm.build_model()
    return ecm


def _ocv_element(pybamm):
    """PyBaMM's OCV element with lpvjax's SoC equation (coulombic efficiency on charge)."""

    class OCVElementWithEfficiency(pybamm.equivalent_circuit_elements.OCVElement):
        def set_rhs(self, variables):
            z, current = variables["SoC"], variables["Current [A]"]
            eta = pybamm.Parameter(ETA_PARAMETER)
            counted = current * (1 - (1 - eta) * (current < 0))
            self.rhs = {z: -counted / self.param.cell_capacity / 3600}

    return OCVElementWithEfficiency


# --------------------------------------------------------------------------
# parameters


def _check_number(name: str, value, ok, hint: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise LpvjaxError(f"to_pybamm: {name} = {value!r} is not a number; give {hint}.") from None
    if not np.isfinite(x) or not ok(x):
        raise LpvjaxError(f"to_pybamm: {name} = {value!r} is invalid; give {hint}.")
    return x


def _segments(pybamm, temperature, grid: np.ndarray) -> list:
    """Indicator expressions of the temperature segments [T_k, T_k+1) (end segments extended)."""
    m = grid.size - 1
    out = []
    for k in range(m):
        ind = pybamm.Scalar(1.0)
        if k > 0:
            ind = ind * (temperature >= float(grid[k]))
        if k < m - 1:
            ind = ind * (temperature < float(grid[k + 1]))
        out.append(ind)
    return out


def _piecewise_affine(segments: list, x, grid_x: np.ndarray, values: np.ndarray):
    """Expression linear in ``x`` on each segment through ``(grid_x[k], values[k])`` and the next point."""
    if len(segments) == 1:  # two knots: one segment, no switch
        b = (values[1] - values[0]) / (grid_x[1] - grid_x[0])
        return float(values[0] - b * grid_x[0]) + float(b) * x
    b = np.diff(values) / np.diff(grid_x)
    a = values[:-1] - b * grid_x[:-1]
    intercept = sum(float(a[k]) * s for k, s in enumerate(segments))
    slope = sum(float(b[k]) * s for k, s in enumerate(segments))
    return intercept + slope * x


class _Exporter:
    """Builds the PyBaMM expressions of R0(z, T, dir), R_k(z, T, dir) and tau_k(T) of one model."""

    def __init__(self, model: LPVModel):
        self.model = model
        self.knots = np.asarray(model.knots, np.float64)
        self.temps = np.asarray(model.temperatures_c, np.float64)
        self.M = node_matrix(self.knots)  # node values = M @ coefficients
        self.log_tau = np.asarray(model.log_tau, np.float64)  # (n_T, n)
        # per resistance: (n_T, 2, s+1) coefficients; resistance 0 is R0, k >= 1 is branch k
        r = np.asarray(model.r_coef, np.float64)
        self.coefs = [np.asarray(model.r0_coef, np.float64)] + [r[:, k] for k in range(r.shape[1])]
        self._check()

    def _check(self) -> None:
        names = ["R0"] + [f"R{k + 1}" for k in range(len(self.coefs) - 1)]
        nodes = np.concatenate([self.knots, [1.0]])
        arrhenius = self.model.interpolation == "arrhenius" and self.temps.size > 1
        for j, (name, coef) in enumerate(zip(names, self.coefs)):
            vals = coef @ self.M.T  # (n_T, 2, s+1)
            if (j > 0 or arrhenius) and np.any(vals <= 0):
                t, d, s = np.argwhere(vals <= 0)[0]
                why = ("C_k = tau_k / R_k needs positive branch resistances" if j > 0
                       else "Arrhenius interpolation over temperature needs positive resistances")
                raise LpvjaxError(
                    f"to_pybamm: {name} is {vals[t, d, s]:.4g} ohm at SoC node {nodes[s]:g}, "
                    f"{self.temps[t]:g} degC, {('charge', 'discharge')[d]}; {why}. Refine the model "
                    "(lpvjax.refine) so that every resistance is positive."
                )

    def resistance(self, pybamm, j: int, temperature, current, z):
        """Resistance ``j`` (0 = R0, k = branch k) in ohm as a PyBaMM expression."""
        by_dir = [self._spline(pybamm, self._coefficients(pybamm, self.coefs[j][:, d], temperature), z)
                  for d in range(2)]
        return by_dir[0] + (current > 0) * (by_dir[1] - by_dir[0])

    def tau(self, pybamm, k: int, temperature):
        """Time constant of branch ``k`` (1-based) in s as a PyBaMM expression."""
        lt = self.log_tau[:, k - 1]
        if self.temps.size == 1:
            return pybamm.Scalar(float(np.exp(lt[0])))
        return pybamm.exp(self._affine(pybamm, temperature, lt))

    def _affine(self, pybamm, temperature, values: np.ndarray):
        """Piecewise-affine interpolation of ``values`` (n_T, ...) in 1/T (Arrhenius) or T (linear)."""
        if self.model.interpolation == "arrhenius":
            grid_x, x = 1.0 / (self.temps + _KELVIN), 1.0 / (temperature + _KELVIN)
        else:
            grid_x, x = self.temps, temperature
        segments = _segments(pybamm, temperature, self.temps)
        return _piecewise_affine(segments, x, grid_x, values)

    def _coefficients(self, pybamm, coef: np.ndarray, temperature) -> list:
        """Spline coefficients (s+1 expressions or numbers) at ``temperature``; ``coef`` is (n_T, s+1)."""
        if self.temps.size == 1:
            return [float(c) for c in coef[0]]
        if self.model.interpolation == "linear":
            return [self._affine(pybamm, temperature, coef[:, j]) for j in range(coef.shape[1])]
        # Arrhenius: log node values linear in 1/T, then back to coefficients (model.nodes_to_coef)
        log_nodes = np.log(coef @ self.M.T)
        vals = [pybamm.exp(self._affine(pybamm, temperature, log_nodes[:, j])) for j in range(log_nodes.shape[1])]
        nodes = np.concatenate([self.knots, [1.0]])
        slopes = [(vals[j + 1] - vals[j]) / float(nodes[j + 1] - nodes[j]) for j in range(len(vals) - 1)]
        return [vals[0]] + slopes[:1] + [slopes[j] - slopes[j - 1] for j in range(1, len(slopes))]

    def _spline(self, pybamm, c: list, z):
        out = c[0]
        for j, knot in enumerate(self.knots):
            out = out + c[j + 1] * pybamm.maximum(z - float(knot), 0.0)
        return out if isinstance(out, pybamm.Symbol) else pybamm.Scalar(float(out))


def to_pybamm(
    model: LPVModel,
    ocv: OCVTable,
    *,
    capacity_ah: float,
    initial_soc: float,
    ambient_temperature_c: float,
    coulombic_efficiency: float = 1.0,
    initial_branch_voltages_v: ArrayLike | None = None,
    current_a=0.0,
    voltage_cutoffs_v: tuple[float, float] = (0.0, 5.0),
    extrapolate: bool = False,
):
    """``pybamm.ParameterValues`` of ``model`` for PyBaMM's Thevenin ECM (see :func:`pybamm_model`).

    Keys set: ``"R0 [Ohm]"``, ``"R<k> [Ohm]"`` and ``"C<k> [F]"`` for
    k = 1..n (functions of cell temperature in degC, current in A, positive
    on discharge, and SoC: lpvjax's splines, direction switch and
    temperature interpolation; ``C_k = tau_k / R_k``), ``"Open-circuit
    voltage [V]"`` (the OCV table at ``ambient_temperature_c``, linear in
    SoC), ``"Cell capacity [A.h]"`` and ``"Nominal cell capacity [A.h]"``
    (``capacity_ah``), ``"Initial SoC"``, ``"Element-<k> initial
    overpotential [V]"`` (``-initial_branch_voltages_v``, default 0: a cell
    after a long rest), ``"Coulombic efficiency on charge"``, ``"Current
    function [A]"`` (``current_a``: a number or a function of time, e.g.
    :func:`pybamm_current`), the voltage cut-offs (V; lpvjax has none, so
    the default (0, 5) V never stops a run) and an isothermal cell at
    ``ambient_temperature_c`` (degC; see the module notes for what is exact).

    Raises :class:`~lpvjax.errors.LpvjaxError` naming the parameter when
    PyBaMM is missing, a number is invalid, ``ambient_temperature_c`` is
    outside the model's temperature grid or the OCV table's temperatures,
    ``initial_soc`` is outside the OCV table or the model's identified SoC
    range (the last two are allowed with ``extrapolate=True``), or a branch
    resistance is not positive.
    """
    _plain_only(model, "to_pybamm")
    pybamm = _import_pybamm("to_pybamm")
    q = _check_number("capacity_ah", capacity_ah, lambda x: x > 0, "a positive capacity in Ah")
    z0 = _check_number("initial_soc", initial_soc, lambda x: 0.0 <= x <= 1.0, "a fraction in [0, 1]")
    eta = _check_number("coulombic_efficiency", coulombic_efficiency, lambda x: 0.0 < x <= 1.0,
                        "a number in (0, 1]")
    t_amb = _check_number("ambient_temperature_c", ambient_temperature_c, lambda x: -100.0 < x < 200.0,
                          "a temperature in degC")
    try:
        v_lo, v_hi = (float(v) for v in voltage_cutoffs_v)
    except (TypeError, ValueError):
        v_lo = v_hi = float("nan")
    if not v_lo < v_hi:
        raise LpvjaxError(
            f"to_pybamm: voltage_cutoffs_v = {voltage_cutoffs_v!r} is invalid; give (lower, upper) in V "
            "with lower < upper."
        )
    if not extrapolate:
        lo, hi = model.temperature_range
        if np.asarray(model.temperatures_c).size > 1 and not lo - 1e-9 <= t_amb <= hi + 1e-9:
            raise LpvjaxError(
                f"to_pybamm: ambient_temperature_c = {t_amb:g} degC is outside the model's temperature range "
                f"[{lo:g}, {hi:g}] degC. Fit a model that covers it, or pass extrapolate=True (Arrhenius/linear "
                "extension of the end segments)."
            )
        if np.asarray(ocv.temperature_c).size > 1:
            lo, hi = ocv.temperature_range
            if not lo <= t_amb <= hi:
                raise LpvjaxError(
                    f"to_pybamm: ambient_temperature_c = {t_amb:g} degC is outside the OCV table's temperatures "
                    f"[{lo:g}, {hi:g}] degC. Add OCV data at that temperature, or pass extrapolate=True."
                )
        lo, hi = ocv.soc_range
        if not lo <= z0 <= hi:
            raise LpvjaxError(
                f"to_pybamm: initial_soc = {z0:g} is outside the OCV table's SoC range [{lo:g}, {hi:g}]; "
                "extend the table or pass extrapolate=True."
            )
        lo, hi = model.soc_range
        if not lo - SOC_MARGIN <= z0 <= hi + SOC_MARGIN:
            raise LpvjaxError(
                f"to_pybamm: initial_soc = {z0:g} is outside the SoC range the model was identified on "
                f"[{lo:.3f}, {hi:.3f}] (+- {SOC_MARGIN:g}); pass extrapolate=True to use the spline extension."
            )
    n = model.order
    x0 = np.zeros(n) if initial_branch_voltages_v is None else np.asarray(initial_branch_voltages_v, np.float64)
    if x0.shape != (n,) or not np.all(np.isfinite(x0)):
        raise LpvjaxError(
            f"to_pybamm: initial_branch_voltages_v has shape {x0.shape} (or non-finite values); give {n} "
            "finite branch voltages in V (positive on discharge), one per RC branch."
        )
    ex = _Exporter(model)

    soc_grid = np.asarray(ocv.soc, np.float64)
    ocv_row = np.asarray(ocv(soc_grid, np.full_like(soc_grid, t_amb), extrapolate=True), np.float64)

    def open_circuit_voltage(z):
        return pybamm.Interpolant(soc_grid, ocv_row, z, name="lpvjax OCV", interpolator="linear")

    def r0(temperature, current, z):
        return ex.resistance(pybamm, 0, temperature, current, z)

    def branch(k: int):
        def r(temperature, current, z):
            return ex.resistance(pybamm, k, temperature, current, z)

        def c(temperature, current, z):
            return ex.tau(pybamm, k, temperature) / ex.resistance(pybamm, k, temperature, current, z)

        return r, c

    values = {
        "Cell capacity [A.h]": q,
        "Nominal cell capacity [A.h]": q,
        "Initial SoC": z0,
        ETA_PARAMETER: eta,
        "Current function [A]": current_a,
        "Open-circuit voltage [V]": open_circuit_voltage,
        "Entropic change [V/K]": 0.0,
        "R0 [Ohm]": r0,
        "Upper voltage cut-off [V]": v_hi,
        "Lower voltage cut-off [V]": v_lo,
        "Ambient temperature [K]": t_amb + _KELVIN,
        "Initial temperature [K]": t_amb + _KELVIN,
        "Cell thermal mass [J/K]": ISOTHERMAL_MASS,
        "Cell-jig heat transfer coefficient [W/K]": 10.0,
        "Jig thermal mass [J/K]": 500.0,
        "Jig-air heat transfer coefficient [W/K]": 10.0,
        "Element-0 initial overpotential [V]": 0.0,
    }
    for k in range(1, n + 1):
        r, c = branch(k)
        values[f"R{k} [Ohm]"] = r
        values[f"C{k} [F]"] = c
        values[f"Element-{k} initial overpotential [V]"] = -float(x0[k - 1])
    return pybamm.ParameterValues(values)


# --------------------------------------------------------------------------
# running a test


def _uniform_period(time_s: np.ndarray, what: str) -> float:
    dt = np.diff(np.asarray(time_s, np.float64))
    if dt.size == 0:
        raise LpvjaxError(f"{what}: needs at least 2 samples.")
    period = float(np.median(dt))
    if np.any(np.abs(dt - period) > 1e-6 * period):
        k = int(np.argmax(np.abs(dt - period))) + 1
        raise LpvjaxError(
            f"{what}: sample {k} is {dt[k - 1]:g} s after the previous one, unlike the period {period:g} s; "
            "the PyBaMM current needs uniform sampling. Resample the test first (lpvjax.resample)."
        )
    return period


def pybamm_current(time_s: ArrayLike, current_a: ArrayLike):
    """PyBaMM ``"Current function [A]"`` (a function of time) holding each sample's current.

    Sample ``k``'s current ``current_a[k]`` (A, positive on discharge) holds
    over ``[t_k, t_k+1)`` (zero-order hold, lpvjax's convention), with PyBaMM
    time 0 at ``time_s[0]``; after the last sample its current holds.  The
    samples must be uniform (period ``dt``): the hold is written with
    ``t mod dt``, which PyBaMM's IDAKLU solver treats as a discontinuity at
    every sample boundary and restarts there, so the steps are integrated
    exactly.  Raises :class:`~lpvjax.errors.LpvjaxError` for non-uniform
    samples or if PyBaMM is missing.
    """
    pybamm = _import_pybamm("pybamm_current")
    t = np.asarray(time_s, np.float64)
    i = np.asarray(current_a, np.float64)
    if i.shape != t.shape or t.ndim != 1:
        raise LpvjaxError(
            f"pybamm_current: current_a has shape {i.shape}, time_s {t.shape}; give one current per time stamp."
        )
    dt = _uniform_period(t, "pybamm_current")
    # the last current holds on (two more samples: solvers may step past the end)
    i = np.concatenate([i, i[-1:], i[-1:]])
    k = np.arange(i.size, dtype=np.float64) * dt
    # flat on [k dt + dt/4, k dt + 3 dt/4]; evaluated at the middle of the current sample
    x = np.stack([k + 0.25 * dt, k + 0.75 * dt], axis=1).ravel()
    y = np.repeat(i, 2)

    def current(time):
        start = time - pybamm.Modulo(time, dt)
        return pybamm.Interpolant(x, y, start + 0.5 * dt, name="lpvjax current", interpolator="linear")

    return current


def simulate_pybamm(
    model: LPVModel,
    test: Test,
    ocv: OCVTable,
    *,
    x0: ArrayLike | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    extrapolate: bool = False,
):
    """Simulate ``model`` on ``test`` with PyBaMM (the exported Thevenin model); like :func:`lpvjax.simulate`.

    Exports the model with :func:`to_pybamm` at the test's soak temperature,
    capacity, initial SoC and coulombic efficiency, drives it with the test's
    current (:func:`pybamm_current`; uniform sampling needed) and solves with
    ``pybamm.IDAKLUSolver(rtol, atol)``.  Returns a
    :class:`~lpvjax.simulate.Simulation`: voltage (V) at each sample time
    just after the sample's current starts (as lpvjax reports it), over-
    voltage ``V - OCV``, branch voltages (V, positive on discharge), SoC and
    cell temperature (degC).  The test is checked as :func:`lpvjax.simulate`
    does (temperature, SoC and OCV range) unless ``extrapolate``.
    """
    import jax.numpy as jnp

    from .simulate import Simulation

    pybamm = _import_pybamm("simulate_pybamm")
    z = soc(test)
    check_temperatures(model, [test.temperature_c], extrapolate=extrapolate, what=test.source)
    check_coverage(ocv, z, np.full_like(z, test.temperature_c), extrapolate=extrapolate, source=test.source)
    check_soc(model, z, extrapolate=extrapolate, what=test.source)
    dt = _uniform_period(test.time_s, test.source)
    params = to_pybamm(
        model, ocv, capacity_ah=test.capacity_ah, initial_soc=test.initial_soc,
        ambient_temperature_c=test.temperature_c, coulombic_efficiency=test.coulombic_efficiency,
        initial_branch_voltages_v=x0, current_a=pybamm_current(test.time_s, test.current_a),
        extrapolate=True,  # checked above on the whole test
    )
    n = test.n_samples
    t_rel = np.asarray(test.time_s, np.float64) - float(test.time_s[0])
    t_end = float(n * dt)
    # read each sample just after its start (right limit: the sample's own current)
    t_read = t_rel + 1e-7 * dt
    sim = pybamm.Simulation(pybamm_model(model), parameter_values=params,
                            solver=pybamm.IDAKLUSolver(rtol=rtol, atol=atol))
    sol = sim.solve(t_eval=[0.0, t_end], t_interp=np.concatenate([t_read, [t_end]]))
    if sol.t[-1] < t_end * (1 - 1e-12):
        raise LpvjaxError(
            f"{test.source}: the PyBaMM simulation stopped at t = {sol.t[-1]:g} s of {t_end:g} s "
            f"({sol.termination}); check the voltage cut-offs and that SoC stays in [0, 1]."
        )

    def read(name):
        return np.asarray(sol[name](t_read), np.float64)

    v = read("Voltage [V]")
    states = np.stack([-read(f"Element-{k} overpotential [V]") for k in range(1, model.order + 1)], axis=1)
    return Simulation(
        test.time_s, jnp.asarray(v), jnp.asarray(v - read("Open-circuit voltage [V]")), jnp.asarray(states),
        read("SoC"), read("Cell temperature [degC]"),
    )
