"""Versioned JSON model files.

A model file is a JSON object::

    {"format": "lpvjax-model", "version": 1, "model": {...fields...}, "metadata": {...}}

Floats are written by Python's shortest round-trip repr, so loading a saved
model reproduces it bit for bit.  A file of another format or version, or
one with a missing or misshapen field, is a clear error.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from .errors import LpvjaxError
from .model import LPVModel

FORMAT = "lpvjax-model"
VERSION = 1
_FIELDS = ("temperatures_c", "knots", "log_tau", "r_coef", "r0_coef")


class ModelFileError(LpvjaxError):
    """A model file cannot be read."""


def save_model(model: LPVModel, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (and JSON-able ``metadata``) to ``path``; returns the path."""
    path = Path(path)
    body = {f: np.asarray(getattr(model, f)).tolist() for f in _FIELDS}
    body["temperature_interpolation"] = model.interpolation
    body["soc_range"] = list(model.soc_range)
    doc = {"format": FORMAT, "version": VERSION, "model": body, "metadata": metadata or {}}
    path.write_text(json.dumps(doc) + "\n")
    return path


def load_model(path: str | os.PathLike) -> tuple[LPVModel, dict[str, Any]]:
    """Read a model file written by :func:`save_model`; returns ``(model, metadata)``."""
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
    return model, dict(doc.get("metadata") or {})
