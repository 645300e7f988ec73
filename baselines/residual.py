"""The residual follower: the navigation function's command plus a bounded, gated learned correction
(the structure and its justification: ``docs/residual.md``).

For every follower, at every step::

    u = sat(u_NF + δ),     δ = g · δ_max ⊙ clip(MLP(f), −1, 1)                          (R1)

* ``u_NF`` is the command of :class:`baselines.nf_policy.NavigationFunctionPolicy` (its options,
  its switching, recovery and dead-band state, on the same observation);
* ``f`` are the features of :func:`features` (the 16-entry observation, ``u_NF``, the gate and the
  parents' estimated velocities);
* ``δ_max`` (m/s, rad/s) bounds the correction; ``sat`` scales ``(v, ω)`` by one common factor
  into the robot's limits (§6 of ``docs/navigation-function.md``);
* ``g ∈ [0, 1]`` is the **motion gate**: 0 when the parents are at rest, so that there the
  closed loop is exactly the navigation function's, with its convergence proof (§12).

The gate is built from what the follower observes and what it commanded, nothing else
(:class:`MotionGate`): the follower dead-reckons its own pose from its own last commands through
the robot's drive model (the same saturation, dead band and motor lag as the env,
:func:`formation_env.robot.drive_step_array`, integrated on exact arcs), places each observed
parent (its reference point and heading, delayed by the env's ``latency``) in that odometry
frame, and fits a least-squares line over the last ``window`` samples. A parent at rest is a
fixed point of that frame, so its fitted velocity is only noise (exactly 0 without noise, up to
rounding, in the kinematic world). With ``σ_p`` (m) and ``σ_h`` (rad) the env's pose and heading
noise, ``W`` the window and ``Δt`` the control period, the slope of ``W`` samples of noise ``σ``
has the standard deviation ``σ √(12 / (W (W² − 1))) / Δt`` (eq. R3), and the gate opens only
above ``κ`` such standard deviations (eq. R4)::

    m_k = |ṗ_k| + |φ̇_k| ℓ_k                                                               (R2)
    σ_P = √(2 σ_p² + σ_h² (ρ_k² + 2 d²)),   S = √(12 / (W (W² − 1))) / Δt                  (R3)
    τ_k = max(τ_min, κ S (σ_P + √2 σ_h ℓ_k))                                             (R4)
    g  = max_k clip((m_k − τ_k) / τ_k, 0, 1)                                              (R5)

(``ṗ_k``, ``φ̇_k``: parent ``k``'s fitted velocity and turn rate; ``ℓ_k``: the length of its goal
offset, so ``|φ̇_k| ℓ_k`` is how fast a turning parent moves the goal; ``ρ_k``: its observed
distance, along which heading noise becomes position noise; ``d``: the output point's offset.)
With the relay (``GateOptions.relay``, every trained file), a follower parent's motion counts only
as far as that parent's own gate of the previous step is open, the leader's as it is::

    g  = max_k G_k clip((m_k − τ_k) / τ_k, 0, 1),   G_k = 1 (leader), else parent k's g at t − Δt   (R5')

so that with the leader at rest every follower's gate is shut, at any depth: a follower parent
still approaching its own goal is not a moving formation (:func:`relay_rows`, ``docs/residual.md``).
``κ = 6`` makes a false opening at rest a 6σ event (below 1e-7 per step for Gaussian noise);
``τ_min = 0.01 m/s`` covers what dead reckoning misses in pymunk (its substeps, traction).
Before ``window`` samples of an episode the gate is shut. The gate ramps from 0 at ``τ`` to 1 at
``2 τ``, so δ is continuous in the motion estimate.

``ResidualPolicy.for_env(env, path)`` reads a residual policy file
(:func:`baselines.policy_file.check_residual_arrays`); ``policy.batch(obs, fresh)`` acts on
``(num_envs, n_followers, 16)`` observations of the vector env, one state per env × follower.
The batch evaluates the navigation function with the batched twin of the law, grouped by the kind
of follower (:class:`GroupedNF`), from :data:`SCALAR_ROWS` rows on; one env's dict call, and a batch
of fewer rows, with the scalar law (:class:`ScalarNF`), the dict call keeping each follower's
diagnostics. The two are equal within 1e-9 (``tests/test_residual_batch.py``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baselines.barriers import TwoParentGeometry
from baselines.checks import check_agents
from baselines.learned import NumpyMLPPolicy
from baselines.navigation import Gains
from baselines.nf_batch import OneParentRows, TwoParentRows
from baselines.nf_policy import BatchFollowerController, FollowerController, NFOptions, follower_geometry
from baselines.observations import MASK_THRESHOLD, SLOTS, observed_parents
from baselines.policy_file import (
    FORMAT,
    RESIDUAL_FEATURES,
    RESIDUAL_FORMAT,
    PolicyFileError,
    check_residual_arrays,
    mlp_arrays,
    read_policy_arrays,
)
from formation_env.formation import LEADER, FormationSpec
from formation_env.geometry import unicycle_arcs
from formation_env.observation import (
    GOAL,
    HEADING,
    LAST_ACTION,
    MASK,
    MAX_PARENTS,
    OBS_SIZE,
    REF,
    SLOT_SIZE,
    layout_of_size,
)
from formation_env.robot import RobotParams, drive_step_array, lag_factor
from formation_env.validation import integer, number

__all__ = ["DELTA_MAX", "FEATURE_SIZE", "SCALAR_ROWS", "GateOptions", "GroupedNF", "MotionGate", "ResidualCore",
           "ResidualPolicy", "ScalarNF", "feedforward_command", "features", "goal_velocity", "relay_rows"]

#: the feature layout of this module (:func:`features`), as the policy file names it
FEATURES = "residual_v2"
#: entries of :func:`features`: observation, u_NF (2), gate (1), per parent slot (vx, vy, φ̇), and
#: (``residual_v2``) the feedforward u_ff (2) and the gate's threshold τ (1)
FEATURE_SIZE = RESIDUAL_FEATURES[FEATURES]
#: a core of fewer rows evaluates the navigation function with the scalar law, one of more with the
#: batched twin: the twin's cost per call is nearly fixed up to about a hundred rows (measured: the
#: scalar law faster up to 64 rows, the twin 1.2–1.5× faster at 128, ~5× at 2048)
SCALAR_ROWS = 96
#: velocity features are in units of this speed (m/s) and turn rate (rad/s), so they are O(1)
VELOCITY_UNIT = 0.1
TURN_UNIT = 1.0
#: the correction's default bound δ_max (m/s, rad/s), of training runs and of the feedforward-only
#: follower: in v the speed of a goal on the outside of the fastest turn trained on (0.25 m/s
#: leaders; a goal 0.3 m out on a 1 m radius moves 1.3 times as fast as the leader), in ω the turn
#: rate that moves the output point sideways at 0.1 m/s (ṗ_y = d ω, d = 0.04 m)
DELTA_MAX = (0.3, 2.5)


@dataclass(frozen=True)
class GateOptions:
    """The motion gate's constants (see the module docstring, eqs. R3–R5)."""

    window: int = 20  #: samples of the least-squares fit (20 × 0.05 s = 1 s)
    kappa: float = 6.0  #: the threshold in standard deviations of the fitted speed
    floor: float = 0.01  #: τ_min, m/s: the threshold without noise (dead-reckoning error in pymunk)
    #: β: the share of the follower's own motion its dead reckoning may miss (pymunk's joints)
    own: float = 0.05
    #: whether the gated correction carries the goal's estimated velocity (eqs. R6–R8) besides
    #: the learned term; files written before it existed have none (``False``)
    feedforward: bool = False
    #: whether a follower parent's motion opens the gate only as far as that parent's own gate is
    #: open, relayed one period late (eq. R5'): the formation moves only if the leader does, so with
    #: the leader at rest every follower is the navigation function; files written before it
    #: existed have none (``False``)
    relay: bool = False

    def __post_init__(self) -> None:
        integer("gate window (samples)", self.window, minimum=3, maximum=10_000)
        number("gate kappa", self.kappa, positive=True, maximum=100.0)
        number("gate floor (m/s)", self.floor, positive=True, maximum=10.0)
        number("gate own-motion share", self.own, minimum=0.0, maximum=10.0)
        for name in ("feedforward", "relay"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"{name} must be True or False, got {getattr(self, name)!r}")


