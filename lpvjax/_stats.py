"""Residual statistics shared by the information criteria of :mod:`lpvjax.diagnose` and
:mod:`lpvjax.knot_search`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def lag1_autocorrelation(r: np.ndarray, cap: float = 1.0 - 1e-9) -> float:
    """Lag-1 autocorrelation of ``r`` (taken as centred), clipped to ``[0, cap]``; 0 for a zero ``r``."""
    den = float(np.dot(r, r))
    rho = float(np.dot(r[1:], r[:-1]) / den) if den > 0 else 0.0
    return min(max(rho, 0.0), cap)


def effective_samples(res: Sequence[np.ndarray]) -> float:
    """``sum N (1 - rho) / (1 + rho)`` over tests; ``rho`` the lag-1 autocorrelation (at least 0)."""
    total = 0.0
    for r in res:
        rho = lag1_autocorrelation(r - r.mean())
        total += max(r.size * (1.0 - rho) / (1.0 + rho), 1.0)
    return total
