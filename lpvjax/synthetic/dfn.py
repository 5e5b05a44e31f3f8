"""Physics-based test campaigns from PyBaMM (the optional ``pybamm`` extra).

The model class lpvjax fits is *not* the truth here, as with a real cell: a
PyBaMM electrochemical model (DFN by default) is driven through the same
protocols a lab runs, sampled as a cycler samples it, and written as a
campaign folder (``DATA_FORMAT.md``).

- **Protocols** (:data:`PROTOCOLS`): ``"step"`` (the paper's asymmetric
  step profile, 90 -> 10 % SoC, role ``fit``), ``"pulse"`` (2-3 C pulses,
  90 -> 50 %, role ``validate``), ``"hppc"`` (HPPC pulse pairs every 10 %
  SoC) and ``"drive"`` (a drive-cycle current from a synthetic speed trace).
- **Cycler behaviour**: a test stops at the lower voltage cut-off, as a
  cycler does, and its dataset entry says so (``"end"``: reason, time,
  voltage); a charge step that meets the upper cut-off ends there and the
  cell rests for the rest of that step (``"upper_limit"`` counts them).
- **OCV as a lab measures it**: a C/50 discharge from the top cut-off to the
  bottom one and a C/50 charge back, at ``ocv_temperatures`` only (25 degC
  by default); the table is their average against coulomb-counted SoC and
  the campaign capacity is the C/50 discharge capacity.
- **Noise**: Gaussian, on the recorded voltage (V) and current (A); the cell
  sees the true current.
- **Variants**: ``"hysteresis"`` (PyBaMM's one-state hysteresis OCP on the
  positive electrode), ``"entropic"`` (an entropic dU/dT on the positive
  electrode, so the OCV depends on temperature, while the OCV table is
  measured at 25 degC only).

PyBaMM is imported only inside this module, which the core never imports;
``pip install "lpvjax[pybamm]"``.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..campaign import Campaign, save_campaign
from ..data import Test, make_test
from ..errors import PhysicsCampaignError as PhysicsCampaignError
from ..ocv import make_ocv_table
from ._profiles import drive_cycle_profile, hppc_profile, pulse_profile, step_profile

KELVIN = 273.15

#: Protocols and their default role.
PROTOCOLS = {"step": "fit", "pulse": "validate", "hppc": "validate", "drive": "validate"}

#: Cell presets: PyBaMM parameter set, a description, the C-rate cap at cold temperatures.
CELLS = {
    "Prada2013": "A123 ANR26650M1 LFP, 2.3 Ah (PyBaMM Prada2013 DFN)",
    "Chen2020": "LG M50 NMC811/graphite-SiOx, 5 Ah (PyBaMM Chen2020 DFN)",
}

VARIANTS = (None, "hysteresis", "entropic")


@dataclass(frozen=True)
class Protocol:
    """One test of a campaign: which profile, at which temperatures, in which role.

    Attributes:
        kind: a key of :data:`PROTOCOLS`.
        temperatures_c: the soak temperatures (degC) it runs at.
        role: ``fit`` or ``validate`` (default from :data:`PROTOCOLS`).
        options: keyword arguments for the profile generator (e.g. C-rates).
        cold_c_rate: at or below ``cold_below_c`` degC, C-rates are capped at this.
    """

    kind: str
    temperatures_c: tuple[float, ...]
    role: str | None = None
    options: dict = field(default_factory=dict)
    cold_c_rate: float = 1.0
    cold_below_c: float = 0.0


def paper_protocol(temperatures_c: Sequence[float] = (-5.0, 0.0, 5.0, 15.0, 25.0, 35.0, 45.0)) -> tuple[Protocol, ...]:
    """Hu & Yurkovich's protocol: step tests (fit) everywhere, 2-3 C pulses (validate) at 15-45 degC.

    Step tests: discharge steps 0.25-2 C, charge steps 0.25-1.5 C, 10-300 s
    long, 90 -> 10 % SoC, C-rates capped at 1 C at or below 0 degC.  Pulses:
    2-3 C, 1-10 s, 90 -> 50 % SoC.
    """
    temps = tuple(float(t) for t in temperatures_c)
    return (
        Protocol("step", temps, options=dict(durations_s=(10.0, 300.0), discharge_c_rates=(0.25, 2.0))),
        Protocol("pulse", tuple(t for t in temps if 15.0 <= t <= 45.0),
                 options=dict(discharge_c_rates=(2.0, 3.0), charge_c_rates=(2.0, 3.0))),
    )


def _capped(kind: str, options: dict, cap: float) -> dict:
    """Profile options with every C-rate range capped at ``cap``."""
    out = dict(options)
    keys = {"step": ("discharge_c_rates", "charge_c_rates", "transfer_c_rate"),
            "pulse": ("discharge_c_rates", "charge_c_rates", "transfer_c_rate"),
            "hppc": ("discharge_c_rate", "charge_c_rate", "transfer_c_rate"),
            "drive": ("peak_c_rate", "regen_c_rate")}[kind]
    defaults = {"step": dict(discharge_c_rates=(0.25, 2.0), charge_c_rates=(0.25, 1.5), transfer_c_rate=1.0),
                "pulse": dict(discharge_c_rates=(2.0, 5.0), charge_c_rates=(2.0, 4.0), transfer_c_rate=1.0),
                "hppc": dict(discharge_c_rate=1.0, charge_c_rate=0.75, transfer_c_rate=1.0),
                "drive": dict(peak_c_rate=3.0, regen_c_rate=1.5)}[kind]
    for k in keys:
        v = out.get(k, defaults[k])
        out[k] = tuple(min(float(x), cap) for x in v) if isinstance(v, tuple) else min(float(v), cap)
    return out


def _profile(kind: str, capacity_ah: float, seed: int, dt_s: float, options: dict):
    gen: dict[str, Callable] = {"step": step_profile, "pulse": pulse_profile, "hppc": hppc_profile,
                                "drive": drive_cycle_profile}
    return gen[kind](capacity_ah, seed=seed, dt_s=dt_s, **options)


# --------------------------------------------------------------------------
# PyBaMM


def _parameter_values(parameter_set: str, variant: str | None, hysteresis_v: float, entropic_v_per_k: float):
    import pybamm

    try:
        pv = pybamm.ParameterValues(parameter_set).copy()
    except Exception:  # noqa: BLE001 - PyBaMM raises several types for an unknown set
        raise PhysicsCampaignError(
            f"parameter_set {parameter_set!r} is not a PyBaMM parameter set; use e.g. one of {sorted(CELLS)}."
        ) from None
    options: dict = {}
    if variant == "hysteresis":
        u = pv["Positive electrode OCP [V]"]
        half = 0.5 * float(hysteresis_v)
        add_parameters(
            pv,
            {
                "Positive electrode lithiation OCP [V]": lambda sto: u(sto) - half,
                "Positive electrode delithiation OCP [V]": lambda sto: u(sto) + half,
                "Positive particle lithiation hysteresis decay rate": 10.0,
                "Positive particle delithiation hysteresis decay rate": 10.0,
                "Initial hysteresis state in positive electrode": 0.0,
            },
        )
        options["open-circuit potential"] = ("single", "one-state hysteresis")
    elif variant == "entropic":
        s = float(entropic_v_per_k)

        def dudt(sto):  # a smooth SoC-dependent entropic coefficient, sign change mid-range
            return s * (pybamm.tanh(8.0 * (sto - 0.5)))

        pv.update({"Positive electrode OCP entropic change [V.K-1]": dudt})
    elif variant is not None:
        raise PhysicsCampaignError(f"variant {variant!r} is unknown; use one of {VARIANTS}.")
    return pv, options


def add_parameters(pv, values: dict) -> None:
    """Set ``values`` in the PyBaMM ``ParameterValues`` ``pv``, adding the names it lacks.

    PyBaMM before 26.12 refuses new names unless ``update`` gets ``check_already_exists=False``;
    26.12 dropped that keyword (new names are added unless ``strict=True``).  Both are in the
    ``pybamm`` extra's range, so the keyword is passed only where ``update`` takes it."""
    import inspect

    if "check_already_exists" in inspect.signature(pv.update).parameters:
        pv.update(values, check_already_exists=False)
    else:
        pv.update(values)


