"""Metrics of a formation episode: pure functions on numpy arrays (SI units).

Every function takes sample times ``t`` (s, shape ``(T,)``, finite and
non-decreasing) and signals sampled at those times, validates them (bad input
is a ``ValueError`` that says what is wrong) and returns a ``float``; a metric
that is not defined for the signal (see each function) is ``nan``.

The formation error
-------------------
``‖x̃(t)‖`` (m) is the **Euclidean norm over the followers of their local
errors**, ``‖x̃(t)‖ = sqrt(Σ_k e_k(t)²)``, with ``e_k`` follower ``k``'s distance
(m) from its desired point given its parents' actual poses (the env's
``infos[agent]["local_error"]``): the norm of the stacked error vector of the
Leader-to-Formation Stability (LFS) inequality
``‖x̃(t)‖ ≤ β(‖x̃(0)‖, t) + γ sup_τ ‖u0(τ)‖``. :func:`error_norm` also offers the
largest follower error (``norm="max"``).

========================= ==================================================================
metric                    definition
========================= ==================================================================
mean error (m)            time average of ``‖x̃‖`` (trapezoidal rule over ``t``)
peak error (m)            ``max_t ‖x̃(t)‖``
steady-state error (m)    time average of ``‖x̃‖`` over the final ``window`` s (default 10 s)
settling time (s)         first time after which ``|‖x̃(t)‖ − target| ≤ band`` for good, with
                          ``band = max(rel · peak, abs_tol)`` (defaults 5 % and 0.01 m) and
                          ``target`` the steady-state error; ``nan`` unless the error then
                          stays in the band for at least ``hold`` s (default 5 s) to the end
γ̂ (s, mixed units)        ``sup_{t ≥ T_s} ‖x̃(t)‖ / sup_t ‖u0(t)‖`` with
                          ``‖u0‖ = sqrt(v0² + ω0²)`` (m/s and rad/s as plain SI numbers) and
                          ``T_s = max(settling time, 10 s)`` (10 s if it never settles);
                          ``nan`` if ``sup ‖u0‖ = 0`` (a stopped leader) or no sample has
                          ``t ≥ T_s``
decay rate λ (1/s)        slope of a least-squares fit ``log(‖x̃‖ − offset) ≈ a − λ t`` over the
                          transient: from the peak until the excess first falls to the band;
                          ``nan`` with fewer than 5 samples or less than 0.5 s to fit, and
                          (in :func:`episode_metrics`) if the error never settles
collisions                samples in contact (any follower) and whether there was any
minimum separation (m)    smallest centre distance between any two robots
control effort (—)        mean over followers and steps of ``(v/v_max)² + (ω/ω_max)²`` of the
                          commands after clipping to the action box (0 … 2)
time saturated (—)        share of follower-steps whose wheels hit their speed limit (0 … 1)
========================= ==================================================================

The settling time measures when the error reaches its final level, which is
not zero when the leader moves (LFS: the error settles in a ball whose radius
grows with ``sup ‖u0‖``). A follower that never moves "settles" at once, to a
large error: read it with the steady-state error. :func:`episode_metrics`
computes all of them from a recorded episode.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from formation_env.robot import wheel_speeds
from formation_env.validation import integer

#: relative part of the settling band: a share of the peak error
BAND_REL = 0.05
#: absolute floor of the settling band (m)
BAND_ABS = 0.01
#: length of the final window of the steady-state error (s)
STEADY_WINDOW = 10.0
#: shortest time (s) the error must stay in the band, up to the end, to count as settled
SETTLE_HOLD = 5.0
#: earliest start of the steady state for γ̂ (s)
MIN_STEADY_START = 10.0
#: fewest samples and shortest span (s) a decay-rate fit needs
MIN_FIT_POINTS = 5
MIN_FIT_DURATION = 0.5

NORMS = ("l2", "max")

#: keys of :func:`episode_metrics`: (key, unit, description)
METRICS: tuple[tuple[str, str, str], ...] = (
    ("mean_error", "m", "time average of the formation error ‖x̃‖"),
    ("peak_error", "m", "largest formation error"),
    ("steady_error", "m", "time average of ‖x̃‖ over the final window"),
    ("settling_time", "s", "first time after which ‖x̃‖ stays within the band of its steady level"),
    ("gamma_hat", "s", "sup of ‖x̃‖ after T_s over sup ‖u0‖ (estimated asymptotic LFS gain)"),
    ("decay_rate", "1/s", "λ of log(‖x̃‖ − steady) ≈ a − λ t over the transient"),
    ("collision_steps", "", "samples with a follower in contact"),
    ("collided", "", "any contact"),
    ("min_separation", "m", "smallest centre distance between two robots"),
    ("effort", "", "mean (v/v_max)² + (ω/ω_max)² of the clipped commands"),
    ("time_saturated", "", "share of follower-steps with saturated wheels"),
)


# --- validation ------------------------------------------------------------------------------
def _times(t: Any) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"t must have shape (T,) with T ≥ 1, got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t contains NaN or infinite values")
    if np.any(np.diff(t) < 0.0):
        raise ValueError("t must be non-decreasing")
    return t


def _signal(name: str, x: Any, size: int | None = None) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"{name} must have shape (T,) with T ≥ 1, got {x.shape}")
    if size is not None and x.size != size:
        raise ValueError(f"{name} has {x.size} samples, t has {size}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if np.any(x < 0.0):
        raise ValueError(f"{name} must be non-negative (it is a norm), got a minimum of {x.min()}")
    return x


def _pair(t: Any, e: Any) -> tuple[np.ndarray, np.ndarray]:
    t = _times(t)
    return t, _signal("error", e, t.size)


def _non_negative(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"{name} must be finite and ≥ 0, got {value!r}")
    return value


def _positive(name: str, value: Any) -> float:
    value = _non_negative(name, value)
    if value == 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


# --- formation error -----------------------------------------------------------------------------
def error_norm(local_error: Any, norm: str = "l2") -> np.ndarray:
    """``‖x̃(t)‖`` (m) from the ``(T, F)`` local errors of ``F`` followers (m).

    ``norm="l2"`` (default): ``sqrt(Σ_k e_k²)``, the norm of the stacked error
    vector; ``norm="max"``: ``max_k e_k``. Returns shape ``(T,)``.
    """
    if norm not in NORMS:
        raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
    e = np.asarray(local_error, dtype=np.float64)
    if e.ndim != 2 or e.shape[0] == 0 or e.shape[1] == 0:
        raise ValueError(f"local_error must have shape (T, F) with T, F ≥ 1, got {e.shape}")
    if not np.all(np.isfinite(e)):
        raise ValueError("local_error contains NaN or infinite values")
    if np.any(e < 0.0):
        raise ValueError("local_error must be non-negative (distances)")
    return np.sqrt(np.sum(e * e, axis=1)) if norm == "l2" else e.max(axis=1)


def _time_average(t: np.ndarray, x: np.ndarray) -> float:
    span = float(t[-1] - t[0])
    if x.size == 1 or span == 0.0:
        return float(x.mean())
    return float(np.sum(0.5 * (x[1:] + x[:-1]) * np.diff(t)) / span)


def mean_error(t: Any, e: Any) -> float:
    """Time average (m) of the error ``e`` (m) over the whole record, by the trapezoidal rule
    (the plain mean when all samples share one time)."""
    t, e = _pair(t, e)
    return _time_average(t, e)


def peak_error(e: Any) -> float:
    """Largest value of the error ``e`` (m)."""
    return float(_signal("error", e).max())


def steady_state_error(t: Any, e: Any, window: float = STEADY_WINDOW) -> float:
    """Time average (m) of ``e`` over the final ``window`` seconds, ``t ≥ t_end − window``
    (the whole record if it is shorter)."""
    t, e = _pair(t, e)
    window = _positive("window", window)
    keep = t >= t[-1] - window
    return _time_average(t[keep], e[keep])


def settling_band(e: Any, rel: float = BAND_REL, abs_tol: float = BAND_ABS) -> float:
    """Half-width (m) of the settling band: ``max(rel · max e, abs_tol)``."""
    e = _signal("error", e)
    return max(_non_negative("rel", rel) * float(e.max()), _non_negative("abs_tol", abs_tol))


def settling_time(
    t: Any,
    e: Any,
    rel: float = BAND_REL,
    abs_tol: float = BAND_ABS,
    target: float | None = None,
    window: float = STEADY_WINDOW,
    hold: float = SETTLE_HOLD,
) -> float:
    """First time (s, on the clock of ``t``) after which ``|e(t) − target| ≤ band`` holds to the end.

    ``band = max(rel · max e, abs_tol)`` (m); ``target`` (m) defaults to the
    steady-state error over the final ``window`` s (:func:`steady_state_error`);
    pass ``target=0`` to measure settling to zero. The entry into the band is
    interpolated linearly between the last sample outside and the next one.
    Returns ``t[0]`` if the error is within the band throughout, and ``nan`` if
    it is outside at the end or has stayed inside for less than ``hold`` s
    (an error that only passes through its final level is not settled).
    """
    t, e = _pair(t, e)
    band = settling_band(e, rel, abs_tol)
    hold = _non_negative("hold", hold)
    level = steady_state_error(t, e, window) if target is None else _non_negative("target", target)
    deviation = np.abs(e - level)
    outside = np.flatnonzero(deviation > band)
    if outside.size == 0:
        settle = float(t[0])
    else:
        j = int(outside[-1])
        if j == e.size - 1:
            return math.nan
        d0, d1 = deviation[j], deviation[j + 1]
        fraction = (d0 - band) / (d0 - d1) if d0 > d1 else 1.0
        settle = float(t[j] + fraction * (t[j + 1] - t[j]))
    return settle if t[-1] - settle >= hold else math.nan


def input_norm(leader_input: Any) -> np.ndarray:
    """``‖u0(t)‖ = sqrt(v0² + ω0²)`` from the ``(T, 2)`` leader inputs ``(v0 m/s, ω0 rad/s)``,
    the SI numbers added as they are (the env's ``leader_input_sup["norm"]``)."""
    u = np.asarray(leader_input, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 2 or u.shape[0] == 0:
        raise ValueError(f"leader_input must have shape (T, 2) = (v0, ω0) with T ≥ 1, got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError("leader_input contains NaN or infinite values")
    return np.hypot(u[:, 0], u[:, 1])


def steady_start(settle: float, min_start: float = MIN_STEADY_START) -> float:
    """Start ``T_s`` (s) of the steady state: ``max(settle, min_start)``, ``min_start`` if ``settle`` is ``nan``."""
    min_start = _non_negative("min_start", min_start)
    return min_start if math.isnan(settle) else max(float(settle), min_start)


def lfs_gain(
    t: Any,
    e: Any,
    u0_norm: Any,
    settle: float | None = None,
    min_start: float = MIN_STEADY_START,
) -> float:
    """Estimated asymptotic LFS gain ``γ̂ = sup_{t ≥ T_s} ‖x̃(t)‖ / sup_t ‖u0(t)‖``.

    ``e`` is ``‖x̃‖`` (m) and ``u0_norm`` is ``‖u0‖`` (:func:`input_norm`) at the
    times ``t``, or a single number: the supremum of ``‖u0‖`` over the episode.
    ``T_s`` is :func:`steady_start` of ``settle`` (s; default: the
    :func:`settling_time` of ``e``). The unit is m / (SI input norm), i.e.
    seconds for a pure speed input. ``nan`` if ``sup ‖u0‖ = 0`` (the leader
    never moves) or the record ends before ``T_s``.
    """
    t, e = _pair(t, e)
    if np.ndim(u0_norm) == 0:
        u_sup = _non_negative("u0_norm", u0_norm)
    else:
        u_sup = float(_signal("u0_norm", u0_norm, t.size).max())
    if settle is None:
        settle = settling_time(t, e)
    start = steady_start(float(settle), min_start)
    keep = t >= start
    if u_sup == 0.0 or not keep.any():
        return math.nan
    return float(e[keep].max() / u_sup)


def decay_rate(
    t: Any,
    e: Any,
    offset: float = 0.0,
    floor: float | None = None,
    min_points: int = MIN_FIT_POINTS,
    min_duration: float = MIN_FIT_DURATION,
) -> float:
    """Transient decay rate λ (1/s): least-squares fit of ``log(e − offset) ≈ a − λ t``.

    The transient runs from the (first) peak of ``e`` up to, not including, the
    first later sample whose excess ``e − offset`` (m) is at most ``floor`` (m;
    default :func:`settling_band` of ``e``). ``nan`` if that leaves fewer than
    ``min_points`` samples or spans less than ``min_duration`` s. λ > 0 is a
    decay; an exact ``c e^{−λt} + offset`` gives λ exactly.
    """
    t, e = _pair(t, e)
    offset = _non_negative("offset", offset)
    floor = settling_band(e) if floor is None else _non_negative("floor", floor)
    integer("min_points", min_points, minimum=2)
    min_duration = _non_negative("min_duration", min_duration)
    excess = e - offset
    start = int(np.argmax(e))
    below = np.flatnonzero(excess[start:] <= floor)
    stop = start + (int(below[0]) if below.size else e.size - start)
    tt, xx = t[start:stop], excess[start:stop]
    if tt.size < min_points or tt[-1] - tt[0] < min_duration or tt[-1] == tt[0]:
        return math.nan
    slope = np.polyfit(tt - tt[0], np.log(xx), 1)[0]
    return float(-slope)


# --- contacts, effort, saturation ------------------------------------------------------------------
def _flags(name: str, x: Any) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2:
        raise ValueError(f"{name} must have shape (T, F), got {x.shape}")
    if x.dtype != np.bool_:
        if x.dtype.kind not in "iuf" or not np.all(np.isin(x, (0, 1))):
            raise ValueError(f"{name} must hold booleans (or 0/1)")
        x = x.astype(bool)
    return x


def collision_stats(collision: Any) -> tuple[int, bool]:
    """``(samples with any follower in contact, whether there was any)`` from ``(T, F)`` flags."""
    flags = _flags("collision", collision).any(axis=1)
    count = int(flags.sum())
    return count, count > 0


def min_separation(min_center_distance: Any) -> float:
    """Smallest centre distance (m) between two robots, from each follower's ``(T, F)``
    distance to its nearest robot (``infos[agent]["min_center_distance"]``); ``nan`` if empty."""
    d = np.asarray(min_center_distance, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"min_center_distance must have shape (T, F), got {d.shape}")
    if np.any(np.isnan(d)) or np.any(d < 0.0):
        raise ValueError("min_center_distance must be non-negative numbers")
    return float(d.min()) if d.size else math.nan


def control_effort(actions: Any, v_max: float, omega_max: float) -> float:
    """Mean over steps and followers of ``(v/v_max)² + (ω/ω_max)²`` (dimensionless, 0 … 2).

    ``actions`` has shape ``(S, F, 2)``: the commands ``(v m/s, ω rad/s)`` sent at
    ``S`` steps, clipped here to ``±v_max`` (m/s), ``±omega_max`` (rad/s) as the env
    does. ``nan`` for ``S = 0``.
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 2:
        raise ValueError(f"actions must have shape (S, F, 2) = (v, ω), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("actions contain NaN or infinite values")
    v_max, omega_max = _positive("v_max", v_max), _positive("omega_max", omega_max)
    if a.shape[0] == 0 or a.shape[1] == 0:
        return math.nan
    v = np.clip(a[:, :, 0], -v_max, v_max) / v_max
    w = np.clip(a[:, :, 1], -omega_max, omega_max) / omega_max
    return float(np.mean(v * v + w * w))


def saturation_share(saturated: Any) -> float:
    """Share (0 … 1) of the ``(S, F)`` follower-steps whose wheels were saturated; ``nan`` if empty."""
    flags = _flags("saturated", saturated)
    return float(flags.mean()) if flags.size else math.nan


# --- one episode ---------------------------------------------------------------------------------
def episode_metrics(
    record: Any,
    norm: str = "l2",
    rel: float = BAND_REL,
    abs_tol: float = BAND_ABS,
    window: float = STEADY_WINDOW,
    hold: float = SETTLE_HOLD,
    min_start: float = MIN_STEADY_START,
) -> dict[str, Any]:
    """Every metric of the module docstring for one recorded episode, keyed as in :data:`METRICS`.

    ``record`` is a :class:`formation_env.apps.rollout.EpisodeTrace`, an
    :class:`~formation_env.apps.rollout.EpisodeResult` (its ``trace``) or any object with
    ``t`` (T,) s and ``local_error`` (T, F) m, and optionally ``leader_input``
    (T, 2), ``min_center_distance`` (T, F) m, ``collision`` (T, F),
    ``actions`` (T − 1, F, 2) with ``v_max``, ``omega_max``, and ``saturated``
    (T, F), sample 0 being the start. Metrics whose data are missing are ``nan``
    (``collided``: ``None``); e.g. a plain :class:`~formation_env.apps.plotting.EpisodeRecord`
    gives the error metrics only. The decay rate is fitted only if the error
    settles (the transient ends at the settling time at the latest), against the
    steady-state error as ``offset``. Also returned: ``duration`` (s) and the
    steady-state start ``steady_start`` (s) used by γ̂.
    """
    trace = getattr(record, "trace", None)
    if trace is not None:
        record = trace
    t = _times(record.t)
    e = error_norm(record.local_error, norm)
    if e.size != t.size:
        raise ValueError(f"local_error has {e.size} samples, t has {t.size}")
    steady = steady_state_error(t, e, window)
    band = settling_band(e, rel, abs_tol)
    settle = settling_time(t, e, rel, abs_tol, window=window, hold=hold)
    out: dict[str, Any] = {
        "duration": float(t[-1] - t[0]),
        "mean_error": mean_error(t, e),
        "peak_error": float(e.max()),
        "steady_error": steady,
        "settling_time": settle,
        "steady_start": steady_start(settle, min_start),
        "gamma_hat": math.nan,
        "decay_rate": math.nan if math.isnan(settle) else decay_rate(t, e, offset=steady, floor=band),
        "collision_steps": math.nan,
        "collided": None,
        "min_separation": math.nan,
        "effort": math.nan,
        "time_saturated": math.nan,
    }
    u0 = getattr(record, "leader_input", None)
    if u0 is not None:
        out["gamma_hat"] = lfs_gain(t, e, input_norm(u0), settle, min_start)
    collision = getattr(record, "collision", None)
    if collision is not None:
        out["collision_steps"], out["collided"] = collision_stats(collision)
    distance = getattr(record, "min_center_distance", None)
    if distance is not None:
        out["min_separation"] = min_separation(distance)
    actions = getattr(record, "actions", None)
    if actions is not None:
        out["effort"] = control_effort(actions, record.v_max, record.omega_max)
    saturated = getattr(record, "saturated", None)
    if saturated is not None:
        out["time_saturated"] = saturation_share(np.asarray(saturated)[1:])
    return out


def wheel_sign_changes(actions: Any, wheel_base: float, dt: float) -> float:
    """Wheel-command sign changes per second (1/s) over commands ``(S, F, 2)`` (``v`` m/s,
    ``ω`` rad/s of ``F`` followers at ``S`` steps of ``dt`` s): how often a wheel's commanded rim
    speed (:func:`formation_env.robot.wheel_speeds`, ``wheel_base`` m) reverses from one step to
    the next, summed over followers and wheels, divided by the span ``S·dt``: the chattering of a
    controller at rest. ``nan`` for ``S = 0``."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 2:
        raise ValueError(f"actions must have shape (S, F, 2) = (v, ω), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("actions contain NaN or infinite values")
    wheel_base, dt = _positive("wheel_base", wheel_base), _positive("dt", dt)
    if a.shape[0] == 0:
        return math.nan
    signs = np.sign(np.stack(wheel_speeds(a[..., 0], a[..., 1], wheel_base), axis=-1))
    return int(np.sum(signs[1:] * signs[:-1] < 0)) / (a.shape[0] * dt)
