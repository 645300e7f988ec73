"""Many leader–follower formations stepped at once in numpy arrays (kinematic world).

:func:`formation_env.leader_follower_v0.vector_env` builds a :class:`LeaderFollowerVectorEnv`
of ``num_envs`` copies of the single env (the same keywords, ``dynamics="kinematic"``
only). Every array has a leading **env axis** of length ``num_envs``; arrays per
follower then have an **agent axis**, follower ``k`` at index ``k − 1``
(``formation.agents`` order):

====================== ================================ ========================================
returned               shape                            meaning
====================== ================================ ========================================
observations           ``(num_envs, n_followers, m)``   float32, the single env's observation
                                                        (``m = 16 [+ 4] + 3 K``, ``K = neighbours``;
                                                        + 4: the leader frame of ``shape="leader"``)
rewards                ``(num_envs, n_followers)``      float64
terminations           ``(num_envs,)``                  bool; the single env ends every agent
truncations            ``(num_envs,)``                  bool; together (one flag per env)
infos[key]             ``(num_envs, n_followers, ...)`` the single env's infos' figures as arrays;
                                                        ``leader_input (num_envs, 2)``,
                                                        ``time (num_envs,)``
====================== ================================ ========================================

Autoreset: :attr:`gymnasium.vector.AutoresetMode.SAME_STEP`. An env whose episode ends
in a step is reset within that step: ``rewards``, ``terminations`` and ``truncations``
are those of the step that ended it, the observation and the infos' figures those of
the new episode; the last observation is in ``infos["final_obs"]`` and the figures of
the last step in ``infos["final_info"]``, rows marked by ``infos["_final_obs"]``
(``(num_envs,)`` bool). The new episode continues the env's own random stream, as the
single env's ``reset()`` without a seed.

Seeding: ``reset(seed=s)`` seeds env ``i`` with ``s + i``; ``reset(seed=[s_0, …])`` one
seed per env (``None`` entries: from entropy). Env ``i`` then draws exactly what a single
env reset with its seed draws: each env owns the single env's generators (start,
leader program, measurement noise). Noise is drawn per env in blocks of
:func:`noise_block` steps (up to :data:`NOISE_BLOCK`; one generator call per env per block,
the same numbers as one call per step, gathered by index each step in the poses' order);
that per-env call, and drawing the normals themselves, is the cost of matching the single
env. Leader programs run batched without per-env Python (:class:`~formation_env.leaders.BatchedLeader`;
callables excepted). ``tests/test_vector_env.py`` holds every env of the batch equal to a single
kinematic env (within 1e-9) over random configurations, seeds and actions.

Per-env leader programs and starts: ``vector_env(n, leader=[...], init=[...])`` (sequences of
length ``n``; either or both) gives env ``i`` the program ``leader[i]`` and the start ``init[i]``,
each element validated as the single env's keyword (``ValueError`` naming the env); env ``i`` then
draws what a single env built with ``leader[i]``, ``init[i]`` and reset with its seed draws. Envs
handed the same program object (or the same name) share one batched member
(:meth:`~formation_env.leaders.BatchedLeader.per_env`), so a few distinct programs over many envs
cost no per-env Python. ``set_leader_input`` needs one ``"external"`` program for all envs.

With ``shape="leader"`` every env keeps the single env's relay history (``relay_latency`` steps
of every robot's estimate of the leader frame, :func:`formation_env.observation.leader_estimates`),
filled at each env's reset with the reset's estimates.

The math is not copied: observations are :func:`formation_env.observation.observe`,
rewards :func:`formation_env.reward.reward`, the errors and flags the other reference
functions of :mod:`formation_env.reward`, all handed one
:func:`formation_env.geometry.frame_geometry` per frame (headings' cos/sin and reference
points computed once for the true and once for the measured poses), the drive model
:func:`formation_env.robot.drive_step_array`, the world
:class:`formation_env.worlds.batched.BatchedKinematicWorld`. One ``cos``/``sin`` per heading
and step at most: the world's arcs turn the true headings' cos/sin on by angle addition
(trigonometry of the half turn ``ω dt / 2`` only) and the true frame takes them, computed
from ``θ`` again every :data:`HEADING_REFRESH` steps so that rounding cannot build up
(they stay within 1e-13 of ``cos θ``, ``sin θ``); the measured frame's noisy headings get
their own. The latency ring is an index into preallocated slots, the commands a reused
buffer. Units: m, s, rad.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from formation_env.geometry import frame_geometry, last_axis_min
from formation_env.leaders import BatchedLeader, External, LeaderProgram
from formation_env.observation import LEADER_FRAME_SIZE, leader_estimates, observe, parent_velocities
from formation_env.reward import chart_error, global_error, local_error, nearest_distances, outside, reward
from formation_env.robot import drive_step_array, lag_factor
from formation_env.starts import make_start
from formation_env.validation import integer
from formation_env.worlds.batched import BatchedKinematicWorld

#: most steps of measurement noise drawn per env and generator call
NOISE_BLOCK = 256
#: most noise numbers kept drawn ahead (all envs): the block shrinks for large batches to stay
#: within it (8 Mi float64, 64 MiB), down to :data:`MIN_NOISE_BLOCK` steps
NOISE_BUDGET = 1 << 23
#: fewest steps of a noise block
MIN_NOISE_BLOCK = 16
#: most envs in one vector env
MAX_ENVS = 1 << 20
#: steps the true headings' cos/sin are carried by the arcs' angle addition (each step adds its
#: rounding, ~1e-16) before they are computed from θ again
HEADING_REFRESH = 64


class LeaderFollowerVectorEnv:
    """``num_envs`` kinematic leader–follower envs in arrays; see the module docstring."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "name": "leader_follower_v0_vector"}

    def __init__(
        self,
        num_envs: int,
        single: Any,
        leaders: Sequence[LeaderProgram] | None = None,
        inits: Sequence[Any] | None = None,
    ) -> None:
        """``num_envs`` copies of the single env ``single`` (a kinematic
        :class:`~formation_env.leader_follower_v0.LeaderFollowerEnv`, which has validated every
        keyword): use :func:`formation_env.leader_follower_v0.vector_env`. ``leaders``, ``inits``
        (validated by single envs built with them): env ``i``'s own leader program and start
        instead of ``single``'s."""
        num_envs = integer("num_envs", num_envs, minimum=1, maximum=MAX_ENVS)
        if single.spec.dynamics != "kinematic":
            raise ValueError(
                f"vector_env steps the kinematic world only: dynamics must be 'kinematic', got {single.spec.dynamics!r}"
            )
        if single.render_mode is not None:
            raise ValueError(f"vector_env does not render: render_mode must be None, got {single.render_mode!r}")
        self.single_env = single
        self.spec = spec = single.spec
        self.num_envs = n_env = int(num_envs)
        self.init = single.init
        self._inits = list(inits) if inits is not None else [single.init] * n_env
        if len(self._inits) != n_env or (leaders is not None and len(leaders) != n_env):
            raise ValueError(f"leaders and inits must list one entry per env ({n_env})")
        #: each env's leader program (its bounds checked per env)
        self._programs = list(leaders) if leaders is not None else [spec.leader] * n_env
        self.possible_agents = list(single.possible_agents)
        self.n_followers = len(self.possible_agents)
        self.single_observation_space = single.observation_space(self.possible_agents[0])
        self.single_action_space = single.action_space(self.possible_agents[0])
        self.observation_space = _batched_box(self.single_observation_space, (n_env, self.n_followers))
        self.action_space = _batched_box(self.single_action_space, (n_env, self.n_followers))
        self._bound = single._observer.bound
        self._neighbours = single._observer.neighbours
        self._n = n = spec.formation.n_robots
        self._alpha = lag_factor(spec.robot, spec.dt)
        self._world = BatchedKinematicWorld(n_env, n, spec.dt)
        self._leader = BatchedLeader(spec.leader, n_env) if leaders is None else BatchedLeader.per_env(leaders)
        self._v_bound = np.array([program.v_bound for program in self._programs]) + 1e-9
        self._omega_bound = np.array([program.omega_bound for program in self._programs]) + 1e-9
        self._measured = spec.pose_noise > 0 or spec.heading_noise > 0 or spec.latency > 0
        self._noisy = spec.pose_noise > 0 or spec.heading_noise > 0
        self._rngs: list[np.random.Generator | None] = [None] * n_env
        self._noise_rngs: list[np.random.Generator] = [np.random.default_rng(0)] * n_env
        #: steps of noise drawn per env and generator call (:func:`noise_block`)
        self.noise_block = block = noise_block(n_env, n)
        # each env's standard normal draws as its generator gives them: (env, step, x y θ, robot),
        # flat; a step gathers its (x y θ, robot) numbers in the poses' (robot, x y θ) order
        self._noise = np.zeros((n_env if self._noisy else 0, block, 3, n))
        self._noise_flat = self._noise.reshape(-1)
        turn = (np.arange(3)[None, :] * n + np.arange(n)[:, None]).reshape(-1)  # (robot, x y θ) ← (x y θ, robot)
        # per env, where in _noise_flat its block's first step keeps each robot's x, y, θ numbers
        self._numbers = (np.arange(n_env) * (block * 3 * n))[:, None] + turn
        self._scale = np.ascontiguousarray(  # (σ_p, σ_p, σ_θ) for every robot of every env
            np.broadcast_to([spec.pose_noise, spec.pose_noise, spec.heading_noise], (n_env, n, 3))
        )
        self._noise_pos = np.zeros(n_env, dtype=np.intp)
        self._history = np.zeros((spec.latency + 1, n_env, n, 3))  # the latency ring (slot, env, robot, x y θ)
        # cos, sin of every slot's measured headings (slot, cos | sin, env, robot): the measured frame's
        self._seen_heading = np.zeros((spec.latency + 1, 2, n_env, n))
        self._head = 0
        # shape="leader": the relay ring, each robot's estimates of the last relay_latency steps
        self._shape = spec.shape
        self._relaying = spec.shape == "leader" and spec.relay_latency > 0
        self._relay = np.zeros((spec.relay_latency if self._relaying else 0, n_env, n, LEADER_FRAME_SIZE))
        self._relay_head = 0  # the oldest slot: what the children receive now
        self._lim = self.single_action_space.high.astype(float)
        self._commands = np.zeros((n_env, n, 2))  # this step's commands, leader first (reused)
        self._clipped = np.zeros((n_env, n - 1, 2))  # the followers' clipped actions (reused)
        self._high = np.ascontiguousarray(np.broadcast_to(self._lim, self._clipped.shape))  # the box, full size
        self._low = -self._high
        # cos θ, sin θ of the true headings of the last frame: the world's next arcs turn them
        # on (and the frame takes the turned ones) for HEADING_REFRESH steps, then θ's are taken
        self._heading = (np.ones((n_env, n)), np.zeros((n_env, n)))
        self._carried = 0  # steps since the headings' cos/sin were computed from θ
        self._mask = np.broadcast_to(
            np.array([len(spec.formation.parents(k)) == 2 for k in range(1, n)])[:, None]
            | np.array([True, False]), (n_env, n - 1, 2)
        )
        self._started = False
        self._state_zero(np.arange(n_env))

    # --- Gymnasium vector API ----------------------------------------------------------
    def reset(
        self, seed: int | Sequence[int | None] | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every env; see the module docstring for ``seed``. ``options`` is not supported."""
        if options:
            raise ValueError(f"vector_env reset takes no options, got {options!r}")
        seeds = self._seeds(seed)
        envs = np.arange(self.num_envs)
        self._reset_envs(envs, seeds)
        self._started = True
        frame = self._frame(self._world.poses(), self._measure_reset(envs), envs)
        self._relay_reset(envs, frame[5])
        self._obs, self._figures = frame[0], frame[4]
        return frame[0], dict(frame[4])

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Advance every env by one control period under ``actions[num_envs, n_followers, 2]``
        (``(v, ω)`` in m/s, rad/s, clipped to the action box; ``ValueError`` naming the env and
        follower for a non-finite entry, ``ValueError`` for a wrong shape or dtype)."""
        if not self._started:
            raise RuntimeError("step() called before the first reset(): call reset() first")
        commands = self._parse(actions)
        spec = self.spec
        t = self._cycle * spec.dt
        w = self._world
        v0, w0 = self._leader(t, w.array[:, 0])
        self._check_leader(v0, w0, t)
        commands[:, 0, 0], commands[:, 0, 1] = v0, w0
        self._right, self._left, v_body, w_body, self._saturated = drive_step_array(
            spec.robot, self._alpha, self._right, self._left, commands[..., 0], commands[..., 1]
        )
        carry = self._carried < HEADING_REFRESH
        w.step(v_body, w_body, self._heading, self._heading if carry else None)
        self._carried = self._carried + 1 if carry else 0
        if not carry:  # the true headings' cos/sin from θ again
            np.cos(w.theta, out=self._heading[0])
            np.sin(w.theta, out=self._heading[1])
        self._cycle += 1
        self._last, self._body = commands, np.stack((v_body, w_body), axis=-1)
        self._u0 = np.stack((v0, w0), axis=-1)
        poses = w.array  # read only below: the frame's functions return new arrays
        observed = self._measure_step(poses) if self._measured else poses
        obs, rewards, contact, out, figures, estimates = self._frame(
            poses, observed, known=True, received=self._relay_out()
        )
        self._relay_in(estimates)
        terminated = out | (contact if spec.terminate_on_collision else False)
        truncated = (self._cycle >= spec.max_cycles) & ~terminated
        done = terminated | truncated
        infos: dict[str, Any] = dict(figures)
        if done.any():
            envs = np.flatnonzero(done)
            final_obs = np.zeros_like(obs)
            final_obs[envs] = obs[envs]
            final_info = {key: value.copy() for key, value in figures.items()}
            self._reset_envs(envs, [None] * len(envs))
            new = self._frame(w.array[envs], self._measure_reset(envs), envs)
            self._relay_reset(envs, new[5])
            obs[envs] = new[0]  # obs is the frame's own new array
            for key, value in new[4].items():
                infos[key] = infos[key].copy()
                infos[key][envs] = value
            infos.update(final_obs=final_obs, _final_obs=done, final_info=final_info, _final_info=done)
        self._obs, self._figures = obs, infos
        return obs, rewards, terminated, truncated, infos

    def close(self) -> None:
        """Nothing to release (no window, no world resources); kept for the vector API."""

    def set_leader_input(self, v: Any, omega: Any) -> None:
        """Set every env's leader input ``(v0, ω0)`` (m/s, rad/s; scalars or ``(num_envs,)``
        arrays) for the next steps; needs ``leader="external"``. ``ValueError`` as the single
        env's, naming the env, for a value not finite or outside the program's bounds."""
        if self._leader._fixed is not None or not isinstance(self.spec.leader, External):
            leader = self.spec.leader if self._leader._fixed is None else "a program per env"
            raise RuntimeError(
                f"set_leader_input needs leader='external' for every env; this env's leader is {leader!r}"
            )
        self._leader.set_inputs(np.broadcast_to(v, (self.num_envs,)), np.broadcast_to(omega, (self.num_envs,)))

    def poses(self) -> np.ndarray:
        """True poses ``(num_envs, n_robots, 3)`` ``(x, y, θ)`` (m, rad), leader first."""
        return self._world.poses()

    # --- internals -----------------------------------------------------------------------
    def _seeds(self, seed: Any) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, (list, tuple, np.ndarray)):
            seeds: list[Any] = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must list one seed per env ({self.num_envs}), got {len(seeds)}")
            # each None (from entropy) or an integer ≥ 0, ValueError naming the env
            return [None if s is None else integer(f"seed of env {i}", s, minimum=0) for i, s in enumerate(seeds)]
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, (bool, np.bool_)):
            raise ValueError(f"seed must be None, an integer ≥ 0 or a list of {self.num_envs} of them, got {seed!r}")
        first = integer("seed", seed, minimum=0)
        return [first + i for i in range(self.num_envs)]

    def _reset_envs(self, envs: np.ndarray, seeds: Sequence[int | None]) -> None:
        """What the single env's ``reset(seed)`` does, for the envs ``envs``: the same generators,
        the same draws (``leader_follower_v0.LeaderFollowerEnv.reset``)."""
        spec = self.spec
        starts, leader_rngs = [], []
        for i, seed in zip(envs, seeds):
            if seed is not None:
                rng = np.random.default_rng(seed)
            else:
                rng = self._rngs[i] or np.random.default_rng()
            start_rng, leader_rng, noise_rng = (np.random.default_rng(s) for s in rng.integers(0, 2**63, 3))
            starts.append(make_start(self._inits[i], start_rng, spec.formation, spec.robot, spec.arena))
            self._rngs[i], self._noise_rngs[i] = rng, noise_rng
            leader_rngs.append(leader_rng)
        poses = np.array(starts, dtype=float).reshape(len(envs), self._n, 3)
        if spec.arena is not None and (np.abs(poses[..., :2]) > spec.arena).any():
            i = envs[np.flatnonzero((np.abs(poses[..., :2]) > spec.arena).any(axis=(-2, -1)))[0]]
            raise ValueError(f"start of env {i} is outside the arena (half-width {spec.arena} m)")
        self._leader.reset(envs, leader_rngs)
        self._noise_pos[envs] = self.noise_block  # the block is drawn at the first measurement
        self._world.reset(envs, poses)
        self._state_zero(envs)

    def _state_zero(self, envs: np.ndarray) -> None:
        """Wheels at rest, no command yet, cycle 0 (the single env's ``_reset_state``)."""
        n_env, n = self.num_envs, self._n
        if not hasattr(self, "_cycle"):
            self._cycle = np.zeros(n_env, dtype=np.int64)
            self._right, self._left = np.zeros((n_env, n)), np.zeros((n_env, n))
            self._last, self._body = np.zeros((n_env, n, 2)), np.zeros((n_env, n, 2))
            self._saturated = np.zeros((n_env, n), dtype=bool)
            self._u0 = np.zeros((n_env, 2))
        for array in (self._cycle, self._right, self._left, self._last, self._body, self._saturated, self._u0):
            array[envs] = 0

    def _parse(self, actions: Any) -> np.ndarray:
        """``(num_envs, n_robots, 2)`` commands, followers' clipped, slot 0 left for the leader."""
        arr = np.asarray(actions)
        shape = (self.num_envs, self.n_followers, 2)
        if arr.dtype.kind not in "fiu":
            raise ValueError(f"actions must be numeric, got dtype {arr.dtype}")
        if arr.shape != shape:
            raise ValueError(f"actions must have shape {shape} = (num_envs, n_followers, (v, ω)), got {arr.shape}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = ~np.isfinite(arr).all(axis=-1)
            i, k = np.argwhere(bad)[0]
            raise ValueError(f"action of {self.possible_agents[k]} in env {i} is not finite: {tuple(arr[i, k])}")
        clipped = self._clipped
        np.copyto(clipped, arr)  # as float64, then clipped to the box (np.clip without its broadcasting)
        np.minimum(np.maximum(clipped, self._low, out=clipped), self._high, out=clipped)
        commands = self._commands  # the last step's are not needed any more: overwritten in place
        commands[:, 1:] = clipped
        return commands

    def _check_leader(self, v0: np.ndarray, w0: np.ndarray, t: np.ndarray) -> None:
        good = np.abs(v0) <= self._v_bound  # False for NaN: not finite or out of bounds is bad
        good &= np.abs(w0) <= self._omega_bound
        if not good.all():
            i = int(np.flatnonzero(~good)[0])
            raise ValueError(
                f"leader program {self._programs[i]!r} returned ({v0[i]}, {w0[i]}) at t = {t[i]} s in env {i}: "
                "not finite or outside its declared bounds"
            )

    def _measured_poses(
        self, poses: np.ndarray, envs: np.ndarray | None = None, out: np.ndarray | None = None, turns: bool = False
    ) -> np.ndarray | None:
        """Poses as the camera sees them: ``poses + (σ_p, σ_p, σ_θ) · N(0, 1)`` from each env's
        own noise generator (the single env's ``_measure``), for all envs or those in ``envs``;
        written to ``out`` if given. ``turns``: return the heading noise ``σ_θ · N(0, 1)``
        (``None`` without noise) instead of the poses."""
        if not self._noisy:
            if out is None:
                return None if turns else poses
            out[...] = poses
            return None if turns else out
        pos, block, size = self._noise_pos, self.noise_block, 3 * self._n
        if envs is None:  # every env (a step): slices, no gathers of env indices
            if pos.max() >= block:
                self._refill(np.flatnonzero(pos >= block))
            where = np.add(self._numbers, np.multiply(pos, size)[:, None])  # (env, robot · x y θ) indices
            pos += 1
        else:
            empty = envs[pos[envs] >= block]
            if len(empty):
                self._refill(empty)
            where = self._numbers[envs] + pos[envs, None] * size
            pos[envs] += 1
        draws = self._noise_flat.take(where).reshape(poses.shape)  # N(0, 1) in the poses' (robot, x y θ) order
        draws *= self._scale[: len(draws)]  # (σ_p, σ_p, σ_θ) · N(0, 1)
        measured = np.add(poses, draws, out=out)
        return draws[..., 2] if turns else measured

    def _refill(self, envs: np.ndarray) -> None:
        """Draw the next block of the envs ``envs``: one generator call per env gives the numbers
        of ``noise_block`` single-env calls (the generator fills ``out`` in order)."""
        noise, rngs = self._noise, self._noise_rngs
        for i in envs.tolist():
            rngs[i].standard_normal(out=noise[i])  # (step, x y θ, robot), as the single env's calls
        self._noise_pos[envs] = 0

    def _measure_step(self, poses: np.ndarray) -> np.ndarray:
        """This step's measurement into the latency ring; the one ``latency`` steps old out."""
        size = self.spec.latency + 1
        self._head = head = (self._head + 1) % size
        noise = self._measured_poses(poses, out=self._history[head], turns=True)
        self._seen_heading[head] = self._heading  # cos θ, sin θ of the true headings ...
        if noise is not None:  # ... turned by the heading noise ε: cos(θ + ε), sin(θ + ε) (angle addition)
            c, s = self._seen_heading[head]
            cos_e, sin_e = np.cos(noise), np.sin(noise)
            c_new = c * cos_e
            c_new -= s * sin_e
            s *= cos_e
            s += self._heading[0] * sin_e
            c[...] = c_new
        return self._history[(head + 1) % size]

    def _measure_reset(self, envs: np.ndarray) -> np.ndarray:
        """The single env's reset for the envs ``envs``: the ring filled with one measurement,
        then one more appended; returns what they observe, ``(len(envs), n, 3)``."""
        poses = self._world.poses()[envs]
        if not self._measured:
            return poses
        size = self.spec.latency + 1
        self._history[:, envs] = self._measured_poses(poses, envs)
        self._history[self._head, envs] = self._measured_poses(poses, envs)
        theta = self._history[:, envs][..., 2]  # (slot, env, robot)
        ring_cos, ring_sin = self._seen_heading[:, 0], self._seen_heading[:, 1]  # (slot, env, robot) views
        ring_cos[:, envs], ring_sin[:, envs] = np.cos(theta), np.sin(theta)
        return self._history[(self._head + 1) % size, envs]

    # --- the relay of the leader frame (shape="leader"; the single env's _received, _send) ---------
    def _relay_out(self) -> np.ndarray | None:
        """What the children receive now: every robot's estimate of ``relay_latency`` steps ago."""
        return self._relay[self._relay_head] if self._relaying else None

    def _relay_in(self, estimates: np.ndarray | None) -> None:
        """This step's estimates replace the oldest."""
        if self._relaying:
            self._relay[self._relay_head] = estimates
            self._relay_head = (self._relay_head + 1) % len(self._relay)

    def _relay_reset(self, envs: np.ndarray, estimates: np.ndarray | None) -> None:
        """The reset's estimates fill the history of the envs ``envs``."""
        if self._relaying:
            self._relay[:, envs] = estimates

    def _frame(
        self,
        poses: np.ndarray,
        observed: np.ndarray,
        envs: np.ndarray | slice = slice(None),
        known: bool = False,
        received: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
        """Observations, rewards, contact and outside flags, the infos' figures and (``shape="leader"``)
        the robots' estimates of the leader frame of the envs ``envs`` (all by default) from their
        true ``poses`` and ``observed`` ones, ``received`` the relayed estimates (``None``: relayed
        without latency) (the reference functions of :mod:`formation_env.observation` and
        :mod:`formation_env.reward`). ``known`` (a step, all envs): the headings' cos/sin are those
        the step carried (true) and measured (the latency ring's); otherwise computed from the
        poses' ``θ`` and kept."""
        spec = self.spec
        formation, robot, shape = spec.formation, spec.robot, self._shape
        last = self._last[envs]
        # each frame's shared geometry, computed once
        true = frame_geometry(poses, robot.d, self._heading if known else None)
        if observed is poses:
            seen = true
        else:  # the measured headings' cos/sin: the latency ring's slot read out with the poses
            ring = self._seen_heading[(self._head + 1) % len(self._history)] if known else None
            seen = frame_geometry(observed, robot.d, ring)
        if not known:  # for the next step's arcs
            self._heading[0][envs], self._heading[1][envs] = true.cos, true.sin
        estimates = leader_estimates(formation, seen, received) if shape == "leader" else None
        obs = observe(
            formation, seen, last, robot.d, self._bound, self._neighbours, shape, estimates
        ).astype(np.float32)
        errors, nearest = local_error(formation, true, robot.d, shape), nearest_distances(true)
        rewards = reward(formation, true, last, robot, spec.reward, spec.dt, errors=errors, nearest=nearest)
        two_h = 2.0 * robot.body_radius
        contact = last_axis_min(nearest) < two_h
        figures = {
            "local_error": errors,
            "global_error": global_error(formation, true, robot.d),
            "chart_error": chart_error(formation, true, robot.d, shape),
            "min_center_distance": nearest[:, 1:],
            "collision": nearest[:, 1:] < two_h,
            "saturated": self._saturated[envs, 1:].copy(),
            "leader_input": self._u0[envs].copy(),
            "parent_velocities": parent_velocities(formation, self._body[envs]),
            "parent_mask": self._mask[envs],
            "time": self._cycle[envs] * spec.dt,
        }
        return obs, rewards, contact, outside(true, spec.arena), figures, estimates


def noise_block(num_envs: int, n_robots: int) -> int:
    """Steps of noise drawn ahead per env: :data:`NOISE_BLOCK`, fewer where ``num_envs`` envs of
    ``n_robots`` robots would keep more than :data:`NOISE_BUDGET` numbers, at least
    :data:`MIN_NOISE_BLOCK`. Any block gives the same numbers; a longer one fewer generator calls."""
    return max(MIN_NOISE_BLOCK, min(NOISE_BLOCK, NOISE_BUDGET // (3 * n_robots * num_envs)))


def _batched_box(box: spaces.Box, lead: tuple[int, ...]) -> spaces.Box:
    """``box`` with leading dimensions ``lead`` (the env and agent axes)."""
    shape = lead + box.shape
    return spaces.Box(np.broadcast_to(box.low, shape), np.broadcast_to(box.high, shape), dtype=box.dtype)


__all__ = ["LeaderFollowerVectorEnv", "NOISE_BLOCK", "noise_block"]