class _Cell:
    """One PyBaMM simulation per temperature, driven segment by segment (zero-order hold)."""

    def __init__(self, parameter_set: str, variant: str | None, model: str, temperature_c: float,
                 hysteresis_v: float, entropic_v_per_k: float):
        import pybamm

        pv, options = _parameter_values(parameter_set, variant, hysteresis_v, entropic_v_per_k)
        pv.update({"Ambient temperature [K]": temperature_c + KELVIN,
                   "Initial temperature [K]": temperature_c + KELVIN,
                   "Current function [A]": "[input]"})
        cls = {"DFN": pybamm.lithium_ion.DFN, "SPMe": pybamm.lithium_ion.SPMe, "SPM": pybamm.lithium_ion.SPM}
        if model not in cls:
            raise PhysicsCampaignError(f"model {model!r} is unknown; use one of {sorted(cls)}.")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.model = cls[model](options)
        self.pv = pv
        self.v_min = float(pv["Lower voltage cut-off [V]"])
        self.v_max = float(pv["Upper voltage cut-off [V]"])
        self.nominal_ah = float(pv["Nominal cell capacity [A.h]"])
        self.pybamm = pybamm

    def run(self, current_a: np.ndarray, dt_s: float, initial_soc: float, *, initial_hysteresis: float | None = None):
        """Terminal voltage (V) at each sample, the current held over each sample, as a cycler runs it.

        A charge step that reaches the upper cut-off ends there and the cell
        rests for the rest of that step (a cycler's step limit); reaching the
        lower cut-off ends the test.  Returns ``(voltage_v, current_a,
        termination, limited_steps)``: the arrays as run (shorter than the
        profile when the test ended early), ``termination`` ``None`` or the
        event that ended the test, and how many charge steps the upper limit cut.
        """
        pybamm = self.pybamm
        pv = self.pv.copy()
        if initial_hysteresis is not None and "Initial hysteresis state in positive electrode" in pv.keys():
            pv.update({"Initial hysteresis state in positive electrode": float(initial_hysteresis)})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # SoC between the cell's own cut-offs; then PyBaMM's upper cut-off moves above the
            # cycler's limit, which is applied below (PyBaMM would end the whole test there and
            # refuse to start the rest that follows)
            pv.set_initial_state(float(initial_soc), options=self.model.options)
            pv.update({"Upper voltage cut-off [V]": self.v_max + 0.2})
            sim = pybamm.Simulation(self.model, parameter_values=pv, solver=pybamm.IDAKLUSolver())
            sim.build()
        cur = np.asarray(current_a, np.float64).copy()
        v = np.empty(cur.size)
        sol, a, limited = None, 0, 0

        def step(n_samples, current, start):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return sim.step(n_samples * dt_s, t_eval=np.linspace(0.0, n_samples * dt_s, n_samples + 1),
                                inputs={"Current function [A]": float(current)}, save=False,
                                starting_solution=start)

        def samples(solution, n_samples):
            seg = solution.sub_solutions[-1] if getattr(solution, "sub_solutions", None) else solution
            ts = seg.t - seg.t[0]
            k = np.arange(n_samples) * dt_s
            got = int(np.count_nonzero(k <= ts[-1] + 1e-9))
            return np.interp(k[:got], ts, np.asarray(seg["Voltage [V]"].entries)), got

        while a < cur.size:
            b = a + 1
            while b < cur.size and cur[b] == cur[a]:
                b += 1
            n = int(b - a)
            new = step(n, cur[a], sol)
            vs, got = samples(new, n)
            over = np.flatnonzero(vs >= self.v_max) if cur[a] < 0 else np.zeros(0, int)
            if over.size:  # the cycler's upper limit: the charge step ends there, the cell rests
                k = int(over[0])
                limited += 1
                cur[a + k:b] = 0.0
                if k == 0:
                    continue
                new = step(k, cur[a], sol)
                vs, got = samples(new, k)
                b = a + k
            sol = new
            v[a:a + got] = vs
            if str(sol.termination).startswith("event"):
                return v[: a + got], cur[: a + got], str(sol.termination), limited
            a = b
        return v, cur, None, limited


