"""JAX's persistent compilation cache, on by default, so that a second run does not compile again.

Compiled programs are stored in ``$LPVJAX_CACHE_DIR`` (default: the user cache
folder, ``$XDG_CACHE_HOME/lpvjax/jax`` or ``~/.cache/lpvjax/jax``).  Set
``LPVJAX_CACHE_DIR=off`` (or ``0``, ``none``, empty) to disable it.  A cache
folder that already set by the user's own JAX configuration is left alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

_OFF = {"", "0", "off", "none", "false", "no"}


def cache_dir() -> Path | None:
    """The folder lpvjax caches compiled programs in, or ``None`` when disabled."""
    env = os.environ.get("LPVJAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lpvjax" / "jax"


def enable() -> Path | None:
    """Point JAX's persistent cache at :func:`cache_dir` (unless the user configured one)."""
    if jax.config.jax_compilation_cache_dir:
        return Path(jax.config.jax_compilation_cache_dir)
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", str(path))
    # lpvjax's programs compile in 0.05-1 s each: cache them all, not only those over 1 s
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


enable()
