"""Versioned JSON model files.

A model file is a JSON object::

    {"format": "lpvjax-model", "version": 1, "model": {...fields...}, "metadata": {...}}

An :class:`~lpvjax.effects.ExtendedModel` adds ``"effects": [{"name": ...,
"parameters": {field: value}}, ...]`` to ``"model"`` (in the effects' own
scaled units, as fitted); a plain model has no ``"effects"``.

Floats are written by Python's shortest round-trip repr, so loading a saved
model reproduces it bit for bit.  A file of another format or version, or
one with a missing or misshapen field, is a clear error.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from .effects import EFFECTS, ExtendedModel, split_model
from .errors import LpvjaxError
from .model import LPVModel

FORMAT = "lpvjax-model"
VERSION = 1
_FIELDS = ("temperatures_c", "knots", "log_tau", "r_coef", "r0_coef")


class ModelFileError(LpvjaxError):
    """A model file cannot be read."""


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
    doc = {"format": FORMAT, "version": VERSION, "model": body, "metadata": metadata or {}}
    path.write_text(json.dumps(doc) + "\n")
    return path


def _load_effects(path: Path, entries, model: LPVModel):
    if not isinstance(entries, list):
        raise ModelFileError(f"{path}: field 'model.effects' must be a list of effects.")
    out = []
    for k, entry in enumerate(entries):
        name = entry.get("name") if isinstance(entry, dict) else None
        if name not in EFFECTS:
            raise ModelFileError(
                f"{path}: model.effects[{k}] names effect {name!r}, which this lpvjax does not know; known: "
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
            a = np.asarray(v, np.float64)
            if not np.all(np.isfinite(a)):
                raise ModelFileError(f"{path}: model.effects[{k}] ({name}).{f.name} holds NaN or inf.")
            kwargs[f.name] = jnp.asarray(a)
        eff = cls(**kwargs)
        ref = cls.starts(model)[0]
        for f in fields:
            if not f.metadata.get("static") and np.shape(getattr(eff, f.name)) != np.shape(getattr(ref, f.name)):
                raise ModelFileError(
                    f"{path}: model.effects[{k}] ({name}).{f.name} has shape {np.shape(getattr(eff, f.name))}, "
                    f"expected {np.shape(getattr(ref, f.name))} for this model's grid."
                )
        out.append(eff)
    return ExtendedModel(model, tuple(out))


def load_model(path: str | os.PathLike) -> tuple[LPVModel | ExtendedModel, dict[str, Any]]:
    """Read a model file written by :func:`save_model`; returns ``(model, metadata)``.

    The model is an :class:`~lpvjax.effects.ExtendedModel` when the file has effects."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelFileError(f"{path}: model file not found.") from None
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{path}, line {e.lineno}: not a JSON model file ({e.msg}).") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not an lpvjax model file (no \"format\": \"{FORMAT}\").")
    if doc.get("version") != VERSION:
        raise ModelFileError(
            f"{path}: model file version {doc.get('version')!r}, but this lpvjax reads version {VERSION}. "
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
        except (TypeError, ValueError):
            raise ModelFileError(f"{path}: field 'model.{f}' is not a numeric array.") from None
        if not np.all(np.isfinite(arrays[f])):
            raise ModelFileError(f"{path}: field 'model.{f}' holds NaN or inf.")
    nt, s = arrays["temperatures_c"].shape[0], arrays["knots"].shape[0]
    n = arrays["log_tau"].shape[1] if arrays["log_tau"].ndim == 2 else -1
    expect = {"log_tau": (nt, n), "r_coef": (nt, n, 2, s + 1), "r0_coef": (nt, 2, s + 1)}
    for f, shape in expect.items():
        if arrays[f].shape != shape:
            raise ModelFileError(f"{path}: field 'model.{f}' has shape {arrays[f].shape}, expected {shape}.")
    interp = body.get("temperature_interpolation")
    if interp is None:
        raise ModelFileError(f"{path}: field 'model.temperature_interpolation' is missing; the file is incomplete.")
    rng = body.get("soc_range")
    if not (isinstance(rng, list) and len(rng) == 2 and all(isinstance(x, (int, float)) for x in rng)):
        raise ModelFileError(f"{path}: field 'model.soc_range' is missing or not [low, high].")
    model = LPVModel(*(jnp.asarray(arrays[f]) for f in _FIELDS), str(interp), (float(rng[0]), float(rng[1])))
    if "effects" in body:
        model = _load_effects(path, body["effects"], model)
    return model, dict(doc.get("metadata") or {})