def _ocv_test(cell: _Cell, dt_s: float, c_rate: float = 1.0 / 50.0):
    """C/50 discharge from the top cut-off to the bottom one and a charge back: OCV vs SoC.

    Returns ``(soc_grid, ocv_v, capacity_ah)``: the average of the discharge and
    charge voltages against coulomb-counted SoC (SoC 1 at the start of the
    discharge, capacity = the discharge capacity).
    """
    pybamm = cell.pybamm
    i = c_rate * cell.nominal_ah
    hours = 1.5 / c_rate
    exp = pybamm.Experiment([
        f"Discharge at {i} A for {hours:.0f} hours or until {cell.v_min} V",
        f"Charge at {i} A for {hours:.0f} hours or until {cell.v_max} V",
    ], period=f"{max(dt_s, 60.0)} seconds")
    pv = cell.pv.copy()
    pv.update({"Current function [A]": i})
    sim = pybamm.Simulation(cell.model, parameter_values=pv, experiment=exp, solver=pybamm.IDAKLUSolver())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = sim.solve(initial_soc=1.0)
    steps = [st for cyc in sol.cycles for st in cyc.steps]
    if len(steps) < 2:
        raise PhysicsCampaignError(f"the C/50 OCV test did not complete ({sol.termination}).")
    dis, chg = steps[0], steps[1]
    qd = np.asarray(dis["Discharge capacity [A.h]"].entries)
    qd = qd - qd[0]
    cap = float(qd[-1])
    vd = np.asarray(dis["Voltage [V]"].entries)
    qc = np.asarray(chg["Discharge capacity [A.h]"].entries)
    qc = cap + (qc - qc[0])  # falls back towards 0 while charging
    vc = np.asarray(chg["Voltage [V]"].entries)
    grid = np.linspace(0.0, 1.0, 201)
    zd, zc = 1.0 - qd / cap, 1.0 - qc / cap
    od = np.interp(grid, zd[::-1], vd[::-1])
    oc = np.interp(grid, np.maximum.accumulate(zc), vc)
    return grid, 0.5 * (od + oc), cap


