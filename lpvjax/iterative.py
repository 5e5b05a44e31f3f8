"""Iterative (Picard) subspace identification of A(p), C(p) (paper section 3.1).

The isothermal model has constant ``A`` and ``C``.  To let them vary with a
scheduling vector ``p`` (current direction, SoC, temperature),

    x[k+1] = (A0 + sum_i p_i[k] A_i) x[k] + B mu[k]
    y[k]   = (C0 + sum_i p_i[k] C_i) x[k] + D mu[k],

the terms ``p_i x`` are treated as extra *inputs* built from the state
estimate ``x_hat`` of the previous iterate: the subspace core identifies an
LTI model on ``[mu, p_1 x_hat, ..., p_q x_hat]``, whose input matrix holds
``A_i`` and whose feed-through holds ``C_i``.  The new model is simulated to
update ``x_hat`` and the step repeats (a fixed-point, Picard, iteration).

Each iterate is put in standard form (``A0`` diagonal, ``C0 = -1``) so that
``x_hat`` keeps one coordinate system.  The paper met three outcomes, all
reported here through ``status``: ``"converged"``; ``"unstable"`` (an iterate
whose ``A(p)`` has spectral radius >= 1 somewhere on the parameter range is
rejected and the last stable one returned); ``"oscillating"`` (the error
alternates without settling; the best iterate is returned); and
``"max-iterations"``.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import subspace
from .data import Test
from .errors import LpvjaxError
from .isothermal import IsothermalModel, Prepared, common_period, identify_isothermal, prepare
from .ocv import OCVTable
from .scheduling import validate_knots
from .standard_form import to_standard_form

SCHEDULES = ("direction", "soc", "temperature")


class ParameterVaryingModel(eqx.Module):
    """``x+ = A(p) x + B mu``, ``y = C(p) x + D mu`` with ``A(p) = A0 + sum p_i A_i``.

    Attributes:
        A0 (n, n), A_p (q, n, n), B (n, m), C0 (1, n), C_p (q, 1, n), D (1, m).
        schedule: names of the scheduling variables p_i.
        knots: SoC knots of ``mu``.
        dt_s: sampling period (s).
    """

    A0: np.ndarray
    A_p: np.ndarray
    B: np.ndarray
    C0: np.ndarray
    C_p: np.ndarray
    D: np.ndarray
    schedule: tuple[str, ...] = eqx.field(static=True)
    knots: np.ndarray
    dt_s: float

    def A(self, p: np.ndarray) -> np.ndarray:
        return self.A0 + np.tensordot(np.asarray(p, float), self.A_p, axes=(0, 0))


@jax.jit
def _simulate_pv(A0, A_p, B, C0, C_p, D, mu, p):
    """Output and states of a parameter-varying model; one array carried by the scan."""
    bu = mu @ B.T

    def step(x, inp):
        pk, bk = inp
        a = A0 + jnp.tensordot(pk, A_p, axes=(0, 0))
        return a @ x + bk, x

    _, xs = jax.lax.scan(step, jnp.zeros(A0.shape[0]), (p, bu))
    c = C0[None] + jnp.tensordot(p, C_p, axes=(1, 0))  # (N, 1, n)
    y = jnp.einsum("kij,kj->ki", c, xs) + mu @ D.T
    return y[:, 0], xs


def simulate_pv(model: ParameterVaryingModel, mu: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Simulated output (N,) and states (N, n) from a zero state."""
    y, xs = _simulate_pv(model.A0, model.A_p, model.B, model.C0, model.C_p, model.D, mu, p)
    return np.asarray(y), np.asarray(xs)


def scheduling_vector(prep: Prepared, schedule: Sequence[str]) -> np.ndarray:
    """``p`` (N, q): 1 on discharge for ``direction``, SoC for ``soc``, degC for ``temperature``."""
    cols = []
    for name in schedule:
        if name == "direction":
            cols.append((prep.test.current_a > 0).astype(float))
        elif name == "soc":
            cols.append(prep.z)
        elif name == "temperature":
            cols.append(np.full_like(prep.z, prep.test.temperature_c))
        else:
            raise LpvjaxError(f"unknown scheduling variable {name!r}; use any of {', '.join(SCHEDULES)}.")
    return np.stack(cols, axis=1)


def _parameter_corners(ps: Sequence[np.ndarray], schedule: Sequence[str], n_grid: int = 11) -> np.ndarray:
    """Grid over the parameter range seen in the data (direction 0/1, others min..max)."""
    p = np.concatenate(ps)
    axes = []
    for j, name in enumerate(schedule):
        axes.append(np.array([0.0, 1.0]) if name == "direction" else np.linspace(p[:, j].min(), p[:, j].max(), n_grid))
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)


def _from_lti(sf, m: int, n: int, schedule: tuple[str, ...], knots, dt) -> ParameterVaryingModel:
    """Split an augmented-input standard-form model into A0, A_i, B, C0, C_i, D."""
    q = len(schedule)
    B = sf.B[:, :m]
    A_p = np.stack([sf.B[:, m + i * n : m + (i + 1) * n] for i in range(q)])
    C_p = np.stack([sf.D[:, m + i * n : m + (i + 1) * n] for i in range(q)])
    return ParameterVaryingModel(sf.A, A_p, B, sf.C, C_p, sf.D[:, :m], schedule, knots, dt)


