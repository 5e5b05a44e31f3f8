"""Current-profile generators for synthetic tests, and a vectorised linear recurrence.

Public names are re-exported by :mod:`lpvjax.synthetic`; see the docstrings
there.  Every generator returns ``(time_s, current_a)`` as numpy float64
arrays: uniform time stamps (s) starting at 0 and current (A, positive on
discharge), zero-order hold (sample ``k``'s current holds over
``[t_k, t_{k+1})``).  Amplitudes are given as C-rates (multiples of
``capacity_ah`` in A).  Each profile starts and ends with a rest and is a
deterministic function of its ``seed``.

The SoC bookkeeping used while planning a profile is exactly
:func:`lpvjax.data.soc` (``dz = -eta i dt / (3600 Q)``, ``eta`` on charge
only), so a cell simulated with the same capacity and coulombic efficiency
follows the planned SoC path exactly.
"""

from __future__ import annotations

import numpy as np

from .._recurrence import linear_recurrence as linear_recurrence
from ..errors import LpvjaxError

# --------------------------------------------------------------------------
# helpers


class _Builder:
    """Accumulates (duration, current) segments and the planned SoC path."""

    def __init__(self, capacity_ah: float, eta: float, dt_s: float, soc0: float):
        self.q = float(capacity_ah)
        self.eta = float(eta)
        self.dt = float(dt_s)
        self.z = float(soc0)
        self.currents: list[np.ndarray] = []

    def dz(self, current_a: float, n_samples: int) -> float:
        """SoC change of holding ``current_a`` for ``n_samples`` samples (negative on discharge)."""
        eta = self.eta if current_a < 0 else 1.0
        return -eta * current_a * n_samples * self.dt / (3600.0 * self.q)

    def samples_for(self, current_a: float, delta_soc: float) -> float:
        """Samples needed (fractional) for ``current_a`` to move SoC by ``|delta_soc|``."""
        eta = self.eta if current_a < 0 else 1.0
        return abs(delta_soc) * 3600.0 * self.q / (eta * abs(current_a) * self.dt)

    def hold(self, current_a: float, n_samples: int) -> None:
        n = int(n_samples)
        if n <= 0:
            return
        self.currents.append(np.full(n, float(current_a)))
        self.z += self.dz(current_a, n)

    def rest(self, duration_s: float) -> None:
        self.hold(0.0, int(round(duration_s / self.dt)))

    def move_to(self, target_soc: float, c_rate: float, min_samples: int = 1) -> None:
        """Constant-current segment that ends exactly at ``target_soc`` (|i| <= c_rate * Q)."""
        delta = target_soc - self.z
        if abs(delta) < 1e-15:
            return
        sign = -np.sign(delta)  # discharge (positive current) lowers SoC
        n = max(int(np.ceil(self.samples_for(sign * c_rate * self.q, delta) - 1e-9)), min_samples)
        eta = self.eta if sign < 0 else 1.0
        current = -delta * 3600.0 * self.q / (eta * n * self.dt)
        self.currents.append(np.full(n, current))
        self.z = float(target_soc)

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        i = np.concatenate(self.currents) if self.currents else np.zeros(0)
        return self.dt * np.arange(i.size, dtype=np.float64), i


def _check_common(name: str, capacity_ah: float, dt_s: float, eta: float) -> None:
    if not (np.isfinite(capacity_ah) and capacity_ah > 0):
        raise LpvjaxError(f"{name}: capacity_ah = {capacity_ah!r} must be a positive number of Ah.")
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise LpvjaxError(f"{name}: dt_s = {dt_s!r} must be a positive sampling period in seconds.")
    if not (0.0 < eta <= 1.0):
        raise LpvjaxError(f"{name}: coulombic_efficiency = {eta!r} must be in (0, 1].")


