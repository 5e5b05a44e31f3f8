"""Versioned JSON model files.

A model file is a JSON object::

    {"format": "lpvjax-model", "version": 1, "model": {...fields...}, "metadata": {...}}

An :class:`~lpvjax.effects.ExtendedModel` adds ``"effects": [{"name": ...,
"parameters": {field: value}}, ...]`` to ``"model"`` (in the effects' own
scaled units, as fitted); a plain model has no ``"effects"``.

Floats are written by Python's shortest round-trip repr, so loading a saved
model reproduces it bit for bit.  A file of another format or version, or
one with a missing or misshapen field, is a clear error; so is one whose
numbers cannot be a battery model (see :func:`load_model`).  Files are
written atomically: a failed save leaves the previous file intact.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from ._io import atomic_write_text, clip, read_text
from .effects import EFFECTS, ExtendedModel, split_model
from .errors import DataWarning, LpvjaxError
from .errors import ModelFileError as ModelFileError
from .model import INTERPOLATIONS, LPVModel, node_matrix

FORMAT = "lpvjax-model"
VERSION = 1
_FIELDS = ("temperatures_c", "knots", "log_tau", "r_coef", "r0_coef")
#: Time constants (s) a model file may hold: 1 ms .. 1e7 s (about 116 days).
TAU_RANGE_S = (1e-3, 1e7)


def save_model(model: LPVModel | ExtendedModel, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (plain or extended; and JSON-able ``metadata``) to ``path``; returns the path."""
    path = Path(path)
    model, effects = split_model(model)
    body = {f: np.asarray(getattr(model, f)).tolist() for f in _FIELDS}
    body["temperature_interpolation"] = model.interpolation
    body["soc_range"] = list(model.soc_range)
    if effects:
        body["effects"] = [
            {"name": e.name,
             "parameters": {f.name: (np.asarray(v).tolist() if not f.metadata.get("static") else
                                     (list(v) if isinstance(v, tuple) else v))
                            for f in dataclasses.fields(e) for v in (getattr(e, f.name),)}}
            for e in effects
        ]
    for f in _FIELDS:
        if not np.all(np.isfinite(np.asarray(getattr(model, f)))):
            raise ModelFileError(f"{path}: the model's '{f}' holds NaN or inf; it is not saved (nothing was written).")
    doc = {"format": FORMAT, "version": VERSION, "model": body, "metadata": json_safe(metadata or {})}
    atomic_write_text(path, json.dumps(doc, allow_nan=False) + "\n")
    return path


def json_safe(obj: Any, reasons: dict[str, str] | None = None) -> Any:
    """``obj`` made strict JSON: NaN and infinities become ``null``.

    In a dict, a key ``k`` whose value was not finite also gets a sibling
    ``"k_reason"`` saying why it is null (``reasons[k]`` when given, else the
    value it had).  numpy scalars and arrays become Python numbers and lists.
    The result passes ``json.dumps(..., allow_nan=False)``.
    """
    reasons = reasons or {}

    def bad(x) -> bool:
        return isinstance(x, float) and not np.isfinite(x)

    def conv(x):
        if isinstance(x, (np.floating, np.integer, np.bool_)):
            x = x.item()
        elif isinstance(x, np.ndarray):
            x = x.tolist()
        if isinstance(x, dict):
            out = {}
            for k, v in x.items():
                v = conv(v)
                if bad(v):
                    out[k] = None
                    out[f"{k}_reason"] = reasons.get(str(k), f"not a finite number ({v!r})")
                else:
                    out[k] = v
            return out
        if isinstance(x, (list, tuple)):
            return [None if bad(v) else v for v in (conv(v) for v in x)]
        return x

    return conv(obj)