class IterativeResult(eqx.Module):
    """Outcome of :func:`identify_iterative`.

    Attributes:
        model: the returned (best accepted) parameter-varying model.
        status: ``"converged"``, ``"unstable"``, ``"oscillating"`` or ``"max-iterations"``.
        rms_mv: open-loop RMS error (mV, all tests together) of the initial
            model and of every accepted iterate.
        n_iterations: iterations run.
        message: what happened, in words.
    """

    model: ParameterVaryingModel
    status: str = eqx.field(static=True)
    rms_mv: np.ndarray
    n_iterations: int
    message: str = eqx.field(static=True)


def identify_iterative(
    tests: Sequence[Test],
    ocv: OCVTable,
    soc_knots,
    order: int,
    *,
    schedule: Sequence[str] = ("direction",),
    initial: IsothermalModel | None = None,
    block_rows: int = 10,
    method: str = "n4sid",
    period_s: float | None = 1.0,
    max_iterations: int = 20,
    rtol: float = 1e-4,
    relaxation: float = 0.5,
) -> IterativeResult:
    """Picard iteration for ``A(p)``, ``C(p)`` starting from the isothermal model.

    ``schedule`` names the scheduling variables (``direction``, ``soc``,
    ``temperature``; ``temperature`` needs tests at several temperatures).
    ``relaxation`` in (0, 1] damps the fixed-point step: the state estimate
    fed to the next iteration is ``relaxation * x_new + (1 - relaxation) *
    x_old`` (1 is the plain Picard step, which can oscillate).
    Stops when the RMS error changes by less than ``rtol`` (relative), when
    an iterate is unstable on the parameter range (rejected), when the error
    oscillates, or after ``max_iterations``.  The starting model is never
    lost: the result holds the best accepted iterate.
    """
    schedule = tuple(schedule)
    if not 0.0 < relaxation <= 1.0:
        raise LpvjaxError(f"relaxation = {relaxation!r} must lie in (0, 1]; 1 is the plain Picard step.")
    for name in schedule:
        if name not in SCHEDULES:
            raise LpvjaxError(f"unknown scheduling variable {name!r}; use any of {', '.join(SCHEDULES)}.")
    knots = validate_knots(soc_knots)
    tests = list(tests)
    if "temperature" in schedule and len({t.temperature_c for t in tests}) < 2:
        raise LpvjaxError("scheduling on temperature needs tests at two or more temperatures.")
    if initial is None:
        if len({t.temperature_c for t in tests}) > 1:
            raise LpvjaxError("pass `initial` (an isothermal model) when the tests span several temperatures.")
        initial = identify_isothermal(tests, ocv, knots, order=order, block_rows=block_rows, method=method,
                                      period_s=period_s).model
    if initial.form != "diagonal":
        raise LpvjaxError(f"the initial model is in '{initial.form}' form; start from an RC standard-form model.")
    period = common_period(tests, period_s)
    data = [prepare(t, ocv, knots, period) for t in tests]
    ps = [scheduling_vector(d, schedule) for d in data]
    n, m, q = initial.order, data[0].mu.shape[1], len(schedule)
    grid = _parameter_corners(ps, schedule)
    model = ParameterVaryingModel(initial.A, np.zeros((q, n, n)), initial.B, initial.C, np.zeros((q, 1, n)),
                                  initial.D, schedule, knots, period)

    def rms_and_states(mod):
        sims = [simulate_pv(mod, d.mu, p) for d, p in zip(data, ps)]
        err = np.concatenate([y - d.y for (y, _), d in zip(sims, data)])
        return 1e3 * float(np.sqrt(np.mean(err**2))), [xs for _, xs in sims]

    rms0, states = rms_and_states(model)
    history, best, best_rms = [rms0], model, rms0
    status, message = "max-iterations", f"stopped after {max_iterations} iterations without meeting rtol={rtol:g}"
    k = 0
    for k in range(1, max_iterations + 1):
        inputs = [np.concatenate([d.mu] + [p[:, [i]] * xs for i in range(q)], axis=1) for d, p, xs in zip(data, ps, states)]
        res = subspace.identify(inputs, [d.y[:, None] for d in data], order=n, block_rows=block_rows, method=method)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sf = to_standard_form(res.A, res.B, res.C, res.D, warn=False)
        if sf.form != "diagonal":
            status, message = "unstable", f"iteration {k}: A0 lost its RC form ({sf.form}); iterate rejected"
            break
        cand = _from_lti(sf, m, n, schedule, knots, period)
        radius = max(float(np.max(np.abs(np.linalg.eigvals(cand.A(p))))) for p in grid)
        if radius >= 1.0:
            status = "unstable"
            message = (f"iteration {k}: A(p) has spectral radius {radius:.6f} >= 1 on the parameter range; "
                       "iterate rejected, returning the last stable one")
            break
        rms, new_states = rms_and_states(cand)
        states = [relaxation * xn + (1.0 - relaxation) * xo for xn, xo in zip(new_states, states)]
        history.append(rms)
        if rms < best_rms:
            best, best_rms = cand, rms
        if abs(history[-2] - rms) <= rtol * max(rms, 1e-12):
            status, message = "converged", f"converged after {k} iterations (RMS {rms:.4g} mV)"
            break
        d = np.diff(history[-5:])
        if len(d) >= 4 and np.all(d[1:] * d[:-1] < 0):
            status = "oscillating"
            message = f"the RMS error oscillates ({', '.join(f'{x:.4g}' for x in history[-5:])} mV); returning the best iterate"
            break
    return IterativeResult(best, status, np.array(history), k, message)