def slope_weights(window: int) -> np.ndarray:
    """Weights ``w_j`` with ``Σ w_j y_j`` the least-squares slope per sample of ``y_0 … y_{W−1}``."""
    j = np.arange(window, dtype=np.float64)
    centred = j - j.mean()
    return centred / np.dot(centred, centred)


def slope_noise(window: int, dt: float) -> float:
    """``S`` of eq. (R3): the standard deviation (per second) of the fitted slope of ``window``
    samples ``dt`` apart with unit noise."""
    return math.sqrt(12.0 / (window * (window * window - 1.0))) / dt


class MotionGate:
    """The parents' motion as one follower per row sees it, and the gate (module docstring).

    ``rows`` followers; ``robot``, ``dt`` (s), ``latency`` (steps), ``pose_noise`` (m) and
    ``heading_noise`` (rad) are the env's. :meth:`update` takes one observation per row of a
    subset of rows; a row marked by :meth:`restart` starts a new episode with it."""

    def __init__(self, rows: int, robot: RobotParams, dt: float, latency: int = 0, pose_noise: float = 0.0,
                 heading_noise: float = 0.0, options: GateOptions | None = None, substep: float = 0.0) -> None:
        self.rows = integer("rows", rows, minimum=1)
        #: s: the world moves a body along its previous velocity for this long before the new one
        #: acts (pymunk: one physics substep, ``dt / physics_substeps``; 0 in the kinematic world)
        self.substep = number("substep (s)", substep, minimum=0.0, maximum=dt)
        self.robot, self.dt = robot, number("dt (s)", dt, positive=True)
        self.latency = integer("latency", latency, minimum=0)
        self.pose_noise = number("pose_noise (m)", pose_noise, minimum=0.0)
        self.heading_noise = number("heading_noise (rad)", heading_noise, minimum=0.0)
        self.options = options or GateOptions()
        self.alpha = lag_factor(robot, dt)
        self.weights = slope_weights(self.options.window)
        self.noise = slope_noise(self.options.window, dt)
        W = self.options.window
        self.right = np.zeros(rows)
        self.left = np.zeros(rows)
        self.body = np.zeros((rows, 2))  #: the body velocity (v, ω) of the last step
        self.pose = np.zeros((rows, 3))  #: dead-reckoned (x, y, θ) of the centre, odometry frame
        self.ring = np.zeros((rows, self.latency + 1, 3))  #: the last latency + 1 poses, oldest first
        self.samples = np.zeros((rows, W, MAX_PARENTS, 3))  #: (x, y, φ) of each parent, oldest first
        #: |v|, |ω| of the follower's own dead-reckoned motion, oldest first (window last: the max
        #: over a trailing axis is several times faster than over a middle one)
        self.own = np.zeros((rows, 2, W))
        self._every = np.arange(rows)
        self.count = np.zeros(rows, dtype=np.int64)
        self.started = np.zeros(rows, dtype=bool)

    def restart(self, rows: Any = slice(None)) -> None:
        """The next :meth:`update` of ``rows`` starts an episode (robots at rest, odometry at 0)."""
        self.started[rows] = False

    def update(self, idx: np.ndarray, obs: np.ndarray, relayed: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Advance rows ``idx`` by one observation each (``obs``: ``(len(idx), ≥16)`` float64) and
        return, per row, ``gate`` (R5, or R5' with ``relayed``: ``(len(idx), 2)``, each parent
        slot's relayed gate ``G_k ∈ [0, 1]``, 1 for the leader), ``motion`` (max over parents of
        R2, m/s), ``threshold`` (τ of that parent, m/s) and ``velocity`` ``(n, 2, 3)``: each parent
        slot's fitted ``(vx, vy)`` (m/s, in the follower's delayed frame) and ``φ̇`` (rad/s), zeros
        where no parent or fewer than ``window`` samples."""
        fresh = ~self.started[idx]
        # every row in order (the batch and the training env): the windows shift in place
        whole = len(idx) == self.rows and bool((idx == self._every).all())
        right, left, v_body, w_body, _ = drive_step_array(
            self.robot, self.alpha, self.right[idx], self.left[idx], obs[:, LAST_ACTION], obs[:, LAST_ACTION + 1]
        )
        pose = self.pose[idx]
        x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
        if self.substep > 0.0:  # pymunk: a new velocity acts one substep late (worlds/physics.py)
            body = self.body[idx]
            x, y, th = unicycle_arcs(x, y, th, body[:, 0], body[:, 1], self.substep)
        x, y, th = unicycle_arcs(x, y, th, v_body, w_body, self.dt - self.substep)
        new = np.stack((x, y, th), axis=-1)
        body = np.stack((v_body, w_body), axis=-1)
        # a fresh row: wheels at rest, odometry at its origin, the past filled with it
        right[fresh], left[fresh], new[fresh], body[fresh] = 0.0, 0.0, 0.0, 0.0
        self.right[idx], self.left[idx], self.pose[idx], self.body[idx] = right, left, new, body
        ring = self.ring[idx]
        ring[:, :-1] = ring[:, 1:]
        ring[:, -1] = new
        ring[fresh] = new[fresh][:, None, :]
        self.ring[idx] = ring
        xd, yd, td = ring[:, 0, 0], ring[:, 0, 1], ring[:, 0, 2]  # the pose the observation was taken at
        cos, sin = np.cos(td), np.sin(td)
        d = self.robot.d
        px, py = xd + d * cos, yd + d * sin  # the output point
        points = np.empty((len(idx), MAX_PARENTS, 3))
        for k in range(MAX_PARENTS):
            base = k * SLOT_SIZE
            rx, ry = obs[:, base + REF], obs[:, base + REF + 1]
            points[:, k, 0] = px + cos * rx - sin * ry
            points[:, k, 1] = py + sin * rx + cos * ry
            points[:, k, 2] = td + np.arctan2(obs[:, base + HEADING + 1], obs[:, base + HEADING])
        samples = self.samples if whole else self.samples[idx]
        last = samples[:, -1, :, 2]
        unwrapped = last + np.remainder(points[:, :, 2] - last + math.pi, 2.0 * math.pi) - math.pi
        points[:, :, 2] = np.where(fresh[:, None], points[:, :, 2], unwrapped)
        samples[:, :-1] = samples[:, 1:]
        samples[:, -1] = points
        own = self.own if whole else self.own[idx]
        own[:, :, :-1] = own[:, :, 1:]
        own[:, 0, -1], own[:, 1, -1] = np.abs(body[:, 0]), np.abs(body[:, 1])
        own[fresh] = 0.0
        if not whole:
            self.samples[idx], self.own[idx] = samples, own
        count = np.where(fresh, 1, np.minimum(self.count[idx] + 1, self.options.window))
        self.count[idx] = count
        self.started[idx] = True
        out = self._estimate(samples, count, obs, cos, sin, own.max(axis=-1), relayed)
        out["turn"] = ring[:, -1, 2] - td  # own rotation since the observation was taken (rad)
        if self.options.feedforward:
            out["feedforward"] = feedforward_command(obs, out["velocity"], out["turn"], self.lag, d)
        else:
            out["feedforward"] = np.zeros((len(idx), 2))
        return out

    @property
    def lag(self) -> float:
        """s: how old the fitted velocities are, ``((W − 1) / 2 + latency) Δt`` (eq. R7): a
        least-squares slope is the velocity at its window's centre, and the window ends at the
        observation, ``latency`` steps old."""
        return ((self.options.window - 1) / 2.0 + self.latency) * self.dt

    def _estimate(self, samples: np.ndarray, count: np.ndarray, obs: np.ndarray, cos: np.ndarray,
                  sin: np.ndarray, own: np.ndarray, relayed: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Eqs. (R2)–(R5), or (R5') with the parents' ``relayed`` gates, from the rows' samples."""
        full = count >= self.options.window
        rate = np.einsum("w,nwkc->nkc", self.weights, samples) / self.dt  # (n, parents, [vx, vy, φ̇])
        masks = np.stack([obs[:, k * SLOT_SIZE + MASK] > 0.5 for k in range(MAX_PARENTS)], axis=-1) & full[:, None]
        rate[~masks] = 0.0
        goal = np.hypot(*[np.stack([obs[:, k * SLOT_SIZE + GOAL + c] for k in range(MAX_PARENTS)], -1)
                          for c in (0, 1)])
        reach = np.hypot(*[np.stack([obs[:, k * SLOT_SIZE + REF + c] for k in range(MAX_PARENTS)], -1)
                           for c in (0, 1)])
        motion = np.hypot(rate[..., 0], rate[..., 1]) + np.abs(rate[..., 2]) * goal  # (R2)
        sp, sh, d = self.pose_noise, self.heading_noise, self.robot.d
        sigma = np.sqrt(2.0 * sp * sp + sh * sh * (reach * reach + 2.0 * d * d))  # (R3)
        o = self.options
        tau = np.maximum(o.floor, o.kappa * self.noise * (sigma + math.sqrt(2.0) * sh * goal))  # (R4)
        tau = tau + o.own * (own[:, None, 0] + own[:, None, 1] * reach)  # (R4'): dead reckoning's error
        opening = np.where(masks, np.clip((motion - tau) / tau, 0.0, 1.0), 0.0)  # (R5), per parent
        if relayed is not None:
            opening = opening * relayed  # (R5'): a follower parent's motion counts as far as its goal moves
        worst = np.argmax(np.where(masks, motion / tau, -1.0), axis=1)
        rows = np.arange(len(obs))
        velocity = rate.copy()
        vx, vy = rate[..., 0], rate[..., 1]
        velocity[..., 0] = cos[:, None] * vx + sin[:, None] * vy  # into the follower's (delayed) frame
        velocity[..., 1] = -sin[:, None] * vx + cos[:, None] * vy
        return {
            "gate": opening.max(axis=1),
            "motion": np.where(full, motion[rows, worst], 0.0),
            "threshold": tau[rows, worst],
            "velocity": velocity,
        }


