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
the same numbers as one call per step) into a ring of slots, the numbers of global step ``g``
of every env in slot ``g mod block`` (each env's block turned to start at the slot of its first
step), so that a step reads one contiguous slice; at a reset the env's two first measurements
are drawn at once and its block from the next step on. That per-env call, and drawing the
normals themselves, is the cost of matching the single env. Leader programs run batched
without per-env Python (:class:`~formation_env.leaders.BatchedLeader`, ``random`` turning its
phases on by angle addition step by step; callables excepted). ``tests/test_vector_env.py``
holds every env of the batch equal to a single kinematic env (within 1e-9; a float32
observation entry within one float32 step, since two float64 values equal to 1e-16 may round to
neighbouring float32 numbers) over random configurations, seeds and actions.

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

The math: observations, rewards, errors and flags are :class:`BatchFrame`, the batched twin of
the reference functions of :mod:`formation_env.observation` and :mod:`formation_env.reward`
(they are the reference; the twin computes the same formulas with the env axis last, so that
every numpy operation is one long contiguous loop, and shares the goals between the errors
and the reward; ``tests/test_vector_env.py`` holds it to them within 1e-12), handed each
frame's geometry once (headings' cos/sin and reference points for the true and for the
measured poses); the relayed leader frame and the neighbour blocks are the references' own.
The drive model is :func:`formation_env.robot.drive_step_array`, the world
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