def _check_socs(name: str, start_soc: float, end_soc: float, zone: float) -> int:
    if not (0.0 < end_soc < start_soc < 1.0):
        raise LpvjaxError(
            f"{name}: need 0 < end_soc < start_soc < 1, got start_soc={start_soc!r}, "
            f"end_soc={end_soc!r} (the profile moves down in SoC)."
        )
    n = (start_soc - end_soc) / zone
    if not (zone > 0 and abs(n - round(n)) < 1e-9 and round(n) >= 1):
        raise LpvjaxError(
            f"{name}: start_soc - end_soc = {start_soc - end_soc:g} must be a whole number of "
            f"zones of width zone = {zone!r}."
        )
    return int(round(n))


# --------------------------------------------------------------------------
# profiles


def step_profile(
    capacity_ah: float = 2.3,
    *,
    seed: int = 0,
    start_soc: float = 0.9,
    end_soc: float = 0.1,
    zone: float = 0.1,
    discharge_c_rates: tuple[float, float] = (0.25, 2.0),
    charge_c_rates: tuple[float, float] = (0.25, 1.5),
    durations_s: tuple[float, float] = (10.0, 90.0),
    rests_s: tuple[float, float] = (10.0, 90.0),
    steps_per_zone: tuple[int, int] = (4, 6),
    max_step_soc: float = 0.025,
    transfer_c_rate: float = 1.0,
    zone_rest_s: float = 600.0,
    initial_rest_s: float = 300.0,
    dt_s: float = 1.0,
    coulombic_efficiency: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Asymmetric charge/discharge step profile in every SoC zone (Hu & Yurkovich 2011).

    Starting at ``start_soc`` after ``initial_rest_s`` of rest, each zone
    ``[top - zone, top]`` (90-80 %, 80-70 %, ... 20-10 % by default) gets
    ``steps_per_zone`` (inclusive range, drawn per zone) discharge steps and
    as many charge steps, in random order (the first is a discharge), each
    of a random C-rate (``discharge_c_rates`` / ``charge_c_rates``, uniform,
    so charge and discharge amplitudes differ), a random duration
    (``durations_s``, whole samples, shortened so one step moves SoC by at
    most ``max_step_soc`` and never leaves the zone) and followed by a random
    rest (``rests_s``).  A constant-current discharge (at most
    ``transfer_c_rate``) then brings SoC exactly to the zone's bottom, and
    ``zone_rest_s`` of rest follows: net discharge between zones.

    Returns ``(time_s, current_a)`` in s and A (positive on discharge),
    uniform period ``dt_s``; deterministic from ``seed``.
    """
    name = "step_profile"
    _check_common(name, capacity_ah, dt_s, coulombic_efficiency)
    n_zones = _check_socs(name, start_soc, end_soc, zone)
    rng = np.random.default_rng(seed)
    b = _Builder(capacity_ah, coulombic_efficiency, dt_s, start_soc)
    b.rest(initial_rest_s)
    n_min = max(1, int(np.ceil(durations_s[0] / dt_s - 1e-9)))
    margin = 0.1 * zone  # keep discharge steps off the zone bottom (the transfer lands there)
    for j in range(n_zones):
        top = start_soc - j * zone
        bottom = top - zone
        k = int(rng.integers(steps_per_zone[0], steps_per_zone[1] + 1))
        kinds = np.concatenate([[1], rng.permutation([1] * (k - 1) + [-1] * k)])
        for sign in kinds:
            rest = rng.uniform(*rests_s)
            # try the planned direction; if the zone leaves no room for it, the other one
            for s in (sign, -sign):
                lo, hi = discharge_c_rates if s > 0 else charge_c_rates
                current = s * capacity_ah * rng.uniform(lo, hi)
                room = (b.z - (bottom + margin)) if s > 0 else (top - b.z)
                n_room = int(np.floor(b.samples_for(current, min(room, max_step_soc)) + 1e-9)) if room > 0 else 0
                n = min(int(round(rng.uniform(*durations_s) / dt_s)), n_room)
                if n >= n_min:
                    b.hold(current, n)
                    b.rest(rest)
                    break
        b.move_to(bottom, transfer_c_rate)
        b.rest(zone_rest_s)
    return b.finish()


def pulse_profile(
    capacity_ah: float = 2.3,
    *,
    seed: int = 0,
    start_soc: float = 0.9,
    end_soc: float = 0.5,
    zone: float = 0.1,
    pulses_per_zone: int = 16,
    discharge_c_rates: tuple[float, float] = (2.0, 5.0),
    charge_c_rates: tuple[float, float] = (2.0, 4.0),
    durations_s: tuple[float, float] = (1.0, 10.0),
    rests_s: tuple[float, float] = (20.0, 60.0),
    transfer_c_rate: float = 1.0,
    zone_rest_s: float = 300.0,
    initial_rest_s: float = 300.0,
    dt_s: float = 1.0,
    coulombic_efficiency: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """High, short charge/discharge pulses from ``start_soc`` down to ``end_soc`` (validation).

    In each SoC zone, ``pulses_per_zone`` pulses alternate discharge/charge
    (discharge first), each with a random C-rate (``discharge_c_rates``,
    ``charge_c_rates``, default 2-5C and 2-4C), a random whole-sample
    duration in ``durations_s`` (default 1-10 s) and a random rest
    (``rests_s``) after it; a constant-current discharge (at most
    ``transfer_c_rate``) then moves SoC exactly to the zone's bottom and
    ``zone_rest_s`` of rest follows.  SoC never leaves
    ``[end_soc, start_soc]``.

    Returns ``(time_s, current_a)`` in s and A (positive on discharge);
    deterministic from ``seed``.
    """
    name = "pulse_profile"
    _check_common(name, capacity_ah, dt_s, coulombic_efficiency)
    n_zones = _check_socs(name, start_soc, end_soc, zone)
    rng = np.random.default_rng(seed)
    b = _Builder(capacity_ah, coulombic_efficiency, dt_s, start_soc)
    b.rest(initial_rest_s)
    for j in range(n_zones):
        top = start_soc - j * zone
        bottom = top - zone
        for p in range(pulses_per_zone):
            sign = 1.0 if p % 2 == 0 else -1.0
            lo, hi = discharge_c_rates if sign > 0 else charge_c_rates
            current = sign * capacity_ah * rng.uniform(lo, hi)
            n = max(1, int(round(rng.uniform(*durations_s) / dt_s)))
            room = (b.z - bottom) if sign > 0 else (top - b.z)
            n = min(n, int(np.floor(b.samples_for(current, room) + 1e-9)))
            rest = rng.uniform(*rests_s)
            if n >= 1:
                b.hold(current, n)
            b.rest(rest)
        b.move_to(bottom, transfer_c_rate)
        b.rest(zone_rest_s)
    return b.finish()


def drive_cycle_profile(
    capacity_ah: float = 2.3,
    *,
    seed: int = 0,
    duration_s: float = 1800.0,
    peak_c_rate: float = 3.0,
    regen_c_rate: float = 1.5,
    smoothing_s: float = 30.0,
    idle_fraction: float = 0.2,
    initial_rest_s: float = 300.0,
    final_rest_s: float = 300.0,
    dt_s: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Drive-cycle-like current: band-limited random "speed" turned into battery current.

    A speed trace is white noise low-passed twice (time constant
    ``smoothing_s``), shifted so that about ``idle_fraction`` of the time
    the vehicle stands still, and clipped at zero.  The traction power
    ``v (0.3 a / a_rms + 0.15 + 0.4 v^2)`` (speed normalised to its maximum,
    acceleration to its RMS; inertia, rolling and aerodynamic terms) is
    negative while braking: regenerative charge.  The current is that power
    scaled so its largest discharge value is ``peak_c_rate`` C, with regen
    clipped at ``regen_c_rate`` C; the result is like a UDDS profile scaled
    to one cell (with the defaults: mean about 0.3C discharge, regen about
    20 % of the driving time, down to about -1C).  ``duration_s`` of driving sits
    between ``initial_rest_s`` and ``final_rest_s`` of rest.

    Returns ``(time_s, current_a)`` in s and A (positive on discharge);
    deterministic from ``seed``.
    """
    _check_common("drive_cycle_profile", capacity_ah, dt_s, 1.0)
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt_s))
    if n < 10:
        raise LpvjaxError(f"drive_cycle_profile: duration_s = {duration_s!r} is shorter than 10 samples.")
    lam = np.exp(-dt_s / smoothing_s)
    w = rng.standard_normal(n + 200)  # 200 samples of warm-up are dropped
    x = linear_recurrence(lam, (1.0 - lam) * w)[1:]
    x = linear_recurrence(lam, (1.0 - lam) * x)[1:][200:]
    x = (x - x.mean()) / x.std()
    v = np.maximum(x - np.quantile(x, idle_fraction), 0.0)
    v = v / max(v.max(), 1e-12)
    a = np.gradient(v, dt_s)
    a = a / max(np.sqrt(np.mean(a**2)), 1e-12)
    power = v * (0.3 * a + 0.15 + 0.4 * v**2)
    current = power * (peak_c_rate * capacity_ah / max(power.max(), 1e-12))
    current = np.maximum(current, -regen_c_rate * capacity_ah)
    n0, n1 = int(round(initial_rest_s / dt_s)), int(round(final_rest_s / dt_s))
    i = np.concatenate([np.zeros(n0), current, np.zeros(n1)])
    return dt_s * np.arange(i.size, dtype=np.float64), i