def _load_effects(path: Path, entries, model: LPVModel):
    if not isinstance(entries, list):
        raise ModelFileError(f"{path}: field 'model.effects' must be a list of effects.")
    out = []
    for k, entry in enumerate(entries):
        name = entry.get("name") if isinstance(entry, dict) else None
        if not isinstance(name, str) or name not in EFFECTS:
            raise ModelFileError(
                f"{path}: model.effects[{k}] names effect {clip(repr(name), 40)}, which this lpvjax does not know; known: "
                f"{', '.join(EFFECTS)}."
            )
        cls = EFFECTS[name]
        values = entry.get("parameters")
        fields = dataclasses.fields(cls)
        if not isinstance(values, dict) or set(values) != {f.name for f in fields}:
            raise ModelFileError(
                f"{path}: model.effects[{k}] ({name}) must give exactly the parameters "
                f"{[f.name for f in fields]}; the file is incomplete or damaged."
            )
        kwargs = {}
        for f in fields:
            v = values[f.name]
            if f.metadata.get("static"):
                kwargs[f.name] = tuple(v) if isinstance(v, list) else v
                continue
            try:
                a = np.asarray(v, np.float64)
            except (TypeError, ValueError, OverflowError):
                raise ModelFileError(f"{path}: model.effects[{k}] ({name}).{f.name} is not a numeric array.") from None
            if not np.all(np.isfinite(a)):
                raise ModelFileError(f"{path}: model.effects[{k}] ({name}).{f.name} holds NaN or inf.")
            kwargs[f.name] = jnp.asarray(a)
        try:
            eff = cls(**kwargs)
        except (TypeError, ValueError) as e:
            raise ModelFileError(f"{path}: model.effects[{k}] ({name}) cannot be built: {str(e)[:120]}") from None
        ref = cls.starts(model)[0]
        for f in fields:
            if f.name in cls.scalar_allowed and np.shape(getattr(eff, f.name)) == ():
                continue  # one value for every temperature knot
            if not f.metadata.get("static") and np.shape(getattr(eff, f.name)) != np.shape(getattr(ref, f.name)):
                raise ModelFileError(
                    f"{path}: model.effects[{k}] ({name}).{f.name} has shape {np.shape(getattr(eff, f.name))}, "
                    f"expected {np.shape(getattr(ref, f.name))} for this model's grid."
                )
        out.append(eff)
    return ExtendedModel(model, tuple(out))