from formation_env.formation import FormationSpec, parent_table
from formation_env.geometry import frame_geometry, lengths, wrap_angles
from formation_env.leaders import BatchedLeader, External, LeaderProgram
from formation_env.observation import (
    GOAL,
    HEADING,
    LAST_ACTION,
    LEADER_FRAME,
    LEADER_FRAME_SIZE,
    MASK,
    MAX_PARENTS,
    OBS_SIZE,
    REF,
    SLOT_SIZE,
    leader_estimates,
    leader_frame_block,
    neighbour_block,
)
from formation_env.reward import RewardWeights, _pairs
from formation_env.robot import RobotParams, drive_step_array, lag_factor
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
#: most envs whose blocks are drawn into one scratch array at a time (bounds its size)
REFILL_ENVS = 256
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
        self._neighbour_start = single._observer.layout.neighbour_start
        self._batch = BatchFrame(spec.formation, spec.robot, self._bound, spec.shape, spec.reward, spec.dt, spec.arena)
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
        # every env's noise σ · N(0, 1) drawn ahead, (slot, env, robot, x y θ): the numbers of global step
        # g in slot g mod block, so that a step reads one contiguous slice
        self._noise = np.zeros((block if self._noisy else 0, n_env, n, 3))
        # σ_p, σ_p, σ_θ of every number of a block in the draws' order (step, x y θ, robot)
        self._block_scale = np.ascontiguousarray(np.broadcast_to(
            np.array([spec.pose_noise, spec.pose_noise, spec.heading_noise])[:, None], (block, 3, n)
        ))
        self._noise_step = 0  # the global step whose numbers were read last
        self._noise_due = np.zeros(n_env, dtype=np.int64)  # the first global step each env's block lacks
        self._noise_next = 0  # the smallest of _noise_due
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
        v0, w0 = self._leader(t, w.array[:, 0], spec.dt)  # t: the last step's + dt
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
        self._last, self._body = commands, np.stack((v_body, w_body))  # (v | ω, env, robot): contiguous rows
        self._u0 = u0 = np.empty((self.num_envs, 2))  # a new array: the infos' leader_input
        u0[:, 0], u0[:, 1] = v0, w0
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
        self._world.reset(envs, poses)
        self._state_zero(envs)

    def _state_zero(self, envs: np.ndarray) -> None:
        """Wheels at rest, no command yet, cycle 0 (the single env's ``_reset_state``)."""
        n_env, n = self.num_envs, self._n
        if not hasattr(self, "_cycle"):
            self._cycle = np.zeros(n_env, dtype=np.int64)
            self._right, self._left = np.zeros((n_env, n)), np.zeros((n_env, n))
            self._last, self._body = np.zeros((n_env, n, 2)), np.zeros((2, n_env, n))
            self._saturated = np.zeros((n_env, n), dtype=bool)
            self._u0 = np.zeros((n_env, 2))
        for array in (self._cycle, self._right, self._left, self._last, self._saturated, self._u0):
            array[envs] = 0
        self._body[:, envs] = 0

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

    def _step_noise(self) -> np.ndarray:
        """This step's noise ``σ · N(0, 1)`` ``(num_envs, n, 3)`` in the poses' order (m, m, rad; a view
        of the blocks, valid until the next draw): the next numbers of every env's own noise
        generator (the single env's ``_measure``)."""
        self._noise_step = g = self._noise_step + 1
        if self._noise_next <= g:
            self._refill(np.flatnonzero(self._noise_due <= g), g)
        return self._noise[g % self.noise_block]

    def _refill(self, envs: np.ndarray, first: int) -> None:
        """Draw the next blocks of the envs ``envs`` (sorted indices), for the global steps from
        ``first`` on: one generator call per env gives the numbers of ``noise_block`` single-env
        calls (the generator fills ``out`` in order, ``(step, x y θ, robot)``), scaled and turned
        into the blocks' order, step ``first + s`` at slot ``(first + s) mod noise_block``, by
        :data:`REFILL_ENVS` envs at a time (a run of envs as a slice, scattered envs by index)."""
        block, n, rngs = self.noise_block, self._n, self._noise_rngs
        start = first % block
        for lo in range(0, len(envs), REFILL_ENVS):
            part = envs[lo : lo + REFILL_ENVS]
            unit = np.empty((len(part), block, 3, n))
            for m, i in enumerate(part.tolist()):
                rngs[i].standard_normal(out=unit[m])
            np.multiply(unit, self._block_scale, out=unit)  # σ · N(0, 1), in the draws' order
            steps = unit.transpose(1, 0, 3, 2)  # (step, env, robot, x y θ)
            cols = slice(int(part[0]), int(part[-1]) + 1) if part[-1] - part[0] == len(part) - 1 else part
            self._noise[start:, cols] = steps[: block - start]
            self._noise[:start, cols] = steps[block - start :]
        self._noise_due[envs] = first + block
        self._noise_next = int(self._noise_due.min())

    def _reset_noise(self, envs: np.ndarray) -> np.ndarray:
        """The two measurements' noise of the envs' resets, ``σ · N(0, 1)`` ``(2, len(envs), n, 3)``
        in the poses' order, from their new generators, whose next numbers then fill their blocks
        from the next global step on."""
        n = self._n
        unit = np.empty((len(envs), 2, 3, n))  # (env, measurement, x y θ, robot)
        for m, i in enumerate(envs.tolist()):
            self._noise_rngs[i].standard_normal(out=unit[m])
        self._refill(envs, self._noise_step + 1)
        return unit.transpose(1, 0, 3, 2) * self._block_scale[0, :, 0]  # (σ_p, σ_p, σ_θ)

    def _measure_step(self, poses: np.ndarray) -> np.ndarray:
        """This step's measurement into the latency ring; the one ``latency`` steps old out."""
        size = self.spec.latency + 1
        self._head = head = (self._head + 1) % size
        self._seen_heading[head] = self._heading  # cos θ, sin θ of the true headings ...
        if not self._noisy:
            self._history[head] = poses
            return self._history[(head + 1) % size]
        draws = self._step_noise()
        np.add(poses, draws, out=self._history[head])
        noise = draws[..., 2]  # σ_θ · N(0, 1)
        # ... turned by the heading noise ε: cos(θ + ε), sin(θ + ε) (angle addition)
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
        if self._noisy:
            first, second = poses + self._reset_noise(envs)
        else:
            first = second = poses
        self._history[:, envs] = first
        self._history[self._head, envs] = second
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
        without latency): :class:`BatchFrame`, the twin of the reference functions of
        :mod:`formation_env.observation` and :mod:`formation_env.reward`. ``known`` (a step, all
        envs): the headings' cos/sin are those the step carried (true) and measured (the latency
        ring's); otherwise computed from the poses' ``θ`` and kept."""
        spec, frame = self.spec, self._batch
        formation, robot, shape = spec.formation, spec.robot, self._shape
        last = self._last[envs].transpose(2, 1, 0)  # (v | ω, robot, env)
        # each frame's shared geometry, computed once, env axis last
        p, g = frame.geometry(poses, self._heading if known else None)
        if observed is poses:
            p_seen, g_seen, ring = p, g, self._heading if known else None
        else:  # the measured headings' cos/sin: the latency ring's slot read out with the poses
            ring = self._seen_heading[(self._head + 1) % len(self._history)] if known else None
            p_seen, g_seen = frame.geometry(observed, ring)
        if not known:  # for the next step's arcs
            self._heading[0][envs], self._heading[1][envs] = g[0].T, g[1].T
        count = p.shape[-1]
        obs = np.empty((count, self.n_followers, self.single_observation_space.shape[0]), dtype=np.float32)
        obs[..., :OBS_SIZE] = frame.observe(g_seen, last)
        estimates = None
        if shape == "leader" or self._neighbours:  # the references' blocks, on the env-first geometry
            seen = frame_geometry(observed, robot.d, None if ring is None else (ring[0], ring[1]))  # known headings
            if shape == "leader":
                estimates = leader_estimates(formation, seen, received)
                obs[..., LEADER_FRAME : LEADER_FRAME + LEADER_FRAME_SIZE] = leader_frame_block(
                    formation, estimates, self._bound
                )
            if self._neighbours:
                obs[..., self._neighbour_start :] = neighbour_block(seen, self._neighbours, self._bound)
        local_x, local_y, global_x, global_y = frame.goals(p, g)
        rx, ry = g[2, 1:], g[3, 1:]
        errors = lengths(rx - local_x, ry - local_y)  # |p_k − local goal|
        errors_global = errors if shape == "leader" else lengths(rx - global_x, ry - global_y)
        nearest = frame.nearest(p)
        touching = nearest[1:] < frame.two_h
        rewards = frame.reward(errors, last, touching)
        contact = nearest.min(axis=0) < frame.two_h
        figures = {
            "local_error": _env_first(errors),
            "global_error": _env_first(errors_global),
            "chart_error": _env_first(frame.chart(p, g, global_x, global_y)),
            "min_center_distance": _env_first(nearest[1:]),
            "collision": _env_first(touching),
            "saturated": self._saturated[envs, 1:].copy(),
            "leader_input": self._u0[envs] if known else self._u0[envs].copy(),  # a step's is new
            "parent_velocities": frame.parent_velocities(self._body[:, envs].transpose(0, 2, 1)),
            "parent_mask": self._mask[envs],
            "time": self._cycle[envs] * spec.dt,
        }
        return obs, _env_first(rewards), contact, frame.outside(p), figures, estimates


def _env_first(rows: np.ndarray) -> np.ndarray:
    """An array ``[..., N]`` with the env axis last as a new C-ordered ``[N, ...]`` array."""
    last = rows.ndim - 1
    return np.ascontiguousarray(rows.transpose(last, *range(last)))  # np.moveaxis(rows, -1, 0), without its checks


class BatchFrame:
    """The frame's reference functions for one formation on a batch, computed with the **env axis
    last**: every intermediate is a ``(rows, N)`` array whose rows are robots, followers or parent
    slots, so that each numpy operation runs one long contiguous loop (the references' arrays are
    ``[N, followers, slots]``, whose short inner axes make numpy loop per env).

    The reference is :func:`formation_env.observation.observe` (its first :data:`OBS_SIZE` entries;
    the leader frame and neighbour blocks are the references' own, appended by the env),
    :func:`formation_env.observation.parent_velocities` and :mod:`formation_env.reward`'s
    :func:`~formation_env.reward.local_error`, :func:`~formation_env.reward.global_error`,
    :func:`~formation_env.reward.chart_error`, :func:`~formation_env.reward.nearest_distances`,
    :func:`~formation_env.reward.outside` and :func:`~formation_env.reward.reward`: the same formulas
    in the same order of operations, the goals (and the parents' frame turn) computed once and shared
    by the local and global errors, the reward and, with ``shape="leader"``, the chart error
    (``tests/test_vector_env.py`` holds every output equal to the references' within 1e-12 on
    random poses of random formations). Units: m, s, rad."""

    def __init__(
        self, formation: FormationSpec, robot: RobotParams, bound: float, shape: str,
        weights: RewardWeights, dt: float, arena: float | None,
    ) -> None:
        self.n = n = formation.n_robots
        self.robot, self.d, self.bound, self.shape = robot, robot.d, bound, shape
        self.weights, self.dt, self.arena = weights, dt, arena
        self.two_h = 2.0 * robot.body_radius
        table = parent_table(formation)
        m = n - 1
        self._k = np.arange(1, n)  # the followers' robot indices
        self._a, self._b = table.parents[:, 0].copy(), table.parents[:, 1].copy()  # first and last parent
        self._two = np.flatnonzero(table.mask[:, 1])  # followers with two parents
        self._a2, self._b2 = self._a[self._two], self._b[self._two]
        w = table.offsets[self._two, 0] - table.offsets[self._two, 1]  # o_a − o_b (desired base)
        self._wx, self._wy = w[:, 0, None], w[:, 1, None]
        self._w_norm = np.hypot(w[:, 0], w[:, 1])[:, None]
        o_b = np.where(table.mask[:, 1, None], table.offsets[:, 1], table.offsets[:, 0])  # o_b, or o
        self._ox, self._oy = o_b[:, 0, None], o_b[:, 1, None]
        self._px, self._py = table.desired[:, 0, None], table.desired[:, 1, None]
        self._l_des, self._psi_des = table.chart_goals[:, 0, None], table.chart_goals[:, 1, None]
        # the parent slots that hold a parent: follower row f, slot s, parent j, follower robot k
        f, s = np.nonzero(table.mask)
        self._slot_k, self._slot_j = f + 1, table.parents[f, s]
        # their rows in the (follower, entry)-flattened observation core
        base = f * OBS_SIZE + s * SLOT_SIZE
        self._rows = np.concatenate([base + REF, base + REF + 1, base + HEADING, base + HEADING + 1])
        first = np.arange(m) * OBS_SIZE
        self._last_rows = np.concatenate([first + LAST_ACTION, first + LAST_ACTION + 1])
        core = np.zeros((m, OBS_SIZE))  # the constant entries: masks and desired offsets
        core[:, : MAX_PARENTS * SLOT_SIZE].reshape(m, MAX_PARENTS, SLOT_SIZE)[..., MASK] = table.mask
        slots = core[:, : MAX_PARENTS * SLOT_SIZE].reshape(m, MAX_PARENTS, SLOT_SIZE)
        slots[..., GOAL : GOAL + 2] = table.offsets
        self._core = core.reshape(-1, 1)
        self._kept: np.ndarray | None = None  # _core_rows' array
        # parent velocities: the (follower, slot, v | ω) rows and the body-velocity rows they copy
        self._pv_rows = np.concatenate([(f * MAX_PARENTS + s) * 2, (f * MAX_PARENTS + s) * 2 + 1])
        self._pv_from = np.concatenate([self._slot_j, n + self._slot_j])
        i, j, incident = _pairs(n) if n > 1 else (np.zeros(0, np.intp),) * 3
        self._pair_i, self._pair_j, self._incident = i, j, incident

    def geometry(
        self, poses: np.ndarray, heading: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``poses[N, n, 3]`` as ``(P, G)``: ``P[3, n, N]`` the poses ``X, Y, θ`` and ``G[4, n, N]``
        :func:`formation_env.geometry.frame_geometry`'s rows ``cos θ, sin θ, rx, ry`` (the reference
        points, m), with the env axis last; ``heading`` the ``(cos θ, sin θ)`` ``[N, n]`` known."""
        p = np.ascontiguousarray(poses.transpose(2, 1, 0))
        g = np.empty((4,) + p.shape[1:])
        c, s, rx, ry = g
        if heading is None:
            np.cos(p[2], out=c)
            np.sin(p[2], out=s)
        else:
            c[...], s[...] = heading[0].T, heading[1].T
        np.add(p[0], np.multiply(c, self.d, out=rx), out=rx)  # p_i = c_i + d (cos θ_i, sin θ_i)
        np.add(p[1], np.multiply(s, self.d, out=ry), out=ry)
        rx[0], ry[0] = p[0, 0], p[1, 0]  # the leader is referenced by its centre
        return p, g

    def observe(self, g: np.ndarray, last: np.ndarray) -> np.ndarray:
        """The first :data:`OBS_SIZE` entries of every follower's observation, ``[N, n − 1, 16]``
        float64, from the measured poses' rows ``g`` (:meth:`geometry`) and the commands
        ``last[2, n, N]`` (``v, ω`` rows) of the step: a view of an array the next call of the same
        size rewrites (the env copies it into the ``float32`` observation at once)."""
        c, s, rx, ry = g
        k, j = self._slot_k, self._slot_j
        ck, sk, cj, sj = c[k], s[k], c[j], s[j]
        dx, dy = rx[j] - rx[k], ry[j] - ry[k]  # r_j − p_k (world, §1)
        size = len(k)
        values = np.empty((4 * size, c.shape[-1]))
        ref_x, ref_y = values[:size], values[size : 2 * size]
        np.add(ck * dx, sk * dy, out=ref_x)  # R(θ_k)ᵀ (r_j − p_k), follower frame
        np.subtract(ck * dy, sk * dx, out=ref_y)
        np.minimum(np.maximum(values[: 2 * size], -self.bound, out=values[: 2 * size]), self.bound,
                   out=values[: 2 * size])  # clipped to ±bound
        np.add(cj * ck, sj * sk, out=values[2 * size : 3 * size])  # cos(θ_j − θ_k)
        np.subtract(sj * ck, cj * sk, out=values[3 * size :])  # sin(θ_j − θ_k)
        core = self._core_rows(c.shape[-1])
        core[self._rows] = values
        core[self._last_rows] = last[:, 1:].reshape(-1, c.shape[-1])  # the follower's last (v, ω)
        return core.reshape(self.n - 1, OBS_SIZE, -1).transpose(2, 0, 1)

    def _core_rows(self, count: int) -> np.ndarray:
        """``(n − 1) · 16`` rows of ``count`` envs with the constant entries filled in: one array kept
        for the size of the first call (the whole batch; its other rows are rewritten by every
        call), new ones for other sizes (resets of a few envs)."""
        if self._kept is not None and self._kept.shape[-1] == count:
            return self._kept
        rows = np.empty((len(self._core), count))
        rows[...] = self._core
        if self._kept is None:
            self._kept = rows
        return rows

    def goals(self, p: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(local x, local y, global x, global y)``, each ``[n − 1, N]`` (m, world): the goals of
        :func:`formation_env.reward.local_goal` (the ``shape`` mode's) and
        :func:`formation_env.reward.global_goal`, from the true poses' ``p``, ``g``."""
        c, s, rx, ry = g
        c0, s0 = c[0], s[0]
        px, py = self._px, self._py
        gx = p[0, 0] + (c0 * px - s0 * py)  # c0 + R(θ0) p_des
        gy = p[1, 0] + (s0 * px + c0 * py)
        if self.shape == "leader":
            return gx, gy, gx, gy
        tc, ts = c[self._a], s[self._a]  # one parent: cos θ_j, sin θ_j (§2)
        if len(self._two):  # two parents: the turn of w = o_a − o_b onto u = r_b − r_a (§3)
            a, b = self._a2, self._b2
            ux, uy = rx[b] - rx[a], ry[b] - ry[a]
            norm = lengths(ux, uy) * self._w_norm
            if norm.all():  # the usual case: no parents coincide
                tc[self._two] = (ux * self._wx + uy * self._wy) / norm
                ts[self._two] = (self._wx * uy - self._wy * ux) / norm
            else:  # coincident parents: no direction to turn onto, the leader frame kept
                apart = norm != 0.0
                norm[~apart] = 1.0
                tc[self._two] = np.where(apart, (ux * self._wx + uy * self._wy) / norm, 1.0)
                ts[self._two] = np.where(apart, (self._wx * uy - self._wy * ux) / norm, 0.0)
        b, ox, oy = self._b, self._ox, self._oy
        return rx[b] + (tc * ox - ts * oy), ry[b] + (ts * ox + tc * oy), gx, gy  # r_b + R o_b

    def chart(self, p: np.ndarray, g: np.ndarray, goal_x: np.ndarray, goal_y: np.ndarray) -> np.ndarray:
        """:func:`formation_env.reward.chart_error` ``[n − 1, 2, N]`` (m, rad); ``goal_x, goal_y``
        the global goals (used with ``shape="leader"``)."""
        rx, ry = g[2], g[3]
        b = self._b
        fx, fy = rx[1:] - rx[b], ry[1:] - ry[b]  # p − r_b
        out = np.empty((self.n - 1, 2, rx.shape[-1]))
        if self.shape == "leader":
            gx, gy = goal_x - rx[b], goal_y - ry[b]  # g_k − r_b
            np.subtract(np.hypot(fx, fy), np.hypot(gx, gy), out=out[:, 0])
            out[:, 1] = wrap_angles(np.arctan2(fy, fx) - np.arctan2(gy, gx))
            return out
        base = p[2, self._a]  # one parent: θ_r
        if len(self._two):
            a, b2 = self._a2, self._b2
            base[self._two] = np.arctan2(ry[b2] - ry[a], rx[b2] - rx[a])
        np.subtract(lengths(fx, fy), self._l_des, out=out[:, 0])
        out[:, 1] = wrap_angles(np.arctan2(fy, fx) - base - self._psi_des)
        return out

    def nearest(self, p: np.ndarray) -> np.ndarray:
        """:func:`formation_env.reward.nearest_distances` ``[n, N]`` (m) from the centres of ``p``."""
        x, y = p[0], p[1]
        if self.n == 1:
            return np.full(x.shape, np.inf)
        i, j = self._pair_i, self._pair_j
        gaps = np.hypot(x[j] - x[i], y[j] - y[i])  # |c_j − c_i| per pair
        nearest = gaps[self._incident[:, 0]]
        for column in self._incident.T[1:]:
            np.minimum(nearest, gaps[column], out=nearest)
        return nearest

    def outside(self, p: np.ndarray) -> np.ndarray:
        """:func:`formation_env.reward.outside` ``[N]``."""
        if self.arena is None:
            return np.zeros(p.shape[-1], dtype=bool)
        return np.abs(p[:2]).reshape(-1, p.shape[-1]).max(axis=0) > self.arena

    def reward(self, errors: np.ndarray, last: np.ndarray, touching: np.ndarray) -> np.ndarray:
        """:func:`formation_env.reward.reward` ``[n − 1, N]`` from the local errors ``[n − 1, N]``,
        the commands ``last[2, n, N]`` and the contact flags of the followers ``[n − 1, N]``."""
        robot, weights = self.robot, self.weights
        v, w = last[0, 1:], last[1, 1:]
        effort = (v / robot.v_max) ** 2 + (w / robot.omega_max) ** 2
        cost = ((errors / weights.error_scale) ** 2 + weights.effort_weight * effort) * self.dt
        return -cost - weights.collision_penalty * touching

    def parent_velocities(self, body: np.ndarray) -> np.ndarray:
        """:func:`formation_env.observation.parent_velocities` ``[N, n − 1, 2, 2]`` from the body
        velocities ``body[2, n, N]`` (``v, ω`` rows)."""
        rows = np.zeros(((self.n - 1) * MAX_PARENTS * 2, body.shape[-1]))
        rows[self._pv_rows] = body.reshape(-1, body.shape[-1])[self._pv_from]
        return np.ascontiguousarray(rows.reshape(self.n - 1, MAX_PARENTS, 2, -1).transpose(3, 0, 1, 2))


def noise_block(num_envs: int, n_robots: int) -> int:
    """Steps of noise drawn ahead per env: :data:`NOISE_BLOCK`, fewer where ``num_envs`` envs of
    ``n_robots`` robots would keep more than :data:`NOISE_BUDGET` numbers, at least
    :data:`MIN_NOISE_BLOCK`. Any block gives the same numbers; a longer one fewer generator calls."""
    return max(MIN_NOISE_BLOCK, min(NOISE_BLOCK, NOISE_BUDGET // (3 * n_robots * num_envs)))


def _batched_box(box: spaces.Box, lead: tuple[int, ...]) -> spaces.Box:
    """``box`` with leading dimensions ``lead`` (the env and agent axes)."""
    shape = lead + box.shape
    return spaces.Box(np.broadcast_to(box.low, shape), np.broadcast_to(box.high, shape), dtype=box.dtype)


__all__ = ["BatchFrame", "LeaderFollowerVectorEnv", "NOISE_BLOCK", "noise_block"]
