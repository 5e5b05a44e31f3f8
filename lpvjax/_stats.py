"""Residual statistics shared by the information criteria of :mod:`lpvjax.diagnose` and
:mod:`lpvjax.knot_search`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def effective_samples(res: Sequence[np.ndarray]) -> float:
    """``sum N (1 - rho) / (1 + rho)`` over tests; ``rho`` the lag-1 autocorrelation (at least 0)."""
    total = 0.0
    for r in res:
        r = r - r.mean()
        den = float(np.dot(r, r))
        rho = float(np.dot(r[1:], r[:-1]) / den) if den > 0 else 0.0
        rho = min(max(rho, 0.0), 1.0 - 1e-9)
        total += max(r.size * (1.0 - rho) / (1.0 + rho), 1.0)
    return total