# --------------------------------------------------------------------------
# the campaign


def _seed(seed: int, *keys) -> int:
    return int(np.random.SeedSequence([int(seed), *[int(round(10 * k)) + 10000 for k in keys]]).generate_state(1)[0])


def make_physics_campaign(
    *,
    parameter_set: str = "Prada2013",
    protocols: Sequence[Protocol] | None = None,
    variant: str | None = None,
    model: str = "DFN",
    seed: int = 0,
    voltage_noise_v: float = 1e-3,
    current_noise_a: float = 5e-3,
    dt_s: float = 1.0,
    initial_soc: float = 0.9,
    ocv_temperatures_c: Sequence[float] = (25.0,),
    hysteresis_v: float = 0.03,
    entropic_v_per_k: float = 2e-4,
    progress: Callable[[str], None] | None = None,
) -> Campaign:
    """A campaign (in memory) from a PyBaMM model: the given protocols, a lab-measured OCV, noise.

    Args:
        parameter_set: a PyBaMM parameter set (:data:`CELLS` lists the presets).
        protocols: the tests (default :func:`paper_protocol`).
        variant: ``None``, ``"hysteresis"`` (one-state hysteresis OCP of
            full width ``hysteresis_v`` volts) or ``"entropic"`` (dU/dT of
            amplitude ``entropic_v_per_k`` V/K on the positive electrode).
        model: ``"DFN"``, ``"SPMe"`` or ``"SPM"``.
        seed: every profile and noise draw is deterministic from it.
        voltage_noise_v, current_noise_a: standard deviations of the recording noise.
        dt_s: sampling period (s).
        initial_soc: the SoC each test starts at, after rest (PyBaMM's SoC
            between its voltage limits).
        ocv_temperatures_c: where the C/50 OCV test runs; one temperature
            makes a table used at every temperature.
        progress: called with a line per simulated test.

    Tests that reach a voltage cut-off end there; their dataset entry carries
    ``"end": {"reason", "time_s", "voltage_v"}``.
    """
    protocols = tuple(paper_protocol() if protocols is None else protocols)
    for p in protocols:
        if p.kind not in PROTOCOLS:
            raise PhysicsCampaignError(f"protocol kind {p.kind!r} is unknown; use one of {sorted(PROTOCOLS)}.")
    if not (voltage_noise_v >= 0 and current_noise_a >= 0):
        raise PhysicsCampaignError("noise levels must be >= 0 (volts and amperes).")
    say = progress or (lambda msg: None)
    cells: dict[float, _Cell] = {}

    def cell(t: float) -> _Cell:
        if t not in cells:
            cells[t] = _Cell(parameter_set, variant, model, t, hysteresis_v, entropic_v_per_k)
        return cells[t]

    # OCV as a lab measures it
    rows = []
    capacity = None
    for t in ocv_temperatures_c:
        say(f"C/50 OCV test at {t:g} degC ...")
        grid, ocv, cap = _ocv_test(cell(float(t)), dt_s)
        capacity = cap if capacity is None or abs(t - 25.0) < 1e-9 else capacity
        rows.append((grid, np.full_like(grid, float(t)), ocv))
    grid = rows[0][0]
    table = make_ocv_table(grid, np.array([float(t) for t in ocv_temperatures_c]), np.stack([r[2] for r in rows]))
    tests: list[Test] = []
    for code, p in enumerate(protocols):
        role = p.role or PROTOCOLS[p.kind]
        for t in p.temperatures_c:
            opts = _capped(p.kind, p.options, p.cold_c_rate) if t <= p.cold_below_c else dict(p.options)
            ps = _seed(seed, code, t, 0)
            time_s, current = _profile(p.kind, cell(t).nominal_ah, ps, dt_s, opts)
            say(f"{p.kind} test at {t:g} degC ({time_s.size} samples) ...")
            z0 = float(opts.get("start_soc", initial_soc))
            v, current, term, limited = cell(t).run(current, dt_s, z0,
                                                    initial_hysteresis=1.0 if variant == "hysteresis" else None)
            rng = np.random.default_rng(_seed(seed, code, t, 1))
            n = current.size
            time_s = time_s[:n]
            v_rec = v + voltage_noise_v * rng.standard_normal(n)
            i_rec = current + current_noise_a * rng.standard_normal(n)
            extra = [("profile", json.dumps(p.kind))]
            if limited:
                extra.append(("upper_limit", json.dumps(
                    f"{limited} charge step(s) reached the {cell(t).v_max:g} V limit and rested for the rest of the step")))
            if term is not None:
                extra.append(("end", json.dumps({"reason": f"voltage cut-off ({term})", "time_s": float(time_s[-1]),
                                                 "voltage_v": float(v[-1])})))
            tests.append(make_test(
                time_s, i_rec, v_rec, temperature_c=float(t), initial_soc=z0, capacity_ah=capacity,
                role=role, source=f"{p.kind}_{t:g}C.csv".replace("-", "m"), extra=tuple(extra),
            ))
    import pybamm

    meta = {"generator": "lpvjax.synthetic.dfn.make_physics_campaign", "pybamm_version": pybamm.__version__,
            "parameter_set": parameter_set, "model": model, "variant": variant, "seed": int(seed),
            "voltage_noise_v": voltage_noise_v, "current_noise_a": current_noise_a, "ocv": f"C/50 discharge/charge average at {list(ocv_temperatures_c)} degC"}
    return Campaign(
        cell=CELLS.get(parameter_set, parameter_set) + (f", {variant}" if variant else ""),
        capacity_ah=float(capacity), coulombic_efficiency=1.0, ocv=table, tests=tuple(tests),
        source=f"synthetic: PyBaMM {model} ({parameter_set}), lpvjax.synthetic.dfn", license="synthetic (MIT)",
        extra=(("physics", json.dumps(meta)),),
    )


def write_physics_campaign(path: str | os.PathLike, **kwargs) -> Path:
    """:func:`make_physics_campaign` (``**kwargs`` passed on), written as a campaign folder."""
    return save_campaign(make_physics_campaign(**kwargs), path)
