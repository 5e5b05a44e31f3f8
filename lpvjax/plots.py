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
- :func:`discrepancy_report`: where the residual lives (a :class:`~lpvjax.localise.Localisation`)
- :func:`residual_comparison`: residual (mV) vs time before and after a model repair

Conventions follow the package: direction 0 = charge, 1 = discharge; SoC is
drawn in percent; the voltage error is ``simulated - measured``, except in
the discrepancy figures, which draw the residual ``measured - simulated`` of
:mod:`lpvjax.localise` (and say so on the axis).
"""

from __future__ import annotations

import math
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

from ._io import atomic_open
from .effects import ExtendedModel, split_model
from .errors import LpvjaxError
from .isothermal import (
    DIRECTIONS,
    EquivalentCircuit,
    IsothermalModel,
    IsothermalResult,
    equivalent_circuit,
)
from .model import LPVModel, check_temperatures, from_isothermal

__all__ = [
    "discrepancy_report",
    "r0_surface",
    "r0_vs_soc",
    "residual_comparison",
    "rms_table_figure",
    "save_all",
    "singular_values",
    "time_constants",
    "voltage_fit",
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


def _held(model):
    """The model a result holds (``CampaignFit``, ``RefineResult``), or ``model`` itself."""
    inner = getattr(model, "model", None)
    if not isinstance(model, (LPVModel, ExtendedModel)) and isinstance(inner, (LPVModel, ExtendedModel)):
        return inner
    return model


def _lpv_model(model, what: str) -> LPVModel:
    """An :class:`LPVModel` from the model itself, an isothermal model or a result holding one.

    An :class:`~lpvjax.effects.ExtendedModel` gives its base model: the parameter figures
    show the base model's R0, R_k and tau_k (with ``current_dependent_resistance`` R0 is
    the small-current series resistance)."""
    if isinstance(model, IsothermalResult):
        model = model.model
    if isinstance(model, IsothermalModel):
        equivalent_circuit(model, np.array([0.5]))  # raises, saying why, if there is no RC reading
        return from_isothermal([model])
    model = _held(model)
    if isinstance(model, ExtendedModel):
        model, _ = split_model(model)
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


def voltage_fit(model, test, ocv, *, x0=None, extrapolate: bool = False, title: str | None = None,
                trim_knee: bool = True) -> Figure:
    """Measured vs simulated terminal voltage over time (h), and the error (mV) below (Figs. 7-8).

    ``model`` is an :class:`LPVModel` (or an :class:`IsothermalModel`, run as
    a one-temperature LPV model); ``test`` a :class:`~lpvjax.data.Test`;
    ``ocv`` the campaign's OCV table.  The simulation starts from ``x0``
    (default zero, as :func:`lpvjax.validate_campaign`).  The RMS error is in
    the legend and the title.  A temperature outside the model's grid is an
    error unless ``extrapolate``.  With ``trim_knee`` the test's end-of-discharge knee
    (:mod:`lpvjax.trim`), which identification and scoring leave out too, is not drawn; the
    title says how much was trimmed.
    """
    from .simulate import simulate
    from .trim import knee, trim

    at = knee(test, ocv) if trim_knee else None
    test = trim(test, at)

    iso = model.model if isinstance(model, IsothermalResult) else model
    if isinstance(iso, IsothermalModel) and not extrapolate and abs(iso.temperature_c - test.temperature_c) > 1e-9:
        raise LpvjaxError(
            f"voltage_fit: {test.source} is at {test.temperature_c:g} degC but the isothermal model was "
            f"identified at {iso.temperature_c:g} degC; pass the LPVModel, or extrapolate=True."
        )
    held = _held(model)
    lpv = held if isinstance(held, ExtendedModel) else _lpv_model(model, "voltage_fit")  # effects simulated too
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
    trimmed = "" if at is None else f" (end-of-discharge knee, last {at.trimmed_s:.0f} s, not drawn)"
    fig.suptitle(title or f"{name} at {_fmt_temp(test.temperature_c)}: voltage RMS error {rms:.2f} mV{trimmed}")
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
# discrepancy localisation (lpvjax.localise)

_RESIDUAL_COLOR = "tab:purple"
_REST_COLOR = "0.6"


def _short_tick(table: str, label: str) -> str:
    """A tick label without the unit that the axis label carries."""
    if table == "soc" and label.startswith("SoC "):
        return label[4:].removesuffix(" %")
    if table == "temperature":
        return label.removesuffix(" degC")
    if table in ("since_direction_change", "frequency"):
        return label.removesuffix(" s").removesuffix(" Hz")
    return label


_AXIS_LABELS = {
    "test": "test",
    "temperature": f"soak temperature ({_DEG})",
    "soc": "SoC band (%)",
    "current": "current direction and C-rate",
    "rest_load": "state",
    "since_direction_change": "time since the last current-direction change (s)",
    "frequency": "frequency band (Hz)",
}


def _bar_color(table: str, label: str) -> str:
    if table in ("current", "rest_load"):
        if label == "rest":
            return _REST_COLOR
        if label.startswith("discharge"):
            return DIRECTION_COLORS[1]
        if label.startswith("charge"):
            return DIRECTION_COLORS[0]
        return "tab:olive"  # "load"
    return _RESIDUAL_COLOR


def _ticks(ax, labels: list[str]) -> None:
    x = np.arange(len(labels))
    rotate = len(labels) > 7 or max(len(t) for t in labels) * len(labels) > 48
    ax.set_xticks(x, labels, fontsize="small", rotation=30 if rotate else 0, ha="right" if rotate else "center",
                  rotation_mode="anchor")


def _rms_panel(ax, loc, table: str) -> None:
    """Bars of the RMS (mV) per row of ``table``, labelled with the share of the squared error."""
    rows = loc.tables[table]
    x = np.arange(len(rows))
    heights = [r.rms_mv if r.n else 0.0 for r in rows]
    bars = ax.bar(x, heights, 0.7, color=[_bar_color(table, r.label) for r in rows])
    texts = ax.bar_label(bars, [f"{100 * r.share:.0f}%" if r.n else "no data" for r in rows], fontsize="x-small",
                         padding=2)
    for t in texts:  # the overall-RMS line passes behind the labels, not through them
        t.set_bbox({"facecolor": "w", "edgecolor": "none", "pad": 0.6, "alpha": 0.85})
    ax.axhline(loc.overall.rms_mv, color="0.2", ls="--", lw=1.0, zorder=1.5)
    _ticks(ax, [_short_tick(table, r.label) for r in rows])
    ax.set_ylabel("RMS residual (mV)")
    ax.set_xlabel(_AXIS_LABELS[table])
    top = max([loc.overall.rms_mv, *heights])
    ax.set_ylim(0.0, 1.2 * top if top > 0 else 1.0)
    ax.set_xlim(-0.6, len(rows) - 0.4)
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_title(loc.titles.get(table, table).replace("by ", "RMS by ", 1) if table != "rest_load"
                 else "RMS at rest vs under load", fontsize="medium")


def _frequency_panel(ax, loc) -> None:
    rows = loc.tables["frequency"]
    x = np.arange(len(rows))
    shares = [100 * r.share if math.isfinite(r.share) else 0.0 for r in rows]
    colors = ["tab:gray"] + [_RESIDUAL_COLOR] * (len(rows) - 1)
    bars = ax.bar(x, shares, 0.7, color=colors)
    ax.bar_label(bars, [f"{r.rms_mv:.2f} mV" if r.n and math.isfinite(r.rms_mv) else "no bins" for r in rows],
                 fontsize="x-small", padding=2)
    _ticks(ax, [_short_tick("frequency", r.label) for r in rows])
    ax.set_ylabel("share of squared error (%)")
    ax.set_xlabel(_AXIS_LABELS["frequency"])
    ax.set_ylim(0.0, 1.2 * max([*shares, 1.0]))
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_title("Residual energy by frequency (bar label: RMS of the band)", fontsize="medium")


def _cross_panel(fig, ax, loc, name: str) -> None:
    """Heat map of the RMS (mV) of a cross table ``"a x b"``: a on the y axis, b on the x axis."""
    a, b = name.split(" x ")
    ya = [r.label for r in loc.tables[a]]
    xb = [r.label for r in loc.tables[b]]
    cells = {r.label: r for r in loc.tables[name]}
    rms = np.full((len(ya), len(xb)), np.nan)
    for i, la in enumerate(ya):
        for j, lb in enumerate(xb):
            r = cells.get(f"{la} at {lb}")
            if r is not None and r.n:
                rms[i, j] = r.rms_mv
    keep = ~np.all(np.isnan(rms), axis=1)  # rows without any data anywhere (e.g. no charge > 2C at all)
    rms, ya = rms[keep], [la for la, k in zip(ya, keep) if k]
    cmap = matplotlib.colormaps["magma_r"].with_extremes(bad="0.93")
    vmax = float(np.nanmax(rms)) if np.isfinite(rms).any() else 1.0
    im = ax.imshow(np.ma.masked_invalid(rms), cmap=cmap, vmin=0.0, vmax=vmax, aspect="auto", interpolation="nearest")
    for i in range(rms.shape[0]):
        for j in range(rms.shape[1]):
            if np.isfinite(rms[i, j]):
                dark = rms[i, j] > 0.55 * vmax
                ax.text(j, i, f"{rms[i, j]:.1f}", ha="center", va="center", fontsize="x-small",
                        color="w" if dark else "k")
    ax.set_xticks(np.arange(len(xb)), [_short_tick(b, t) for t in xb], fontsize="small")
    ax.set_yticks(np.arange(len(ya)), [_short_tick(a, t) for t in ya], fontsize="small")
    ax.set_xlabel(_AXIS_LABELS[b])
    ax.set_ylabel(_AXIS_LABELS[a])
    cbar = fig.colorbar(im, ax=ax, pad=0.01)
    cbar.set_label("RMS residual (mV)")
    ax.set_title(f"RMS (mV) by {_AXIS_LABELS[a].split(' (')[0]} and {_AXIS_LABELS[b].split(' (')[0]} "
                 "(grey: no data)", fontsize="medium")


def discrepancy_report(localisation, *, title: str | None = None) -> Figure:
    """Where the residual lives: bar charts of a :class:`~lpvjax.localise.Localisation`.

    Panels: RMS residual (mV) per SoC band, per soak temperature, per
    current direction and C-rate bin (rest grey, charge blue, discharge
    red), per time-since-direction-change bin, at rest vs under load, and
    the share of the squared error (%) per frequency band (the mean/DC part
    in grey, each bar labelled with the band's RMS in mV).  RMS bars are
    labelled with their share of the total squared error, empty bins say
    "no data", and the dashed line is the overall RMS.  When the
    localisation has a cross table (default ``"current x temperature"``)
    whose two breakdowns both have more than one non-empty row, a heat map
    of its RMS (mV) is added below.  The residual is
    ``measured - simulated``.
    """
    from .localise import Localisation

    loc = localisation
    if not isinstance(loc, Localisation):
        raise LpvjaxError(
            f"discrepancy_report: expected a Localisation (from lpvjax.localise.localise), got {type(loc).__name__}."
        )
    missing = [t for t in ("soc", "temperature", "current", "since_direction_change", "rest_load", "frequency")
               if t not in loc.tables]
    if missing:
        raise LpvjaxError(f"discrepancy_report: the localisation lacks the breakdown(s) {missing}.")
    def _worth_a_map(name: str) -> bool:  # a cross of two breakdowns that both vary (else it repeats a panel)
        parts = name.split(" x ")
        return len(parts) == 2 and all(p in loc.tables and sum(r.n > 0 for r in loc.tables[p]) > 1 for p in parts)

    cross = next((n for n in loc.tables if " x " in n and _worth_a_map(n)), None)
    heights = [3.3, 3.5, 3.3]
    if cross is not None:
        a = cross.split(" x ")[0]
        n_rows = sum(1 for r in loc.tables[a] if r.n)
        heights.append(1.4 + 0.28 * max(n_rows, 3))
    fig = _figure(12.0, sum(heights) + 1.2)
    gs = fig.add_gridspec(len(heights), 2, height_ratios=heights, width_ratios=(1.35, 1.0))
    _rms_panel(fig.add_subplot(gs[0, 0]), loc, "soc")
    _rms_panel(fig.add_subplot(gs[0, 1]), loc, "temperature")
    _rms_panel(fig.add_subplot(gs[1, 0]), loc, "current")
    _rms_panel(fig.add_subplot(gs[1, 1]), loc, "since_direction_change")
    _frequency_panel(fig.add_subplot(gs[2, 0]), loc)
    _rms_panel(fig.add_subplot(gs[2, 1]), loc, "rest_load")
    if cross is not None:
        _cross_panel(fig, fig.add_subplot(gs[3, :]), loc, cross)
    o = loc.overall
    handles = [
        Line2D([], [], color="0.2", ls="--", lw=1.0, label=f"overall RMS {o.rms_mv:.2f} mV"),
        Line2D([], [], ls="none", marker="$12\\%$", ms=14, color="0.2",
               label="bar label: share of the total squared error"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize="small", frameon=False)
    n_tests = len(loc.tables.get("test", ()))
    fig.suptitle(title or f"Where the residual (measured - simulated) lives: {n_tests} test"
                 f"{'s' if n_tests != 1 else ''}, {o.n} samples, overall RMS {o.rms_mv:.2f} mV, "
                 f"mean {o.mean_mv:+.2f} mV")
    return fig


def _as_series(time_s, before, after) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    many = isinstance(time_s, (list, tuple)) and len(time_s) > 0 and np.ndim(time_s[0]) == 1
    if many:
        if not (isinstance(before, (list, tuple)) and isinstance(after, (list, tuple))
                and len(before) == len(time_s) == len(after)):
            raise LpvjaxError(
                "residual_comparison: with a list of time arrays, pass lists of the same length of "
                "residual_before_v and residual_after_v (one array per test)."
            )
        series = list(zip(time_s, before, after))
    else:
        series = [(time_s, before, after)]
    if not series:
        raise LpvjaxError("residual_comparison: nothing to plot; pass a time array and two residual arrays (V).")
    out = []
    for j, (t, b, a) in enumerate(series):
        t, b, a = (np.asarray(x, np.float64) for x in (t, b, a))
        where = f"residual_comparison: test {j}" if many else "residual_comparison"
        if t.ndim != 1 or t.size < 2 or b.shape != t.shape or a.shape != t.shape:
            raise LpvjaxError(
                f"{where}: time_s {t.shape}, residual_before_v {b.shape} and residual_after_v {a.shape} must be "
                "one-dimensional arrays of the same length (at least 2 samples)."
            )
        for name, x in (("time_s", t), ("residual_before_v", b), ("residual_after_v", a)):
            bad = np.flatnonzero(~np.isfinite(x))
            if bad.size:
                raise LpvjaxError(f"{where}: {name} sample {int(bad[0])} is {x[bad[0]]!r}; give finite values.")
        out.append((t, b, a))
    return out


def _rms_mv(x: np.ndarray) -> float:
    return float(1e3 * np.sqrt(np.mean(np.square(x))))


def residual_comparison(
    time_s,
    residual_before_v,
    residual_after_v,
    *,
    title: str | None = None,
    labels: tuple[str, str] = ("before", "after"),
    names=None,
) -> Figure:
    """Residual (measured - simulated, mV) against time (h) before and after a model repair.

    ``time_s`` (s) and the two residuals (V) are arrays of one test, or lists
    of arrays, one per test (then one panel per test, ``names`` their
    titles).  Time is counted from each test's first sample.  Each line's
    legend gives its RMS (mV); the title gives the pooled RMS before and
    after.
    """
    series = _as_series(time_s, residual_before_v, residual_after_v)
    if names is not None and len(names) != len(series):
        raise LpvjaxError(f"residual_comparison: {len(names)} names for {len(series)} tests.")
    if len(labels) != 2:
        raise LpvjaxError("residual_comparison: labels must be two strings, e.g. ('before', 'after').")
    n = len(series)
    fig = _figure(8.0, 1.2 + 2.6 * n)
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    for j, (ax, (t, b, a)) in enumerate(zip(axes, series)):
        t_h = (t - t[0]) / 3600.0
        ax.plot(t_h, 1e3 * b, color="tab:red", lw=0.7, alpha=0.8, label=f"{labels[0]} (RMS {_rms_mv(b):.2f} mV)")
        ax.plot(t_h, 1e3 * a, color="tab:green", lw=0.7, alpha=0.9, label=f"{labels[1]} (RMS {_rms_mv(a):.2f} mV)")
        ax.axhline(0.0, color="0.3", lw=0.8)
        ax.set_xlabel("time (h)")
        ax.set_ylabel("meas. - sim. (mV)")
        ax.set_xlim(t_h[0], t_h[-1])
        ax.grid(True, alpha=0.3)
        leg = ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncols=2, fontsize="small", frameon=False,
                        borderaxespad=0.2)
        for h in leg.legend_handles:
            h.set_linewidth(2.0)
        if names is not None:
            ax.set_title(str(names[j]), fontsize="medium", loc="right")
    rb = _rms_mv(np.concatenate([s[1] for s in series]))
    ra = _rms_mv(np.concatenate([s[2] for s in series]))
    pooled = " (all tests)" if n > 1 else ""
    fig.suptitle(title or f"Voltage residual, {labels[0]} vs {labels[1]}: RMS {rb:.2f} -> {ra:.2f} mV{pooled}")
    return fig


# --------------------------------------------------------------------------
# saving

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def save_all(figures: Mapping[str, Figure], folder: str | os.PathLike, *, dpi: int = DEFAULT_DPI) -> list[Path]:
    """Write each figure as ``<folder>/<name>.png`` (``dpi``, default 120); returns the paths.

    The folder is created if needed.  Names must be plain file names
    (letters, digits, ``_ . -``; a trailing ``.png`` is not repeated).  Each
    file is written atomically (a failed write keeps an existing figure).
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
        with atomic_open(path, "wb") as fh:  # a temporary .png renamed over the target: no half-written figure
            fig.savefig(fh, dpi=dpi, format="png")
        paths.append(path)
    return paths