def load_model(path: str | os.PathLike) -> tuple[LPVModel | ExtendedModel, dict[str, Any]]:
    """Read a model file written by :func:`save_model`; returns ``(model, metadata)``.

    The model is an :class:`~lpvjax.effects.ExtendedModel` when the file has effects.
    Besides the format, version and field shapes, the numbers are checked
    (:class:`ModelFileError` naming the file, the field and the index):
    finite; temperatures and knots strictly increasing, knots inside (0, 1);
    time constants ``exp(log_tau)`` in 1 ms .. 1e7 s; series resistance R0
    positive over the model's SoC range; with Arrhenius interpolation over
    several temperatures every resistance positive at every SoC node (their
    logarithms are interpolated); with linear interpolation a branch
    resistance R_k that is not positive anywhere in the SoC range is an
    error and one that is not positive somewhere a :class:`DataWarning`.
    """
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"{path}: model file not found.")
    try:
        text, _ = read_text(path, "model file")
    except LpvjaxError as e:
        raise ModelFileError(str(e)) from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{path}, line {e.lineno}: not a JSON model file ({e.msg}).") from None
    except RecursionError:
        raise ModelFileError(f"{path}: JSON nested too deeply to be a model file.") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not an lpvjax model file (no \"format\": \"{FORMAT}\").")
    if doc.get("version") != VERSION:
        raise ModelFileError(
            f"{path}: model file version {clip(repr(doc.get('version')), 20)}, but this lpvjax reads version {VERSION}. "
            "Refit the model with this version, or use the lpvjax version that wrote it."
        )
    body = doc.get("model")
    if not isinstance(body, dict):
        raise ModelFileError(f"{path}: field 'model' is missing.")
    arrays = {}
    for f in _FIELDS:
        if f not in body:
            raise ModelFileError(f"{path}: field 'model.{f}' is missing; the file is incomplete or damaged.")
        try:
            arrays[f] = np.asarray(body[f], np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ModelFileError(f"{path}: field 'model.{f}' is not a numeric array.") from None
        if not np.all(np.isfinite(arrays[f])):
            raise ModelFileError(f"{path}: field 'model.{f}' holds NaN or inf.")
    for f in ("temperatures_c", "knots"):
        if arrays[f].ndim != 1 or arrays[f].size < (1 if f == "temperatures_c" else 0):
            raise ModelFileError(f"{path}: field 'model.{f}' must be a list of numbers, got shape {arrays[f].shape}.")
    nt, s = arrays["temperatures_c"].shape[0], arrays["knots"].shape[0]
    n = arrays["log_tau"].shape[1] if arrays["log_tau"].ndim == 2 else -1
    expect = {"log_tau": (nt, n), "r_coef": (nt, n, 2, s + 1), "r0_coef": (nt, 2, s + 1)}
    for f, shape in expect.items():
        if arrays[f].shape != shape:
            raise ModelFileError(f"{path}: field 'model.{f}' has shape {arrays[f].shape}, expected {shape}.")
    interp = body.get("temperature_interpolation")
    if interp is None:
        raise ModelFileError(f"{path}: field 'model.temperature_interpolation' is missing; the file is incomplete.")
    if interp not in INTERPOLATIONS:
        raise ModelFileError(
            f"{path}: field 'model.temperature_interpolation' is {str(interp)[:40]!r}, which this lpvjax does not "
            f"know; use one of {', '.join(INTERPOLATIONS)}."
        )
    rng = body.get("soc_range")
    if not (isinstance(rng, list) and len(rng) == 2 and all(isinstance(x, (int, float)) for x in rng)):
        raise ModelFileError(f"{path}: field 'model.soc_range' is missing or not [low, high].")
    _check_values(path, arrays, str(interp), (float(rng[0]), float(rng[1])))
    model = LPVModel(*(jnp.asarray(arrays[f]) for f in _FIELDS), str(interp), (float(rng[0]), float(rng[1])))
    if "effects" in body:
        model = _load_effects(path, body["effects"], model)
    meta = doc.get("metadata") or {}
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path}: field 'metadata' must be a JSON object.")
    return model, dict(meta)