def goal_velocity(obs: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The velocity (m/s) of the follower's goal and the rate (rad/s) at which its frame turns, in the
    follower's frame at the observation, from each observed parent ``k``'s fitted velocity ``ṙ_k``
    and turn rate ``φ̇_k`` (``velocity``, ``(n, slots, 3)``, as :meth:`MotionGate.update` returns it).

    One parent: the goal is fixed in the parent's frame (the l–ψ chart), at the offset seen from
    the follower ``o = R(φ_1 − θ) goal_1``::

        ġ = ṙ_1 + φ̇_1 J o,     J (x, y) = (−y, x),     turning at φ̇_1                     (R6)

    Two parents: the goal is fixed by the parents' positions alone (the l–l chart: its distances to
    both), so it moves with the segment between them, whatever their headings do. In complex
    numbers, with the goal offsets ``z_k = goal_k`` (one common frame) ``g − r_1 = m (r_2 − r_1)``,
    ``m = z_1 / (z_1 − z_2)``, and::

        ġ = ṙ_1 + m (ṙ_2 − ṙ_1),     turning at Im((ṙ_2 − ṙ_1) / (r_2 − r_1))              (R6')

    (a parent that spins on the spot to turn does not swing a two-parent goal). For a formation
    moving rigidly both give the goal's true velocity. Returns ``(ġx, ġy, rate)``, each ``(n,)``."""
    c, s = obs[:, HEADING], obs[:, HEADING + 1]
    gx1, gy1 = obs[:, GOAL], obs[:, GOAL + 1]
    ox, oy = c * gx1 - s * gy1, s * gx1 + c * gy1
    w1 = velocity[:, 0, 2]
    one = (velocity[:, 0, 0] - w1 * oy) + 1j * (velocity[:, 0, 1] + w1 * ox)  # (R6)
    two = obs[:, SLOT_SIZE + MASK] > 0.5
    gx, gy, rate = one.real.copy(), one.imag.copy(), w1.copy()
    if two.any():
        o = obs[two]
        z1 = o[:, GOAL] + 1j * o[:, GOAL + 1]
        z2 = o[:, SLOT_SIZE + GOAL] + 1j * o[:, SLOT_SIZE + GOAL + 1]
        v1 = velocity[two, 0, 0] + 1j * velocity[two, 0, 1]
        dv = velocity[two, 1, 0] + 1j * velocity[two, 1, 1] - v1
        dr = (o[:, SLOT_SIZE + REF] - o[:, REF]) + 1j * (o[:, SLOT_SIZE + REF + 1] - o[:, REF + 1])
        dz = z1 - z2
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.where(np.abs(dz) > 0.0, z1 / np.where(np.abs(dz) > 0.0, dz, 1.0), 0.0)
            turn = np.where(np.abs(dr) > 1e-9, (dv / np.where(np.abs(dr) > 1e-9, dr, 1.0)).imag, 0.0)
        g = v1 + m * dv  # (R6')
        gx[two], gy[two], rate[two] = g.real, g.imag, turn
    return gx, gy, rate


def feedforward_command(obs: np.ndarray, velocity: np.ndarray, turn: np.ndarray, lag: float,
                        d: float) -> np.ndarray:
    """The command ``(v, ω)`` (m/s, rad/s, ``(n, 2)``) that moves the follower's output point with
    its goal: ``ġ`` of :func:`goal_velocity`, turned forward by what the goal's frame turned (its
    turning rate ``ω_g`` of R6/R6') during the estimate's age ``lag`` (s) and back by the follower's
    own rotation ``turn`` (rad) since the observation, into the follower's present frame::

        ġ' = R(ω_g lag − turn) ġ                                                         (R7)
        u_ff = (ġ'_x, ġ'_y / d)          (the output point moves as ṗ = (v, d ω))          (R8)
    """
    gx, gy, rate = goal_velocity(obs, velocity)
    angle = rate * lag - turn
    c, s = np.cos(angle), np.sin(angle)
    out = np.empty((len(obs), 2))
    out[:, 0] = c * gx - s * gy
    out[:, 1] = (s * gx + c * gy) / d
    return out


def features(obs: np.ndarray, u_nf: np.ndarray, gate: np.ndarray, velocity: np.ndarray,
             v_max: float, omega_max: float, layout: str = FEATURES, feedforward: np.ndarray | None = None,
             threshold: np.ndarray | None = None) -> np.ndarray:
    """The learned correction's input, ``(n, size)`` float64 (``size`` of the ``layout``): the
    16-entry observation, ``u_NF`` as shares of ``(v_max, ω_max)``, the gate, per parent slot its
    velocity in units of :data:`VELOCITY_UNIT` and turn rate in units of :data:`TURN_UNIT`
    (``residual_v1``: 25 entries), then the feedforward ``u_ff`` as shares of ``(v_max, ω_max)``
    and the gate's threshold ``τ`` in units of :data:`VELOCITY_UNIT` (``residual_v2``: 28). ``τ``
    tells the correction how noisy its motion estimate is (eq. R4: it grows with the env's pose and
    heading noise), so that one policy can trust the feedforward where the estimate is clean and
    temper it where it is not."""
    n = len(obs)
    out = np.empty((n, RESIDUAL_FEATURES[layout]))
    out[:, :OBS_SIZE] = obs[:, :OBS_SIZE]
    out[:, OBS_SIZE] = u_nf[:, 0] / v_max
    out[:, OBS_SIZE + 1] = u_nf[:, 1] / omega_max
    out[:, OBS_SIZE + 2] = gate
    scaled = velocity / np.array([VELOCITY_UNIT, VELOCITY_UNIT, TURN_UNIT])
    end = RESIDUAL_FEATURES["residual_v1"]
    out[:, OBS_SIZE + 3:end] = scaled.reshape(n, -1)
    if layout == "residual_v2":
        if feedforward is None or threshold is None:
            raise ValueError("the residual_v2 features need the feedforward and the threshold")
        out[:, end] = feedforward[:, 0] / v_max
        out[:, end + 1] = feedforward[:, 1] / omega_max
        out[:, end + 2] = threshold / VELOCITY_UNIT
    return out


class ScalarNF:
    """The navigation function of every row through its own scalar
    :class:`~baselines.nf_policy.FollowerController` (the reference law), with each row's
    :class:`~baselines.nf_policy.Diagnostics`: what one env's :meth:`ResidualPolicy.__call__`
    uses (on a handful of rows the scalar law is about 20× faster than the batched twin)."""

    def __init__(self, members: Sequence[tuple[FormationSpec, int]], robot: RobotParams, options: NFOptions) -> None:
        geometries: dict[tuple[int, int], Any] = {}
        self.controllers: list[FollowerController] = []
        for formation, k in members:
            key = (id(formation), k)
            if key not in geometries:
                geometries[key] = follower_geometry(formation, k, robot, options)
            self.controllers.append(FollowerController(geometries[key], robot, options))
        #: per row, the diagnostics of its last command
        self.diagnostics: list[Any] = [None] * len(self.controllers)

    def restart(self, idx: np.ndarray) -> None:
        for i in idx:
            self.controllers[i].reset()

    def command(self, idx: np.ndarray, obs: np.ndarray, names: Sequence[str], n_parents: Sequence[int],
                parents: Sequence[Any] | None = None) -> np.ndarray:
        """``(v, ω)`` (m/s, rad/s, ``(n, 2)``) of rows ``idx`` on ``obs`` (or their decoded ``parents``)."""
        out = np.empty((len(obs), 2))
        if parents is None:
            parents = [observed_parents(names[i], row, n_parents[i], "parent") for i, row in zip(idx, obs)]
        for j, (i, seen) in enumerate(zip(idx, parents)):
            out[j, 0], out[j, 1], self.diagnostics[i] = self.controllers[i].command(seen)
        return out


@dataclass
class _Group:
    """The rows of one kind of follower (:class:`GroupedNF`) and their batched controller."""

    rows: np.ndarray  #: the core's rows, in the controller's order
    n_parents: int
    controller: BatchFollowerController


class GroupedNF:
    """The navigation function of every row through the batched twin
    (:class:`~baselines.nf_policy.BatchFollowerController`, equal to the scalar law within 1e-9),
    the rows grouped by the kind of their follower's functions: one parent or two, and whether the
    first parent is the leader. The chart constants are per row, so the rows of every formation and
    follower of one kind share one controller, each row with its own switching state; a call on a
    subset of the rows acts on that subset alone (:meth:`BatchFollowerController.take`). What
    :meth:`ResidualPolicy.batch` and the training env use; it keeps no per-row diagnostics."""

    def __init__(self, members: Sequence[tuple[FormationSpec, int]], robot: RobotParams, options: NFOptions) -> None:
        geometries: dict[tuple[int, int], Any] = {}
        kinds: dict[tuple[bool, bool], list[int]] = {}
        per_row = []
        for i, (formation, k) in enumerate(members):
            key = (id(formation), k)
            if key not in geometries:
                geometries[key] = follower_geometry(formation, k, robot, options)
            per_row.append(geometries[key])
            kind = (isinstance(geometries[key], TwoParentGeometry), formation.parents(k)[0] == LEADER)
            kinds.setdefault(kind, []).append(i)
        self.rows = len(members)
        self.groups: list[_Group] = []
        self.group_of = np.empty(self.rows, dtype=np.intp)  #: each row's group
        self.local = np.empty(self.rows, dtype=np.intp)  #: each row's place in its group's controller
        for (two, leader_first), rows in kinds.items():
            fields = TwoParentRows._fields if two else OneParentRows._fields
            constants = (TwoParentRows if two else OneParentRows)(
                *(np.array([float(getattr(per_row[i], name)) for i in rows]) for name in fields))
            self.group_of[rows] = len(self.groups)
            self.local[rows] = np.arange(len(rows))
            controller = BatchFollowerController(constants, robot, options, leader_first)
            self.groups.append(_Group(np.array(rows, dtype=np.intp), 2 if two else 1, controller))

    def restart(self, idx: np.ndarray) -> None:
        for g, group in enumerate(self.groups):
            mine = idx[self.group_of[idx] == g]
            if mine.size:
                fresh = np.zeros(len(group.rows), dtype=bool)
                fresh[self.local[mine]] = True
                group.controller.reset(fresh)

    def command(self, idx: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(v, ω)`` (m/s, rad/s, ``(n, 2)``) of rows ``idx`` (distinct) on ``obs``."""
        out = np.empty((len(obs), 2))
        whole = len(idx) == self.rows and bool((idx == np.arange(self.rows)).all())
        if not whole:
            place = np.full(self.rows, -1, dtype=np.intp)
            place[idx] = np.arange(len(idx))
        for group in self.groups:
            controller, local = group.controller, None
            if whole:
                at = group.rows
            else:
                at = place[group.rows]
                local = np.flatnonzero(at >= 0)
                if local.size == 0:
                    continue
                if local.size == len(at):
                    local = None
                else:
                    at = at[local]
                    controller = controller.take(local)
            seen = obs[at]
            parents = [tuple(seen[:, base + offset] for offset in (REF, REF + 1, HEADING, HEADING + 1))
                       for base in SLOTS[: group.n_parents]]
            out[at] = controller.command(parents).command
            if local is not None:
                group.controller.put(local, controller)
        return out


def saturate_scale(v: np.ndarray, w: np.ndarray, v_max: float, omega_max: float) -> tuple[np.ndarray, np.ndarray]:
    """``sat`` of eq. (R1): ``(v, ω)`` scaled by one factor ``min(1, v_max/|v|, ω_max/|ω|)``."""
    with np.errstate(divide="ignore"):
        factor = np.minimum(1.0, np.minimum(np.where(v != 0, v_max / np.abs(v), np.inf),
                                            np.where(w != 0, omega_max / np.abs(w), np.inf)))
    return v * factor, w * factor


def nf_options(options: Mapping[str, Any]) -> NFOptions:
    """:class:`NFOptions` from a flat mapping (gains ``k1, k2, ka, kb`` among the options)."""
    options = dict(options)
    gains = {name: options.pop(name) for name in ("k1", "k2", "ka", "kb") if name in options}
    return NFOptions(gains=Gains(**gains), **options)


def flat_nf_options(options: NFOptions) -> dict[str, Any]:
    """The inverse of :func:`nf_options`: a JSON-able flat mapping."""
    out = asdict(options)
    out.update(out.pop("gains"))
    return out


def relay_rows(members: Sequence[tuple[FormationSpec, int]]) -> np.ndarray:
    """For eq. (R5'): per row of ``members`` and parent slot, the row of the parent follower whose
    gate the row reads, ``−1`` where the parent is the leader or the slot is empty. The rows of one
    formation copy must stand together, whole and in follower order, ``(formation, 1) …
    (formation, n)``, as every env × follower layout of this module has them; ``ValueError``
    naming the first row that breaks this."""
    out = np.full((len(members), MAX_PARENTS), -1, dtype=np.intp)

    def holds(j: int, formation: FormationSpec, k: int) -> bool:  # row j is follower k of this formation
        return 0 <= j < len(members) and members[j][1] == k and (members[j][0] is formation
                                                                  or members[j][0] == formation)

    for i, (formation, k) in enumerate(members):
        name = formation.name or "a formation"
        if k > 1 and not holds(i - 1, formation, k - 1):
            raise ValueError(f"row {i} (follower {k} of {name}) does not follow its copy's follower {k - 1}: "
                             "give each copy's followers together, in order")
        if k < formation.n_followers and not holds(i + 1, formation, k + 1):
            raise ValueError(f"row {i} (follower {k} of {name}) ends its copy before follower "
                             f"{formation.n_followers}: give each copy's followers together, in order")
        for slot, parent in enumerate(formation.parents(k)):
            if parent == LEADER:
                continue
            j = i - k + parent  # the parent's row in this copy of the formation
            if not holds(j, formation, parent):
                raise ValueError(
                    f"row {i} (follower {k} of {name}) relays the gate of its parent, follower {parent}, which "
                    f"must be row {j} of the same formation copy: give each copy's followers together, in order")
            out[i, slot] = j
    return out


class ResidualCore:
    """Rows of followers (any mix of formations), each with its NF controller and gate state:
    :meth:`observe` gives ``u_NF``, the gate and the features, :meth:`compose` eq. (R1).

    The navigation function is evaluated by :class:`GroupedNF` (the batched twin, grouped by the
    kind of follower), or with ``scalar=True`` by :class:`ScalarNF` (one scalar controller per row,
    its diagnostics in :attr:`diagnostics`: one env's dict call); ``scalar=None`` (the default)
    takes the scalar law below :data:`SCALAR_ROWS` rows, the twin from there (the vector env's
    batch and the training env). With the relay (``GateOptions.relay``, eq. R5') each row reads
    its follower parents' gates as they stood before this :meth:`observe` (:func:`relay_rows`: the
    rows of one formation copy together and in order), so observe each formation copy in one call
    per period: a copy split over two calls in one period would give a child its parent's gate of
    this period or of the last, by call order. A restarted row, and one passed to :meth:`silence`, relays
    a shut gate."""

    def __init__(self, members: Sequence[tuple[FormationSpec, int]], robot: RobotParams, dt: float,
                 latency: int = 0, pose_noise: float = 0.0, heading_noise: float = 0.0,
                 options: NFOptions | None = None, gate: GateOptions | None = None,
                 delta_max: Sequence[float] = (0.0, 0.0), substep: float = 0.0,
                 scalar: bool | None = None, layout: str = FEATURES) -> None:
        """``members[i] = (formation, k)``: row ``i`` is follower ``k`` (1-based) of ``formation``;
        ``layout`` the features' (:func:`features`)."""
        if scalar is not None and not isinstance(scalar, bool):
            raise TypeError(f"scalar must be True, False or None (by the number of rows), got {scalar!r}")
        if scalar is None:
            scalar = len(members) < SCALAR_ROWS
        if layout not in RESIDUAL_FEATURES:
            raise ValueError(f"unknown feature layout {layout!r}; known: {list(RESIDUAL_FEATURES)}")
        self.layout = layout
        self.options = options or NFOptions()
        self.robot = robot
        self.names = [formation.agents[k - 1] for formation, k in members]
        self.n_parents = [len(formation.parents(k)) for formation, k in members]
        self.rows = len(members)
        self.nf: ScalarNF | GroupedNF = (ScalarNF if scalar else GroupedNF)(members, robot, self.options)
        self.gate = MotionGate(self.rows, robot, dt, latency, pose_noise, heading_noise, gate, substep)
        self.delta_max = np.asarray(delta_max, dtype=np.float64)
        #: eq. (R5'): each row's parent rows (−1: the leader) and every row's gate of its last step
        self.parent_rows = relay_rows(members) if self.gate.options.relay else None
        self.last_gate = np.zeros(self.rows)

    @property
    def diagnostics(self) -> list[Any]:
        """Per row, the NF diagnostics of its last step (``scalar=True``; else ``None``)."""
        return self.nf.diagnostics if isinstance(self.nf, ScalarNF) else [None] * self.rows

    def restart(self, rows: Any = None) -> None:
        """Start a new episode for ``rows`` (default all; row indices or a ``(rows,)`` bool mask):
        NF state and gate state cleared."""
        idx = np.arange(self.rows) if rows is None else self._rows(rows, "restart", distinct=False)
        self.nf.restart(idx)
        self.gate.restart(idx)
        self.last_gate[idx] = 0.0

    def observe(self, idx: np.ndarray, obs: np.ndarray, parents: Sequence[Any] | None = None) -> dict[str, np.ndarray]:
        """One step of rows ``idx`` (distinct) on ``obs`` (float64; ``parents``: the rows' decoded
        parents, if the caller decoded them, read by the scalar evaluation): ``u_nf`` ``(n, 2)``,
        ``gate``, ``motion``, ``threshold``, ``velocity`` and ``features`` ``(n, FEATURE_SIZE)``."""
        idx = self._rows(idx, "observe")
        if isinstance(self.nf, ScalarNF):
            u_nf = self.nf.command(idx, obs, self.names, self.n_parents, parents)
        else:
            u_nf = self.nf.command(idx, obs)
        relayed = None
        if self.parent_rows is not None:  # (R5'): the parents' gates of the previous step; the leader's 1
            parent_rows = self.parent_rows[idx]
            relayed = np.where(parent_rows >= 0, self.last_gate[parent_rows], 1.0)
        out = self.gate.update(idx, obs, relayed)
        self.last_gate[idx] = out["gate"]
        out["u_nf"] = u_nf
        out["features"] = features(obs, u_nf, out["gate"], out["velocity"], self.robot.v_max, self.robot.omega_max,
                                   self.layout, out["feedforward"], out["threshold"])
        return out

    def silence(self, rows: Any) -> None:
        """``rows`` relay a shut gate to their children's next :meth:`observe` (eq. R5'): a
        follower that reported nothing this period (row indices or a ``(rows,)`` bool mask). Their
        children fall back to the navigation function, not to a stale opening."""
        self.last_gate[self._rows(rows, "silence", distinct=False)] = 0.0

    def _rows(self, rows: Any, what: str, distinct: bool = True) -> np.ndarray:
        """``rows`` as row indices: a ``(rows,)`` bool mask or integers in ``[0, rows)`` (distinct
        for ``observe``: each row takes one observation per step); ``ValueError`` otherwise."""
        given = np.asarray(rows)
        if given.dtype == bool:
            if given.shape != (self.rows,):
                raise ValueError(f"{what}: a mask of rows must have shape ({self.rows},), got {given.shape}")
            return np.flatnonzero(given)
        idx = given.reshape(-1)
        if idx.size == 0:
            return np.empty(0, dtype=np.intp)
        if idx.dtype.kind not in "iu" or idx.min() < 0 or idx.max() >= self.rows:
            raise ValueError(f"{what}: rows must be indices in [0, {self.rows}) or a bool mask, got {rows!r}")
        idx = idx.astype(np.intp, copy=False)
        if distinct and idx.size > 1 and np.unique(idx).size != idx.size:
            raise ValueError(f"{what}: rows must be distinct (one observation per row and step), got {rows!r}")
        return idx

    def compose(self, u_nf: np.ndarray, gate: np.ndarray, correction: np.ndarray,
                feedforward: np.ndarray | None = None) -> np.ndarray:
        """Eq. (R1): ``sat(u_NF + g clip(u_ff + δ_max ⊙ clip(a, −1, 1), −δ_max, δ_max))`` for
        corrections ``a`` ``(n, 2)`` and the ``feedforward`` ``u_ff`` of eq. (R8) (``None``: zero, as
        :meth:`MotionGate.update` gives it without the feedforward; the outer clip then changes
        nothing); a row with ``g = 0`` is ``u_NF`` exactly (not even saturated again)."""
        u = np.array(u_nf, dtype=np.float64)
        open_ = gate > 0.0
        if open_.any():
            delta = self.delta_max * np.clip(correction[open_], -1.0, 1.0)
            if feedforward is not None:
                delta = np.clip(feedforward[open_] + delta, -self.delta_max, self.delta_max)
            delta = gate[open_, None] * delta
            v, w = saturate_scale(u[open_, 0] + delta[:, 0], u[open_, 1] + delta[:, 1],
                                  self.robot.v_max, self.robot.omega_max)
            u[open_, 0], u[open_, 1] = v, w
        return u


def world_substep(spec: Any) -> float:
    """How long (s) the env's world keeps moving a body along its previous velocity after a new
    command: one physics substep in pymunk (``worlds/physics.py``), 0 in the kinematic world."""
    return spec.dt / spec.physics_substeps if spec.dynamics == "pymunk" else 0.0


def _parent_layout(size: int) -> bool:
    """Whether ``size`` entries are the paper's layout, ``16 + 3 K`` (``shape="parent"``)."""
    try:
        return layout_of_size(size).shape == "parent"
    except ValueError:
        return False


def _spec(env: Any) -> Any:
    spec = getattr(getattr(env, "unwrapped", env), "spec", None)
    if spec is None or not hasattr(spec, "formation"):
        raise ValueError(f"ResidualPolicy needs a leader_follower env (with a spec), got {type(env).__name__}")
    return spec


class ResidualPolicy:
    """Eq. (R1) for every follower of one env (see the module docstring)."""

    label = "residual"

    def __init__(self, arrays: Mapping[str, Any], formation: FormationSpec, robot: RobotParams, dt: float,
                 latency: int = 0, pose_noise: float = 0.0, heading_noise: float = 0.0,
                 source: str = "", agents: Sequence[str] | None = None, substep: float = 0.0) -> None:
        checked = check_residual_arrays(dict(arrays), source)
        mlp = dict(arrays)
        mlp["format"] = np.str_(FORMAT)
        self.mlp = NumpyMLPPolicy(mlp, source)
        self.source = source
        self.gate_options = GateOptions(checked["gate_window"], checked["gate_kappa"], checked["gate_floor"],
                                        feedforward=checked["gate_feedforward"], relay=checked["gate_relay"])
        options = dict(checked["nf_options"])
        if (pose_noise > 0 or heading_noise > 0) and "ridge_delta" not in checked["nf_options_given"]:
            options["ridge_delta"] = 0.05  # as NavigationFunctionPolicy.for_env does with noise (§5)
        try:
            self.nf_options = nf_options(options)
        except (TypeError, ValueError) as err:
            raise PolicyFileError(f"{source or 'policy arrays'}: key 'nf_json' holds bad options: {err}") from None
        self.delta_max = checked["delta_max"]
        self.layout = checked["features"]
        self.formation, self.robot = formation, robot
        self.env = {"dt": dt, "latency": latency, "pose_noise": pose_noise, "heading_noise": heading_noise,
                    "substep": substep}
        self.agents = list(agents if agents is not None else formation.agents)
        self._rows = {a: i for i, a in enumerate(self.agents)}
        self.core = self._core(1, scalar=True)
        self._batch_core: ResidualCore | None = None
        self._batch_shape: tuple[int, int] | None = None
        self.diagnostics: dict[str, dict[str, Any]] = {}
        self.env_settings: dict[str, Any] = checked["env_settings"]
        self.metadata: dict[str, Any] = checked["metadata"]

    def _core(self, n_envs: int, scalar: bool | None = None) -> ResidualCore:
        """The core of ``n_envs`` envs' followers: the scalar law for the dict call (``scalar``,
        with its diagnostics); for :meth:`batch` by the number of rows (:data:`SCALAR_ROWS`)."""
        members = [(self.formation, k) for _ in range(n_envs) for k in range(1, len(self.agents) + 1)]
        return ResidualCore(members, self.robot, options=self.nf_options, gate=self.gate_options,
                            delta_max=self.delta_max, scalar=scalar, layout=self.layout, **self.env)

    @classmethod
    def load_arrays(cls, path: str | Path) -> dict[str, np.ndarray]:
        return read_policy_arrays(path)

    @classmethod
    def for_env(cls, env: Any, path: str | Path | None = None) -> ResidualPolicy:
        """The residual policy of the file at ``path`` (default: the shipped one,
        ``baselines/trained/residual.npz``) for ``env``'s formation, robot, period, noise and
        latency; :class:`PolicyFileError` for a missing or bad file, ``ValueError`` if the
        navigation function cannot serve the formation."""
        if path is None:
            path = Path(__file__).resolve().parent / "trained" / "residual.npz"
            if not path.is_file():
                raise PolicyFileError(f"no shipped residual policy at {path}; give the path of a residual "
                                      "policy file (formation-env train --algo residual)")
        spec = _spec(env)
        if getattr(spec, "shape", "parent") != "parent":
            raise ValueError(
                f"the residual policy acts on the paper's goals (shape='parent', leader_follower_v0 or "
                f"shape='parent' in v1); this env has shape={spec.shape!r}"
            )
        return cls(read_policy_arrays(path), spec.formation, spec.robot, spec.dt, spec.latency,
                   spec.pose_noise, spec.heading_noise, source=str(path), agents=list(env.possible_agents),
                   substep=world_substep(spec))

    @classmethod
    def feedforward_only(cls, env: Any, delta_max: Sequence[float] = DELTA_MAX) -> ResidualPolicy:
        """The navigation function plus the gated feedforward alone (eqs. R1, R6–R8 with a zero
        learned term): an analytic follower that estimates its goal's velocity from what it
        observes (no privileged state). ``delta_max`` (m/s, rad/s) bounds the feedforward."""
        spec = _spec(env)
        if getattr(spec, "shape", "parent") != "parent":
            raise ValueError(f"nf+ff_est acts on the paper's goals (shape='parent'); this env has shape={spec.shape!r}")
        bound = tuple(number(f"delta_max[{i}]", x, minimum=0.0) for i, x in enumerate(delta_max))
        if len(bound) != 2:
            raise ValueError(f"delta_max must be (v m/s, ω rad/s), got {delta_max!r}")
        policy = cls(zero_correction_arrays(bound), spec.formation, spec.robot, spec.dt, spec.latency,
                     spec.pose_noise, spec.heading_noise, source="nf+ff_est", agents=list(env.possible_agents),
                     substep=world_substep(spec))
        policy.label = "nf+ff_est"
        return policy

    def check_formation(self, formation: FormationSpec, *, allow_other_formation: bool = False) -> None:
        """Any formation the navigation function serves: the correction is bounded and vanishes
        with the parents at rest, so nothing depends on the formation trained on."""

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (call with the env's reset)."""
        self.core.restart()
        self.diagnostics = {}

    def reset_batch(self) -> None:
        """The next :meth:`batch` call starts every env afresh."""
        self._batch_core = None

    def _act(self, core: ResidualCore, idx: np.ndarray, obs: np.ndarray,
             parents: Sequence[Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        seen = core.observe(idx, obs, parents)
        gate = seen["gate"]
        correction = np.zeros((len(idx), 2))
        if (gate > 0).any():
            correction[gate > 0] = self.mlp.normalised_actions(seen["features"][gate > 0])
        return core.compose(seen["u_nf"], gate, correction, seen["feedforward"]), seen

    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """``(v, ω)`` (m/s, rad/s, float32) of every observed follower; ``infos`` is not used."""
        check_agents(self.agents, observations, "the residual policy")
        agents = [a for a in self.agents if a in observations]
        if not agents:
            return {}
        # the law's own checks (shape, finite, masks), naming the follower, before any state changes
        # the paper's layout only (16 + 3 K entries): a leader-frame or any other length is refused
        parents = [observed_parents(a, observations[a], self.core.n_parents[self._rows[a]], shape="parent")
                   for a in agents]
        idx = np.array([self._rows[a] for a in agents], dtype=np.intp)
        obs = np.array([np.asarray(observations[a], dtype=np.float64)[:OBS_SIZE] for a in agents])
        if len(agents) < len(self.agents):  # a follower not observed this period relays a shut gate (R5')
            self.core.silence(np.array([self._rows[a] for a in self.agents if a not in observations], dtype=np.intp))
        u, seen = self._act(self.core, idx, obs, parents)
        out = {}
        for j, a in enumerate(agents):
            out[a] = np.array(u[j], dtype=np.float32)
            self.diagnostics[a] = {
                "gate": float(seen["gate"][j]), "motion": float(seen["motion"][j]),
                "threshold": float(seen["threshold"][j]),
                "delta": (float(u[j, 0] - seen["u_nf"][j, 0]), float(u[j, 1] - seen["u_nf"][j, 1])),
                "feedforward": (float(seen["feedforward"][j, 0]), float(seen["feedforward"][j, 1])),
                "nf": self.core.diagnostics[idx[j]],
            }
        return out

    def batch(self, observations: Any, fresh: Any = None) -> np.ndarray:
        """``(v, ω)`` (m/s, rad/s, float32) ``(num_envs, n_followers, 2)`` for the observations
        ``(num_envs, n_followers, ≥16)`` of a vector env; ``fresh`` ``(num_envs,)`` bool marks the
        envs whose episode starts with these observations (the first call starts all). The
        navigation function runs batched (:class:`GroupedNF`) from :data:`SCALAR_ROWS` follower
        rows on, with the scalar law below; ``diagnostics`` are the dict call's only. ``ValueError``
        naming the env and follower for an observation the dict call refuses (not finite, or masks
        that contradict the formation); nothing is changed then."""
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim != 3 or obs.shape[1] != len(self.agents) or not _parent_layout(obs.shape[2]):
            raise ValueError(f"batch observations must have shape (num_envs, {len(self.agents)}, {OBS_SIZE} + 3 K), "
                             f"got {obs.shape}")
        n_env, n_fol = obs.shape[:2]
        self._check_batch(obs)
        if self._batch_core is None or self._batch_shape != (n_env, n_fol):
            self._batch_core, self._batch_shape = self._core(n_env), (n_env, n_fol)
            start = np.ones(n_env, dtype=bool)
        else:
            start = np.zeros(n_env, dtype=bool) if fresh is None else np.asarray(fresh, dtype=bool)
            if start.shape != (n_env,):
                raise ValueError(f"fresh must be {n_env} booleans (one per env), got shape {start.shape}")
        core = self._batch_core
        rows = obs[:, :, :OBS_SIZE].reshape(n_env * n_fol, OBS_SIZE)
        if start.any():
            core.restart(np.flatnonzero(np.repeat(start, n_fol)))
        u, _ = self._act(core, np.arange(n_env * n_fol), rows)
        return u.astype(np.float32).reshape(n_env, n_fol, 2)

    def _check_batch(self, obs: np.ndarray) -> None:
        """``ValueError`` naming the env and follower for the first row of ``obs`` ``(num_envs,
        n_followers, ≥16)`` that :func:`~baselines.observations.observed_parents` refuses."""
        finite = np.isfinite(obs[:, :, :OBS_SIZE]).all(axis=-1)
        masks = obs[:, :, [base + MASK for base in SLOTS]] > MASK_THRESHOLD
        n_parents = self.core.n_parents
        expected = np.array([[slot < n_parents[k] for slot in range(len(SLOTS))] for k in range(len(self.agents))])
        bad = ~finite | (masks != expected).any(axis=-1)
        if bad.any():
            i, k = np.argwhere(bad)[0]
            agent = self.agents[k]
            try:
                observed_parents(agent, obs[i, k, :OBS_SIZE], n_parents[k], "parent")
            except ValueError as err:
                raise ValueError(f"env {i}: {err}") from None


def residual_file_arrays(mlp_arrays: Mapping[str, Any], *, delta_max: Sequence[float], gate: GateOptions,
                         nf: NFOptions | Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The arrays of a residual policy file from an exported MLP's arrays
    (:func:`baselines.rl.export.actor_arrays` plus the export keys) whose ``action_low/high``
    are ``∓δ_max``: the residual format, the gate's constants and the NF options (JSON)."""
    arrays = dict(mlp_arrays)
    options = flat_nf_options(nf) if isinstance(nf, NFOptions) else dict(nf or {})
    delta = np.asarray(delta_max, dtype=np.float32)
    arrays.update(
        format=np.str_(RESIDUAL_FORMAT), format_version=np.int64(1), features=np.str_(FEATURES),
        obs_size=np.int64(FEATURE_SIZE), history=np.int64(1), action_low=-delta, action_high=delta,
        gate_window=np.int64(gate.window), gate_kappa=np.float64(gate.kappa), gate_floor=np.float64(gate.floor),
        gate_feedforward=np.int64(gate.feedforward), gate_relay=np.int64(gate.relay),
        nf_json=np.str_(json.dumps(options, sort_keys=True)),
    )
    return arrays


def zero_correction_arrays(delta_max: Sequence[float]) -> dict[str, Any]:
    """The arrays of a residual whose learned term is zero everywhere and whose correction is the
    feedforward alone (:meth:`ResidualPolicy.feedforward_only`)."""
    mlp = mlp_arrays([(np.zeros((2, FEATURE_SIZE), np.float32), np.zeros(2, np.float32))], algo="none")
    mlp.update(obs_norm=np.int64(0), env_json=np.str_("{}"), meta_json=np.str_("{}"))
    return residual_file_arrays(mlp, delta_max=delta_max, gate=GateOptions(feedforward=True, relay=True))
