"""Figures in the layout of Hu & Yurkovich (2011): one function per figure.

Every function returns a :class:`matplotlib.figure.Figure` built directly
(no ``pyplot``, so no global state and no GUI backend is touched) with
``layout="constrained"``; :func:`save_all` writes a set of them as PNG files.

- :func:`singular_values`: normalised singular values per temperature and the order (Fig. 6)
- :func:`voltage_fit`: measured vs simulated voltage and the error in mV (Figs. 7-8)
- :func:`r0_vs_soc`: R0 (mOhm) vs SoC, charge and discharge (Figs. 9-10)
- :func:`r0_surface`: R0 (mOhm) over SoC x temperature, one direction (Figs. 12-13)
- :func:`time_constants`: tau_k (s) vs temperature, grid and interpolation (Figs. 14-15)
- :func:`rms_table_figure`: RMS error (mV) per test, subspace vs refined (Table 1)

Conventions follow the package: direction 0 = charge, 1 = discharge; SoC is
drawn in percent; the voltage error is ``simulated - measured``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import LogFormatter

from .errors import LpvjaxError
from .isothermal import DIRECTIONS, EquivalentCircuit, IsothermalModel, IsothermalResult, equivalent_circuit
from .model import LPVModel, check_temperatures, from_isothermal

__all__ = [
    "singular_values",
    "voltage_fit",
    "r0_vs_soc",
    "r0_surface",
    "time_constants",
    "rms_table_figure",
    "save_all",
]

#: Colours of the two current directions (charge, discharge).
DIRECTION_COLORS = ("tab:blue", "tab:red")
#: Default resolution of :func:`save_all` (dots per inch).
DEFAULT_DPI = 120

_DEG = "\N{DEGREE SIGN}C"
#: A right-pointing triangle whose base (not centre) sits on the data point.
_BASE_TRIANGLE = [(0.0, -1.0), (1.6, 0.0), (0.0, 1.0), (0.0, -1.0)]


# --------------------------------------------------------------------------
# helpers


def _figure(width: float = 6.4, height: float = 4.4) -> Figure:
    return Figure(figsize=(width, height), layout="constrained")


def _lpv_model(model, what: str) -> LPVModel:
    """An :class:`LPVModel` from the model itself, an isothermal model or a result holding one."""
    if isinstance(model, IsothermalResult):
        model = model.model
    if isinstance(model, IsothermalModel):
        equivalent_circuit(model, np.array([0.5]))  # raises, saying why, if there is no RC reading
        return from_isothermal([model])
    if not isinstance(model, LPVModel) and isinstance(getattr(model, "model", None), LPVModel):
        model = model.model  # CampaignFit, RefineResult
    if not isinstance(model, LPVModel):
        raise LpvjaxError(
            f"{what}: expected an LPVModel (or an IsothermalModel / fit result holding one), got "
            f"{type(model).__name__}."
        )
    if model.order < 1:
        raise LpvjaxError(f"{what}: the model has no RC branch (order 0), so there is nothing to plot.")
    return model


def _direction_index(direction) -> int:
    if isinstance(direction, str):
        if direction not in DIRECTIONS:
            raise LpvjaxError(f"direction {direction!r} is unknown; use 'charge' (0) or 'discharge' (1).")
        return DIRECTIONS.index(direction)
    if isinstance(direction, (bool, np.bool_)) or direction not in (0, 1):
        raise LpvjaxError(f"direction {direction!r} is unknown; use 'charge' (0) or 'discharge' (1).")
    return int(direction)


def _soc_grid(soc) -> np.ndarray:
    z = np.linspace(0.0, 1.0, 101) if soc is None else np.asarray(soc, np.float64).ravel()
    if z.size < 2 or not np.all(np.isfinite(z)) or np.any(np.diff(z) <= 0):
        raise LpvjaxError("soc: give at least two finite, strictly increasing SoC values (fractions 0..1).")
    return z


@eqx.filter_jit
def _r0_eval(model: LPVModel, z, temperature_c, extrapolate: bool = False):
    """R0 (ohm) of both directions at ``z`` x ``temperature_c`` (broadcast), shape (2, ...).

    Jitted: evaluating the temperature interpolation op by op costs seconds of dispatch.
    """
    return jnp.stack([model.resistances(z, temperature_c, d, extrapolate=extrapolate)[0] for d in (0, 1)])


@eqx.filter_jit
def _tau_eval(model: LPVModel, temperature_c):
    """Time constants (s) at ``temperature_c`` (inside the grid), shape (..., n)."""
    return jnp.exp(model.at_temperature(temperature_c, extrapolate=True)[0])


def _fmt_temp(t: float) -> str:
    return f"{float(t):g} {_DEG}"


def _short_name(source: str) -> str:
    return str(source).replace("\\", "/").rsplit("/", 1)[-1]


# --------------------------------------------------------------------------
# Fig. 6: singular values


def _sv_entries(results_or_models) -> tuple[list[tuple[float | None, np.ndarray, int]], int | None]:
    """``[(temperature or None, singular values, order)], common order or None``."""
    common = None
    items = results_or_models
    if hasattr(items, "isothermal") and hasattr(items, "order_votes"):  # CampaignFit
        common = int(items.order)
        items = items.isothermal
    if isinstance(items, (IsothermalResult, IsothermalModel)) or hasattr(items, "singular_values"):
        items = [items]
    entries = []
    for it in items:
        if isinstance(it, IsothermalResult):
            it = it.model
        if isinstance(it, IsothermalModel):
            entries.append((float(it.temperature_c), np.asarray(it.singular_values, np.float64), it.order))
        elif hasattr(it, "singular_values") and hasattr(it, "order"):  # SubspaceResult
            entries.append((None, np.asarray(it.singular_values, np.float64), int(it.order)))
        else:
            raise LpvjaxError(
                f"singular_values: cannot read singular values from {type(it).__name__}; pass a CampaignFit, "
                "IsothermalResults or IsothermalModels."
            )
    if not entries:
        raise LpvjaxError("singular_values: nothing to plot; pass at least one isothermal result or model.")
    orders = {o for _, _, o in entries}
    if common is None and len(orders) == 1:
        common = orders.pop()
    return sorted(entries, key=lambda e: (e[0] is None, e[0] or 0.0)), common


def singular_values(results_or_models, max_shown: int = 15) -> Figure:
    """Singular values normalised to the first, log scale, one line per temperature (Fig. 6).

    ``results_or_models`` is a :class:`~lpvjax.pipeline.CampaignFit`, or a
    sequence of (or one) :class:`IsothermalResult`, :class:`IsothermalModel`
    or :class:`~lpvjax.subspace.SubspaceResult`.  Each temperature's order
    is a large marker on its n-th singular value; the common order (the
    campaign's, or the one all models share) is a dashed vertical line.
    """
    if int(max_shown) < 1:
        raise LpvjaxError(f"max_shown = {max_shown!r} must be at least 1.")
    entries, common = _sv_entries(results_or_models)
    fig = _figure()
    ax = fig.add_subplot()
    cmap = matplotlib.colormaps["coolwarm"]
    temps = [t for t, _, _ in entries if t is not None]
    tlo, thi = (min(temps), max(temps)) if temps else (0.0, 1.0)
    for j, (temp, sv, order) in enumerate(entries):
        sv = sv[: int(max_shown)]
        if sv.size == 0 or not sv[0] > 0:
            raise LpvjaxError(
                f"singular_values: the singular values at {_fmt_temp(temp) if temp is not None else 'entry ' + str(j)} "
                "are empty or start at zero; nothing to normalise."
            )
        y = sv / sv[0]
        y = np.where(y > 0, y, np.nan)  # zeros cannot be drawn on a log axis
        n = np.arange(1, sv.size + 1)
        if temp is not None and thi > tlo:
            color = cmap(0.05 + 0.9 * (temp - tlo) / (thi - tlo))
        else:
            color = f"C{j % 10}"
        label = _fmt_temp(temp) if temp is not None else f"model {j + 1}"
        ax.plot(n, y, "o-", color=color, ms=4, lw=1.2, label=f"{label} (order {order})")
        if 1 <= order <= sv.size:
            ax.plot([order], [y[order - 1]], "o", ms=10, mfc="none", mec=color, mew=2.0)
    if common is not None:
        ax.axvline(common + 0.5, color="0.3", ls="--", lw=1.0, label=f"chosen order n = {common}")
    ax.set_yscale("log")
    ax.set_xlabel("singular value index n (-)")
    ax.set_ylabel(r"normalised singular value $\sigma_n / \sigma_1$ (-)")
    ax.set_xlim(0.5, min(int(max_shown), max(e[1].size for e in entries)) + 0.5)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(True, which="major", alpha=0.3)
    handles, _ = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], ls="none", marker="o", ms=10, mfc="none", mec="0.2", mew=2.0,
                          label="order chosen at that temperature"))
    ax.legend(handles=handles, fontsize="small")
    ax.set_title("Singular values of the subspace projection")
    return fig


# --------------------------------------------------------------------------
# Figs. 7-8: voltage fit


def voltage_fit(model, test, ocv, *, x0=None, extrapolate: bool = False, title: str | None = None) -> Figure:
    """Measured vs simulated terminal voltage over time (h), and the error (mV) below (Figs. 7-8).

    ``model`` is an :class:`LPVModel` (or an :class:`IsothermalModel`, run as
    a one-temperature LPV model); ``test`` a :class:`~lpvjax.data.Test`;
    ``ocv`` the campaign's OCV table.  The simulation starts from ``x0``
    (default zero, as :func:`lpvjax.validate_campaign`).  The RMS error is in
    the legend and the title.  A temperature outside the model's grid is an
    error unless ``extrapolate``.
    """
    from .simulate import simulate

    iso = model.model if isinstance(model, IsothermalResult) else model
    if isinstance(iso, IsothermalModel) and not extrapolate and abs(iso.temperature_c - test.temperature_c) > 1e-9:
        raise LpvjaxError(
            f"voltage_fit: {test.source} is at {test.temperature_c:g} degC but the isothermal model was "
            f"identified at {iso.temperature_c:g} degC; pass the LPVModel, or extrapolate=True."
        )
    lpv = _lpv_model(model, "voltage_fit")
    sim = simulate(lpv, test, ocv, x0=x0, extrapolate=extrapolate)
    t_h = (np.asarray(test.time_s) - float(test.time_s[0])) / 3600.0
    v_sim = np.asarray(sim.voltage_v)
    v_meas = np.asarray(test.voltage_v)
    err_mv = 1e3 * (v_sim - v_meas)
    rms = float(np.sqrt(np.mean(err_mv**2)))
    fig = _figure(7.0, 5.2)
    ax_v, ax_e = fig.subplots(2, 1, sharex=True, height_ratios=(2.0, 1.0))
    ax_v.plot(t_h, v_meas, color="k", lw=1.8, label="measured")
    ax_v.plot(t_h, v_sim, color="tab:orange", lw=0.9, label=f"simulated (RMS error {rms:.2f} mV)")
    ax_v.set_ylabel("terminal voltage (V)")
    # above the panel, in one row: the voltage trace fills the axes
    ax_v.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncols=2, fontsize="small", frameon=False,
                borderaxespad=0.2)
    ax_v.grid(True, alpha=0.3)
    ax_e.plot(t_h, err_mv, color="tab:purple", lw=0.6)
    ax_e.axhline(0.0, color="0.3", lw=0.8)
    ax_e.set_xlabel("time (h)")
    ax_e.set_ylabel("sim. - meas. (mV)")
    ax_e.grid(True, alpha=0.3)
    name = _short_name(test.source)
    fig.suptitle(title or f"{name} at {_fmt_temp(test.temperature_c)}: voltage RMS error {rms:.2f} mV")
    return fig


# --------------------------------------------------------------------------
# Figs. 9-10: R0 vs SoC


def _r0_curves(model_or_circuit, temperature_c, soc, extrapolate) -> tuple[np.ndarray, np.ndarray, float | None]:
    """SoC grid, R0 (ohm) of shape (2, n_z) and the temperature (or None)."""
    obj = model_or_circuit
    if isinstance(obj, IsothermalResult):
        obj = obj.model
    if isinstance(obj, EquivalentCircuit):
        if soc is not None:
            raise LpvjaxError("r0_vs_soc: an EquivalentCircuit carries its own SoC grid; do not pass soc.")
        return np.asarray(obj.soc, np.float64), np.asarray(obj.r0_ohm, np.float64), temperature_c
    z = _soc_grid(soc)
    if isinstance(obj, IsothermalModel):
        if temperature_c is not None and abs(float(temperature_c) - float(obj.temperature_c)) > 1e-9:
            raise LpvjaxError(
                f"r0_vs_soc: the isothermal model was identified at {obj.temperature_c:g} degC, not at "
                f"{float(temperature_c):g} degC; pass the LPVModel to interpolate over temperature."
            )
        ec = equivalent_circuit(obj, z)  # raises if there is no RC reading
        return z, np.asarray(ec.r0_ohm, np.float64), float(obj.temperature_c)
    lpv = _lpv_model(obj, "r0_vs_soc")
    if temperature_c is None:
        lo, hi = lpv.temperature_range
        raise LpvjaxError(
            f"r0_vs_soc: an LPVModel needs a temperature (degC); its grid covers [{lo:g}, {hi:g}] degC."
        )
    temp = float(temperature_c)
    check_temperatures(lpv, [temp], extrapolate=extrapolate, what="r0_vs_soc")
    r0 = np.asarray(_r0_eval(lpv, jnp.asarray(z), jnp.asarray(temp), extrapolate))
    return z, r0, temp


def r0_vs_soc(model_or_circuit, temperature_c: float | None = None, *, soc=None, extrapolate: bool = False) -> Figure:
    """Series resistance R0 (mOhm) vs SoC (%) for charge and discharge (Figs. 9-10).

    ``model_or_circuit`` is an :class:`LPVModel` (then ``temperature_c`` is
    required and must lie on its grid unless ``extrapolate``), an
    :class:`IsothermalModel` / :class:`IsothermalResult` (its own
    temperature) or an :class:`EquivalentCircuit`.  ``soc`` is the SoC grid
    (fractions, default 0..1 in 1 % steps).  The curves' data are exactly
    ``1e3 * R0`` at ``100 * soc``.
    """
    z, r0, temp = _r0_curves(model_or_circuit, temperature_c, soc, extrapolate)
    fig = _figure()
    ax = fig.add_subplot()
    for d, name in enumerate(DIRECTIONS):
        ax.plot(100.0 * z, 1e3 * r0[d], color=DIRECTION_COLORS[d], lw=1.6, label=name)
    knots = getattr(model_or_circuit, "knots", None)
    if knots is None and isinstance(model_or_circuit, IsothermalResult):
        knots = model_or_circuit.model.knots
    if knots is not None:
        for j, k in enumerate(np.asarray(knots)):
            ax.axvline(100.0 * float(k), color="0.75", lw=0.7, ls=":", zorder=0,
                       label="SoC spline knots" if j == 0 else None)
    ax.set_xlabel("SoC (%)")
    ax.set_ylabel(r"series resistance $R_0$ (mOhm)")
    ax.set_xlim(100.0 * z[0], 100.0 * z[-1])
    ax.margins(y=0.05)
    ax.grid(True, alpha=0.3)
    fig.legend(loc="outside lower center", ncols=3, fontsize="small")  # the curves may reach any corner
    ax.set_title(r"$R_0$ vs SoC" + (f" at {_fmt_temp(temp)}" if temp is not None else ""))
    return fig


# --------------------------------------------------------------------------
# Figs. 12-13: R0 over SoC x temperature


def r0_surface(model, direction, *, soc=None, temperatures_c=None, levels: int = 14) -> Figure:
    """R0 (mOhm) over SoC (%) x temperature as a filled contour, one direction (Figs. 12-13).

    ``direction`` is 0 / ``"charge"`` or 1 / ``"discharge"``.  The default
    grids are SoC 0..1 in 2 % steps and 61 temperatures across the model's
    grid, which is marked by dashed lines (the identified temperatures).
    The figure has two axes: the contour and its colour bar.
    """
    lpv = _lpv_model(model, "r0_surface")
    d = _direction_index(direction)
    tg = np.asarray(lpv.temperatures_c, np.float64)
    if tg.size < 2:
        raise LpvjaxError(
            f"r0_surface: the model has one temperature ({tg[0]:g} degC); a surface over temperature needs "
            "at least two. Use r0_vs_soc for a single temperature."
        )
    z = _soc_grid(np.linspace(0.0, 1.0, 51) if soc is None else soc)
    if temperatures_c is None:
        temps = np.union1d(np.linspace(tg[0], tg[-1], 61), tg)
    else:
        temps = np.asarray(temperatures_c, np.float64).ravel()
        if temps.size < 2 or np.any(np.diff(temps) <= 0):
            raise LpvjaxError("r0_surface: temperatures_c must hold at least two strictly increasing values.")
        check_temperatures(lpv, [float(temps.min()), float(temps.max())], extrapolate=False, what="r0_surface")
    r0_mohm = 1e3 * np.asarray(_r0_eval(lpv, jnp.asarray(z[None, :]), jnp.asarray(temps[:, None])))[d]  # (n_T, n_z)
    fig = _figure(6.6, 4.6)
    ax = fig.add_subplot()
    cs = ax.contourf(100.0 * z, temps, r0_mohm, levels=int(levels), cmap="viridis")
    ax.contour(cs, colors="k", linewidths=0.3, alpha=0.5)
    for t in tg[1:-1]:  # the end temperatures lie on the frame
        ax.axhline(t, color="w", lw=0.9, ls="--", alpha=0.9)
    # filled triangles with their base on the left spine (not centred on it), clear of the tick labels
    ax.plot(np.full(tg.size, 100.0 * z[0]), tg, ls="none", marker=_BASE_TRIANGLE, ms=16, mfc="w", mec="k",
            clip_on=False, zorder=5, label="identified temperatures")
    cbar = fig.colorbar(cs, ax=ax)
    cbar.set_label(r"series resistance $R_0$ (mOhm)")
    ax.set_xlabel("SoC (%)")
    ax.set_ylabel(f"temperature ({_DEG})")
    fig.legend(loc="outside lower center", fontsize="small")
    ax.set_title(rf"$R_0$ over SoC and temperature, {DIRECTIONS[d]}")
    return fig


# --------------------------------------------------------------------------
# Figs. 14-15: time constants vs temperature


def time_constants(model, *, n_points: int = 101) -> Figure:
    """Branch time constants tau_k (s, log scale) vs temperature (Figs. 14-15).

    Markers are the model's temperature grid (``exp(log_tau)``), lines its
    own interpolation between the grid points (Arrhenius or linear, as the
    model says) on ``n_points`` temperatures.
    """
    lpv = _lpv_model(model, "time_constants")
    tg = np.asarray(lpv.temperatures_c, np.float64)
    tau_grid = np.exp(np.asarray(lpv.log_tau, np.float64))  # (n_T, n)
    fig = _figure()
    ax = fig.add_subplot()
    if tg.size > 1:
        temps = np.union1d(np.linspace(tg[0], tg[-1], int(n_points)), tg)
        tau_line = np.asarray(_tau_eval(lpv, jnp.asarray(temps)), np.float64)
    for k in range(lpv.order):
        color = f"C{k % 10}"
        ax.plot(tg, tau_grid[:, k], "o", color=color, ms=7, label=rf"$\tau_{{{k + 1}}}$ identified")
        if tg.size > 1:
            ax.plot(temps, tau_line[:, k], "-", color=color, lw=1.3, label=rf"$\tau_{{{k + 1}}}$ interpolated")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(LogFormatter())  # plain numbers (20, 50, 100), not 2 x 10^1
    ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False))
    ax.set_xlabel(f"temperature ({_DEG})")
    ax.set_ylabel(r"time constant $\tau_k$ (s)")
    if tg.size == 1:
        ax.set_xlim(tg[0] - 5.0, tg[0] + 5.0)
    ax.grid(True, which="both", alpha=0.3)
    # below the axes: the curves of a 2nd-4th order model fill the plot, a legend inside would hide them
    fig.legend(loc="outside lower center", fontsize="small", ncols=min(4, 2 * lpv.order))
    ax.set_title(f"RC time constants vs temperature ({lpv.interpolation} interpolation)")
    return fig


# --------------------------------------------------------------------------
# Table 1 as a bar chart


def _score_rows(scores, what: str) -> list[tuple[str, str, float, float]]:
    """``[(file, role, temperature_c, rms_mv)]`` from TestScores or their dicts."""
    rows = []
    for s in scores:
        d = s if isinstance(s, Mapping) else s.as_dict() if hasattr(s, "as_dict") else None
        if d is None or not {"file", "rms_mv"} <= set(d):
            raise LpvjaxError(
                f"rms_table_figure: {what} must be TestScores (lpvjax.validate_campaign) or dicts with "
                f"'file' and 'rms_mv'; got {type(s).__name__}."
            )
        rows.append((str(d["file"]), str(d.get("role", "")), float(d.get("temperature_c", np.nan)), float(d["rms_mv"])))
    if not rows:
        raise LpvjaxError(f"rms_table_figure: {what} is empty; nothing to plot.")
    names = [r[0] for r in rows]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise LpvjaxError(f"rms_table_figure: {what} name the same test more than once ({dup}).")
    return rows


def rms_table_figure(
    scores_before,
    scores_after=None,
    *,
    labels: tuple[str, str] = ("subspace", "refined"),
    title: str | None = None,
) -> Figure:
    """Bar chart of the RMS voltage error (mV) per test; subspace vs refined when both are given.

    ``scores_*`` are lists of :class:`~lpvjax.pipeline.TestScore` (from
    :func:`lpvjax.validate_campaign`) or their ``as_dict()`` / ``--json``
    dicts; ``scores_after`` must name the same tests (any order).  Bars are
    in the order of ``scores_before``; each is labelled with its value.
    """
    before = _score_rows(scores_before, "scores_before")
    after = None
    if scores_after is not None:
        rows = _score_rows(scores_after, "scores_after")
        by_name = {r[0]: r for r in rows}
        missing = [r[0] for r in before if r[0] not in by_name]
        extra = sorted(set(by_name) - {r[0] for r in before})
        if missing or extra:
            raise LpvjaxError(
                "rms_table_figure: scores_before and scores_after must score the same tests; "
                f"missing after: {missing}, only after: {extra}."
            )
        after = [by_name[r[0]] for r in before]
    n = len(before)
    fig = _figure(min(12.0, max(5.5, 1.5 + 0.5 * n * (2 if after else 1))), 4.6)
    ax = fig.add_subplot()
    x = np.arange(n)
    width = 0.38 if after else 0.6
    groups = [(labels[0], before, "tab:blue")] + ([(labels[1], after, "tab:green")] if after else [])
    for j, (label, rows, color) in enumerate(groups):
        offset = (j - (len(groups) - 1) / 2) * width
        bars = ax.bar(x + offset, [r[3] for r in rows], width, color=color, label=label)
        ax.bar_label(bars, fmt="%.2f", fontsize="x-small", padding=2)
    rotate = n > 5
    ticks = [f"{r[0]} ({r[1]})" if r[1] else r[0] for r in before]
    if not rotate:
        ticks = [t.replace(" (", "\n(") for t in ticks]
    ax.set_xticks(x, ticks, fontsize="small", rotation=30 if rotate else 0, ha="right" if rotate else "center",
                  rotation_mode="anchor")
    ax.set_ylabel("RMS voltage error (mV)")
    ax.set_xlabel("test")
    ax.margins(x=0.02, y=0.12)
    ax.grid(True, axis="y", alpha=0.3)
    if after:  # outside the axes, so that it never hides a bar or its value
        fig.legend(loc="outside lower center", ncols=2, fontsize="small")
    ax.set_title(title or ("RMS voltage error per test" + (f": {labels[0]} vs {labels[1]}" if after else "")))
    return fig


# --------------------------------------------------------------------------
# saving

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def save_all(figures: Mapping[str, Figure], folder: str | os.PathLike, *, dpi: int = DEFAULT_DPI) -> list[Path]:
    """Write each figure as ``<folder>/<name>.png`` (``dpi``, default 120); returns the paths.

    The folder is created if needed.  Names must be plain file names
    (letters, digits, ``_ . -``; a trailing ``.png`` is not repeated).
    """
    if not isinstance(figures, Mapping):
        raise LpvjaxError("save_all: figures must be a dict {name: Figure}.")
    for name, fig in figures.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise LpvjaxError(f"save_all: figure name {name!r} is not a plain file name (letters, digits, _ . -).")
        if not isinstance(fig, Figure):
            raise LpvjaxError(f"save_all: {name!r} is a {type(fig).__name__}, not a matplotlib Figure.")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in figures.items():
        path = out / (name if name.lower().endswith(".png") else f"{name}.png")
        fig.savefig(path, dpi=dpi, format="png")
        paths.append(path)
    return paths