def _check_values(path: Path, arrays: dict[str, np.ndarray], interp: str, soc_range: tuple[float, float]) -> None:
    """Physical checks of a model file's arrays (see :func:`load_model`); errors name file, field, index."""
    temps, knots = arrays["temperatures_c"], arrays["knots"]
    if temps.ndim != 1 or temps.size < 1 or np.any(np.diff(temps) <= 0):
        raise ModelFileError(f"{path}: field 'model.temperatures_c' {temps.tolist()} must be strictly increasing.")
    if knots.ndim != 1 or np.any((knots <= 0) | (knots >= 1)) or np.any(np.diff(knots) <= 0):
        raise ModelFileError(
            f"{path}: field 'model.knots' {np.asarray(knots).ravel()[:12].tolist()} must be strictly increasing "
            "SoC fractions inside (0, 1)."
        )
    lo, hi = soc_range
    if not (0.0 <= lo < hi <= 1.0):
        raise ModelFileError(f"{path}: field 'model.soc_range' [{lo:g}, {hi:g}] must satisfy 0 <= low < high <= 1.")
    log_tau = arrays["log_tau"]
    lt_lo, lt_hi = np.log(TAU_RANGE_S[0]), np.log(TAU_RANGE_S[1])
    bad = np.argwhere((log_tau < lt_lo) | (log_tau > lt_hi))
    if bad.size:
        a, k = bad[0]
        raise ModelFileError(
            f"{path}: field 'model.log_tau'[{a}][{k}] = {log_tau[a, k]:.6g} (branch {k} at {temps[a]:g} degC) gives "
            f"a time constant of {np.exp(min(log_tau[a, k], 700.0)):.3g} s, outside {TAU_RANGE_S[0]:g} .. "
            f"{TAU_RANGE_S[1]:g} s; log_tau is the natural log of tau in seconds. The file is damaged or "
            "was edited: refit the model."
        )
    # R(z) is piecewise linear in SoC: over [lo, hi] its minimum is at lo, hi or a node inside
    nodes = np.concatenate([knots, [1.0]])
    zs_range = np.unique(np.concatenate([[lo, hi], nodes[(nodes > lo) & (nodes < hi)]]))
    basis_range = np.concatenate([np.ones((zs_range.size, 1)), np.maximum(zs_range[:, None] - knots[None, :], 0.0)], 1)
    M = node_matrix(knots)
    log_interp = interp == "arrhenius" and temps.size > 1
    names = {"r0_coef": "R0 (series resistance)", "r_coef": "R_k (branch resistance)"}
    for field in ("r0_coef", "r_coef"):
        coef = arrays[field]
        at_nodes = coef @ M.T  # (..., s+1): values at the knots and SoC 1
        in_range = coef @ basis_range.T  # (..., z): values over the identified SoC range
        if log_interp and np.any(at_nodes <= 0):
            idx = tuple(int(x) for x in np.argwhere(at_nodes <= 0)[0])
            branch = f"branch {idx[1]}, " if field == "r_coef" else ""
            raise ModelFileError(
                f"{path}: field 'model.{field}'{list(idx[:-1])}: {names[field]} is {at_nodes[idx]:.4g} ohm at SoC "
                f"node {nodes[idx[-1]]:g} ({branch}{temps[idx[0]]:g} degC, {('charge', 'discharge')[idx[-2]]}); "
                "Arrhenius interpolation over temperature needs every resistance positive at every node. The file "
                "is damaged or was edited: refit the model."
            )
        nonpos = in_range <= 0
        if field == "r0_coef" and np.any(nonpos):
            idx = tuple(int(x) for x in np.argwhere(nonpos)[0])
            raise ModelFileError(
                f"{path}: field 'model.r0_coef'{list(idx[:-1])}: R0 (series resistance) is {in_range[idx]:.4g} ohm "
                f"at SoC {zs_range[idx[-1]]:g} ({temps[idx[0]]:g} degC, {('charge', 'discharge')[idx[1]]}), inside "
                f"the model's SoC range [{lo:g}, {hi:g}]; a resistance must be positive. The file is damaged or "
                "was edited: refit the model."
            )
        if field == "r_coef":
            everywhere = np.all(nonpos, axis=-1)
            if np.any(everywhere):
                a, k, d = (int(x) for x in np.argwhere(everywhere)[0])
                raise ModelFileError(
                    f"{path}: field 'model.r_coef'[{a}][{k}][{d}]: R_k of branch {k} ({temps[a]:g} degC, "
                    f"{('charge', 'discharge')[d]}) is not positive anywhere in the model's SoC range [{lo:g}, "
                    f"{hi:g}] (at most {in_range[a, k, d].max():.4g} ohm). The file is damaged or was edited: "
                    "refit the model."
                )
            if np.any(nonpos):
                a, k, d, j = (int(x) for x in np.argwhere(nonpos)[0])
                warnings.warn(
                    f"{path}: R_k of branch {k} ({temps[a]:g} degC, {('charge', 'discharge')[d]}) is "
                    f"{in_range[a, k, d, j]:.4g} ohm at SoC {zs_range[j]:g}, not positive, inside the model's SoC "
                    f"range [{lo:g}, {hi:g}] (field 'model.r_coef'[{a}][{k}][{d}]); refining the model "
                    "(lpvjax fit --refine) makes every resistance positive.",
                    DataWarning,
                    stacklevel=3,
                )