def hppc_profile(
    capacity_ah: float = 2.3,
    *,
    seed: int = 0,
    start_soc: float = 0.9,
    end_soc: float = 0.1,
    zone: float = 0.1,
    discharge_c_rate: float = 1.0,
    charge_c_rate: float = 0.75,
    pulse_s: float = 10.0,
    pulse_rest_s: float = 40.0,
    transfer_c_rate: float = 1.0,
    zone_rest_s: float = 1800.0,
    initial_rest_s: float = 300.0,
    dt_s: float = 1.0,
    coulombic_efficiency: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Hybrid pulse power characterisation (HPPC): a pulse pair at every SoC step.

    At ``start_soc`` and after each ``zone`` of constant-current discharge
    (at ``transfer_c_rate``) followed by ``zone_rest_s`` of rest, a
    ``pulse_s`` discharge pulse at ``discharge_c_rate`` C, ``pulse_rest_s``
    of rest and a ``pulse_s`` charge pulse at ``charge_c_rate`` C, then rest.
    ``seed`` jitters the pulse amplitudes by up to +-10 % (so two campaigns
    differ); the last pulse pair is at ``end_soc``.

    Returns ``(time_s, current_a)`` in s and A (positive on discharge).
    """
    name = "hppc_profile"
    _check_common(name, capacity_ah, dt_s, coulombic_efficiency)
    n_zones = _check_socs(name, start_soc, end_soc, zone)
    rng = np.random.default_rng(seed)
    b = _Builder(capacity_ah, coulombic_efficiency, dt_s, start_soc)
    b.rest(initial_rest_s)
    n_pulse = max(1, int(round(pulse_s / dt_s)))
    for j in range(n_zones + 1):
        b.hold(capacity_ah * discharge_c_rate * rng.uniform(0.9, 1.1), n_pulse)
        b.rest(pulse_rest_s)
        b.hold(-capacity_ah * charge_c_rate * rng.uniform(0.9, 1.1), n_pulse)
        b.rest(pulse_rest_s)
        if j < n_zones:
            b.move_to(start_soc - (j + 1) * zone, transfer_c_rate)
            b.rest(zone_rest_s)
    return b.finish()
