"""Leader–follower formation driving of differential-drive robots (PettingZoo).

One leader drives a bounded input program ``u0(t) = (v0, ω0)`` that the
followers do not know: it is the disturbance. Followers are the agents
(``follower_1 … follower_n``); each must keep its output point at its place in
the formation relative to its parents (one or two robots of higher rank).
Robots are Pololu-3pi-sized unicycles, simulated as rigid discs in pymunk
(``dynamics="pymunk"``, default) or as exact kinematic arcs
(``dynamics="kinematic"``). Units: metres, seconds, radians.

Usage::

    from formation_env import leader_follower_v0
    env = leader_follower_v0.parallel_env(formation="triangle", leader="circle")
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terms, truncs, infos = env.step(actions)

Action space
------------
``Box(low=[-v_max, -ω_max], high=[v_max, ω_max], dtype=float32)``, the same for every
follower (3pi defaults: 0.5 m/s, 6 rad/s).

===== ====== ======= ===============================================
index name   unit    meaning
===== ====== ======= ===============================================
0     v      m/s     forward speed of the axle centre
1     ω      rad/s   turn rate (positive: counter-clockwise)
===== ====== ======= ===============================================

Values outside the box are clipped to it. A NaN or infinite entry, a wrong
shape or a non-numeric dtype, a missing or an unknown agent raise
``ValueError`` naming the agent, and leave the env unchanged. The command then
goes through the drive model (:mod:`formation_env.robot`): wheel speeds,
saturation by one common factor, dead band, motor lag.

Observation space
-----------------
``Box(shape=(16 + 3 K,), dtype=float32)``, the same for every follower, ``K =
neighbours`` (0 here by default: 16 entries; :mod:`formation_env.leader_follower_v1`
defaults to 3); see :mod:`formation_env.observation` for bounds and the neighbour block.

===== ============== ======= =================================================================
index name           unit    meaning
===== ============== ======= =================================================================
0     mask_1         —       1: parent 1 exists (always 1)
1-2   ref_1 x, y     m       parent 1's reference point (leader: centre; follower: output
                             point) relative to the follower's output point, in its frame
3-4   heading_1      —       cos, sin of parent 1's heading minus the follower's heading
5-6   goal_1 x, y    m       desired offset of the follower's output point from parent 1's
                             reference point, leader frame (constant)
7-13  slot 2         as 0-6  the same for parent 2; all zero (mask 0) with one parent
14    last v         m/s     the follower's previous (clipped) command
15    last ω         rad/s
16-19 leader frame   m, —    ``shape="leader"`` only: the relayed estimate of the follower's slot
                             ``g_k − p`` (x, y) and cos, sin of the leader's heading minus its own
                             (:mod:`formation_env.observation`); the neighbours then start at 20
16+   neighbours     m       K slots (mask, x, y): the K other robots (parents and leader
                             included) whose reference points are nearest to the follower's
                             output point, nearest first, in its frame; mask 0 and zeros
                             for slots beyond the ``n − 1`` other robots
===== ============== ======= =================================================================

The observation contains no leader velocity. Optional ``pose_noise`` (m) and
``heading_noise`` (rad) perturb every measured pose once per step, like a
camera; ``latency`` (control steps) delays the poses the observation is built
from. Rewards and infos always use the true poses.

Rewards
-------
Per follower and step (see :mod:`formation_env.reward` for the relation to
Leader-to-Formation Stability; ``e_local`` is relative to the slot with ``shape="leader"``)::

    r = −[(e_local / error_scale)² + effort_weight ((v/v_max)² + (ω/ω_max)²)] · dt
        − collision_penalty · [in contact]

Starting state
--------------
The leader at the origin heading +x; followers per ``init``: ``"formation"``
(at their goals, default), ``"random"`` (within 0.5 m of their goals, random
headings, no overlap, seeded), ``"paper_outside"`` / ``"paper_inside"`` (the
paper's Fig. 12 / Fig. 13 starts), or a callable
``f(rng, formation, robot) -> poses``. ``reset(options={"poses": [...]})`` sets
poses directly.

Episode end
-----------
* termination (every agent): two robots in contact (centre distance ``< 2h``)
  when ``terminate_on_collision`` (default), or a robot's centre outside the
  arena;
* truncation (every agent): after ``max_cycles`` steps.

infos
-----
Per follower, the same keys, shapes and types for every follower: ``local_error``
(m), ``global_error`` (m), ``chart_error`` ``(l̃ m, ψ̃ rad)``,
``min_center_distance`` (m, to any other robot), ``collision`` (bool),
``saturated`` (bool: the wheels hit their limit), ``leader_input`` ``(v0, ω0)``,
``parent_velocities`` (2 × 2: each parent's actual ``(v, ω)`` over the step,
*privileged* information a follower cannot observe, for feed-forward baselines;
the second row is zeros for a one-parent follower), ``parent_mask`` (2 bools:
which rows are parents), ``time`` (s).

Lifecycle and copies
--------------------
Before the first ``reset()`` and after ``close()``, ``step``, ``state``, ``poses``
and ``desired_points`` raise ``RuntimeError``. The first ``reset(seed=None)``
seeds from entropy. A :class:`~formation_env.leaders.LeaderProgram` passed as
``leader`` is copied. The env pickles and deep-copies; a copy continues bit for
bit.

Arguments
---------
=========================== ============================================================
``formation``               a name of :data:`~formation_env.formation.PRESETS` (``triangle``,
                            ``line``, ``column``, ``wedge``, ``diamond``) or a
                            :class:`~formation_env.FormationSpec`
``leader``                  a name of :data:`~formation_env.leaders.LEADERS` (``stop``,
                            ``straight``, ``circle``, ``figure8``, ``stop_and_go``, ``random``,
                            ``waypoints``, ``external``, ``arc``), a
                            :class:`~formation_env.leaders.LeaderProgram`, or ``f(t)``
``init``                    see *Starting state*
``robot``                   :class:`~formation_env.RobotParams` (3pi defaults)
``dynamics``                a world of :data:`~formation_env.worlds.WORLDS` (``"pymunk"``,
                            ``"kinematic"``)
``max_cycles``              steps per episode (1200 = 60 s at the default ``dt``)
``dt``                      control period (s), default 0.05
``physics_substeps``        pymunk steps per control step, default 5; ``dt / physics_substeps``
                            at most 0.05 s
``arena``                   half-width of the square arena (m) or ``None``; default 8
``walls``                   fence the arena with static walls (pymunk only)
``pose_noise``, ``heading_noise``, ``latency``  observation noise, see above
``error_scale``, ``effort_weight``, ``collision_penalty``  reward weights
``terminate_on_collision``  end the episode on contact (default ``True``)
``render_mode``             ``None``, ``"human"`` or ``"rgb_array"``
``neighbours``              K ≥ 0 neighbour slots in the observation (default 0, the 16-entry
                            layout of the shipped policy)
``shape``                   ``"parent"`` (default: each follower's goal is the point its parents'
                            actual poses ask for, the paper's) or ``"leader"`` (its slot in the
                            leader's frame ``c0 + R(θ0) p_des``; the observation carries the
                            relayed leader frame, and ``local_error``, the reward and
                            ``chart_error`` are measured against the slot: local = global)
``relay_latency``           control steps each hop of the relayed leader frame takes (default 1;
                            0 allowed; ``shape="leader"``)
=========================== ============================================================
"""

from __future__ import annotations

import copy
import math
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec
from pettingzoo.utils.wrappers import BaseWrapper

from formation_env.formation import PRESETS, FormationSpec, preset
from formation_env.frame import Frame, FrameKernel, true_refs
from formation_env.leaders import External, LeaderProgram, make_leader
from formation_env.observation import ObservationModel, check_shape
from formation_env.render import Renderer, Scene
from formation_env.reward import RewardWeights
from formation_env.robot import DriveModel, RobotParams
from formation_env.starts import (
    InitFn,
    check_init_name,
    check_random_start,
    check_start_fits,
    first_outside,
    make_start,
)
from formation_env.validation import flag, integer, number
from formation_env.vector_env import LeaderFollowerVectorEnv
from formation_env.worlds import WORLDS

#: longest pymunk substep (s): robots closing at 1 m/s cross two body radii (95 mm) in 95 ms, and
#: with substeps of 0.1 s some head-on pairs pass through each other (tests/test_stress_physics.py)
MAX_SUBSTEP = 0.05
RENDER_MODES = ("human", "rgb_array")
#: allowed control period ``dt`` (s): 0.1 ms to 1 s
DT_RANGE = (1e-4, 1.0)
#: most pymunk substeps per control step
MAX_SUBSTEPS = 1000
#: largest arena half-width (m)
MAX_ARENA = 1e4
#: largest pose noise (m, standard deviation): far past any camera, still finite in float32
MAX_POSE_NOISE = 10.0
#: largest heading noise (rad, standard deviation): past 2π a heading is uniform anyway
MAX_HEADING_NOISE = 2.0 * math.pi
#: longest observation latency (control steps); the env keeps that many measurements
MAX_LATENCY = 1000


@dataclass(frozen=True)
class LeaderFollowerSpec:
    """Everything a policy may need to know about an env instance (SI units)."""

    formation: FormationSpec
    robot: RobotParams
    leader: LeaderProgram
    dt: float
    dynamics: str
    physics_substeps: int
    max_cycles: int
    arena: float | None
    walls: bool
    reward: RewardWeights
    pose_noise: float
    heading_noise: float
    latency: int
    terminate_on_collision: bool
    neighbours: int = 0  #: neighbour slots in the observation (:mod:`formation_env.observation`)
    #: ``"parent"`` (goals attached to the parents' actual poses) or ``"leader"`` (slots in the leader's frame)
    shape: str = "parent"
    #: control steps an estimate of the leader frame takes per hop down the hierarchy (``shape="leader"``)
    relay_latency: int = 1

    @property
    def agents(self) -> tuple[str, ...]:
        return self.formation.agents


class LeaderFollowerEnv(ParallelEnv):
    """The parallel env; see the module docstring for spaces, rewards and arguments."""

    #: ``dynamics=`` names a subclass serves itself, beyond the registered worlds
    #: (:data:`formation_env.worlds.WORLDS`); the real-robot env adds ``"real"``
    extra_dynamics: tuple[str, ...] = ()

    @classmethod
    def dynamics_choices(cls) -> tuple[str, ...]:
        """The values ``dynamics=`` accepts: the registered worlds, then :attr:`extra_dynamics`."""
        return (*WORLDS, *cls.extra_dynamics)

    metadata = {
        "render_modes": list(RENDER_MODES),
        "name": "leader_follower_v0",
        "is_parallelizable": True,
        "render_fps": 20,
    }

    def __init__(
        self,
        formation: str | FormationSpec = "triangle",
        leader: str | LeaderProgram | Callable[[float], tuple[float, float]] = "circle",
        init: str | InitFn = "formation",
        robot: RobotParams | None = None,
        dynamics: str = "pymunk",
        max_cycles: int = 1200,
        dt: float = 0.05,
        physics_substeps: int = 5,
        arena: float | None = 8.0,
        walls: bool = False,
        pose_noise: float = 0.0,
        heading_noise: float = 0.0,
        latency: int = 0,
        error_scale: float = 0.1,
        effort_weight: float = 0.01,
        collision_penalty: float = 10.0,
        terminate_on_collision: bool = True,
        render_mode: str | None = None,
        neighbours: int = 0,
        shape: str = "parent",
        relay_latency: int = 1,
    ) -> None:
        # --- validate every argument -----------------------------------------------
        if isinstance(formation, str):
            formation = preset(formation)
        elif not isinstance(formation, FormationSpec):
            raise ValueError(f"formation must be one of {PRESETS.names()} or a FormationSpec, got {formation!r}")
        robot = RobotParams() if robot is None else robot
        if not isinstance(robot, RobotParams):
            raise ValueError(f"robot must be a RobotParams, got {robot!r}")
        formation.check_robot(robot)
        if not isinstance(dynamics, str) or dynamics not in self.dynamics_choices():
            raise ValueError(f"dynamics must be one of {list(self.dynamics_choices())}, got {dynamics!r}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {list(RENDER_MODES)}, got {render_mode!r}")
        max_cycles = integer("max_cycles", max_cycles, minimum=1)
        dt = number("dt", dt, minimum=DT_RANGE[0], maximum=DT_RANGE[1], unit=" s")
        physics_substeps = integer("physics_substeps", physics_substeps, minimum=1, maximum=MAX_SUBSTEPS)
        if dynamics == "pymunk" and dt / physics_substeps > MAX_SUBSTEP * (1.0 + 1e-12):
            raise ValueError(
                f"dt / physics_substeps = {dt / physics_substeps:.3f} s: pymunk substeps longer than {MAX_SUBSTEP} s "
                f"let robots pass through each other; use physics_substeps ≥ {math.ceil(dt / MAX_SUBSTEP - 1e-9)}"
            )
        if arena is not None:
            arena = number("arena", arena, positive=True, maximum=MAX_ARENA, unit=" m")
        walls = flag("walls", walls)
        if walls and arena is None:
            raise ValueError("walls=True needs an arena half-width, got arena=None")
        pose_noise = number("pose_noise", pose_noise, minimum=0.0, maximum=MAX_POSE_NOISE, unit=" m")
        heading_noise = number("heading_noise", heading_noise, minimum=0.0, maximum=MAX_HEADING_NOISE, unit=" rad")
        latency = integer("latency", latency, minimum=0, maximum=MAX_LATENCY)
        neighbours = integer("neighbours", neighbours, minimum=0)
        shape = check_shape(shape)
        relay_latency = integer("relay_latency", relay_latency, minimum=0, maximum=MAX_LATENCY)
        weights = RewardWeights(error_scale, effort_weight, collision_penalty)
        terminate_on_collision = flag("terminate_on_collision", terminate_on_collision)
        check_init_name(init, formation)
        if isinstance(leader, LeaderProgram):  # the env drives its own copy: programs keep state
            leader = copy.deepcopy(leader)
        program = make_leader(leader, robot.v_max, robot.omega_max)
        if arena is not None:
            extent = max(math.hypot(cx, cy) for cx, cy in formation.desired_centres(robot.d)) + robot.body_radius
            if extent >= arena:
                raise ValueError(
                    f"the formation ({extent:.3f} m from the leader) does not fit the arena (half-width {arena} m)"
                )
        if init == "random":
            check_random_start(formation, robot, arena)
        check_start_fits(init, formation, robot, arena)

        self.spec = LeaderFollowerSpec(
            formation=formation,
            robot=robot,
            leader=program,
            dt=dt,
            dynamics=dynamics,
            physics_substeps=physics_substeps,
            max_cycles=max_cycles,
            arena=arena,
            walls=walls,
            reward=weights,
            pose_noise=pose_noise,
            heading_noise=heading_noise,
            latency=latency,
            terminate_on_collision=terminate_on_collision,
            neighbours=neighbours,
            shape=shape,
            relay_latency=relay_latency,
        )
        self.render_mode = render_mode
        self.init = init
        self.leader = program
        self.possible_agents = list(formation.agents)
        self.agents: list[str] = []
        self._agent_set = frozenset(self.possible_agents)
        self._live: frozenset[str] = frozenset()
        self._n = formation.n_robots

        # --- the layers of the data path ---------------------------------------------
        bound = math.inf if arena is None else 2.0 * math.sqrt(2.0) * arena + 1.0
        self._observer = ObservationModel(formation, robot, bound, neighbours, shape)
        self._kernel = FrameKernel(formation, robot, weights, dt, self._observer, arena)
        self._drive = DriveModel(robot, self._n, dt)
        self._world = self._make_world()
        self._action_space = spaces.Box(
            low=np.array([-robot.v_max, -robot.omega_max], dtype=np.float32),
            high=np.array([robot.v_max, robot.omega_max], dtype=np.float32),
            dtype=np.float32,
        )
        self._zero_action = np.zeros(2, dtype=np.float32)
        self._v_lim = float(self._action_space.high[0])
        self._w_lim = float(self._action_space.high[1])
        w_body = 2.0 * robot.wheel_speed_max / robot.wheel_base
        # a robot stops being simulated in the step it leaves the arena, having moved at most about
        # √2 wheel_speed_max dt (see formation_env.worlds.physics) past the boundary in that step
        pos = math.inf if arena is None else arena + max(1.0, 2.0 * robot.wheel_speed_max * dt)
        high = np.tile(np.array([pos, pos, 1.0, 1.0, robot.wheel_speed_max, w_body], dtype=np.float32), self._n)
        self.state_space = spaces.Box(low=-high, high=high, dtype=np.float32)

        # constants of the hot path
        self._dt, self._d = dt, robot.d
        self._max_cycles, self._stop_on_contact = max_cycles, terminate_on_collision
        #: observations come from noisy or delayed measurements rather than the true poses
        self._measured = pose_noise > 0 or heading_noise > 0 or latency > 0
        #: shape="leader": the estimates of the leader frame each robot sent in the last
        #: ``relay_latency`` steps, oldest first (what its children receive now is the oldest)
        self._relay: deque | None = None

        #: the env's stream: drawn from entropy at the first ``reset(seed=None)``, so that copies of an
        #: env made before its first reset do not share one stream
        self._rng: np.random.Generator | None = None
        self._noise_rng = np.random.default_rng(0)
        self._renderer = None
        self._frame: Frame | None = None  # None: no episode (before the first reset, after close)
        self._closed = False
        self._reset_state()

    # --- PettingZoo API --------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        """The same ``Box`` object for every follower and every call."""
        self._check_agent(agent)
        return self._observer.space

    def action_space(self, agent: str) -> spaces.Box:
        """The same ``Box`` object for every follower and every call."""
        self._check_agent(agent)
        return self._action_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``options``: ``{"init": ...}`` overrides ``init`` for this
        episode; ``{"poses": [(x, y, θ), ...]}`` (leader first, m and rad) sets the poses.

        A bad ``seed`` (not ``None`` or an integer ≥ 0), bad ``options`` (not a dict) or a bad
        start (wrong count, not finite, overlapping, outside the arena) raise ``ValueError``
        before anything changes: the current episode, if any, goes on, and the next reset
        draws what it would have drawn."""
        if seed is not None and (
            isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0
        ):
            raise ValueError(f"seed must be None or an integer ≥ 0, got {seed!r}")
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be a dict (keys 'init', 'poses') or None, got {options!r}")
        options = options or {}
        unknown = set(options) - {"init", "poses"}
        if unknown:  # other envs' options are ignored (as Gymnasium does), but not silently
            warnings.warn(f"reset ignores unknown options {sorted(unknown)}; it knows 'init' and 'poses'", stacklevel=2)
        # draw from a copy: the env's own stream moves on only once the start is known to be good
        if seed is not None:
            rng = np.random.default_rng(seed)
        elif self._rng is None:  # the first reset without a seed: from entropy (as Gymnasium)
            rng = np.random.default_rng()
        else:
            rng = copy.deepcopy(self._rng)
        start_rng, leader_rng, noise_rng = (np.random.default_rng(s) for s in rng.integers(0, 2**63, 3))
        if "poses" in options:
            poses = options["poses"]
            init: Any = lambda rng, formation, robot: poses  # noqa: E731 - validated by make_start
        else:
            init = options.get("init", self.init)
            check_init_name(init, self.spec.formation)
        if init == "random":
            check_random_start(self.spec.formation, self.spec.robot, self.spec.arena)
        poses = make_start(init, start_rng, self.spec.formation, self.spec.robot, self.spec.arena)
        i = first_outside(poses, self.spec.arena)
        if i is not None:
            x, y, _ = poses[i]
            raise ValueError(
                f"start: robot {i} at ({x:g}, {y:g}) m is outside the arena (half-width {self.spec.arena} m)"
            )
        self._rng = rng
        self.leader.reset(leader_rng)
        self._noise_rng = noise_rng
        self._world.reset(poses)
        self._closed = False
        self._reset_state()
        self.agents = self.possible_agents[:]
        self._live = frozenset(self.agents)
        if self._measured:
            self._history = deque([self._measure()] * (self.spec.latency + 1), maxlen=self.spec.latency + 1)
        self._relay = None  # the reset's estimates are relayed without latency, then fill the history
        self._frame = frame = self._compute_frame()
        observations, infos = frame.observations, frame.infos
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            self._require_episode("step()")
            raise RuntimeError("step() called on a finished episode: call reset() first")
        v_cmd, w_cmd = self._parse_actions(actions)  # leader first: its slot is filled here
        u0 = self._leader_input(self._cycle * self._dt)
        v_cmd[0], w_cmd[0] = u0
        v_body, w_body = self._drive.step(v_cmd, w_cmd)
        self._world.step(v_body, w_body)
        self._cycle += 1
        self._last_v, self._last_w = v_cmd, w_cmd
        self._v_body, self._w_body = v_body, w_body
        self._u0 = u0

        if self._measured:
            self._frame = frame = self._compute_frame()
        else:  # the hot path: observations from the true poses
            w = self._world
            self._frame = frame = self._kernel(
                w.x, w.y, w.theta, v_cmd, w_cmd, self._drive.saturated, v_body, w_body, u0, self._cycle * self._dt,
                None, self._received(),
            )
            if frame.estimates is not None:
                self._send(frame.estimates)
        agents = self.agents
        terminated = (self._stop_on_contact and frame.contact) or frame.outside
        truncated = self._cycle >= self._max_cycles
        terms = dict.fromkeys(agents, terminated)
        truncs = dict.fromkeys(agents, truncated and not terminated)
        observations, rewards, infos = frame.observations, frame.rewards, frame.infos
        if terminated or truncated:
            self.agents = []
            self._live = frozenset()
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """Global state for central critics: per robot (leader first) ``x, y, cos θ, sin θ, v, ω``
        (m, m/s, rad/s; ``v, ω`` the actual body velocity after the drive model).
        ``RuntimeError`` before the first ``reset()`` and after ``close()``."""
        self._require_episode("state()")
        w = self._world
        _, _, c, s = self._frame.refs
        flat = []
        for i in range(self._n):
            flat += (w.x[i], w.y[i], c[i], s[i], self._v_body[i], self._w_body[i])
        return np.array(flat, dtype=np.float32)

    def render(self):
        if self.render_mode is None:
            return None

        self._require_episode("render()")
        if self._renderer is None:
            self._renderer = Renderer(self.render_mode, fps=self.metadata["render_fps"])
        w = self._world
        frame = self._frame
        scene = Scene(
            x=list(w.x),
            y=list(w.y),
            theta=list(w.theta),
            body_radius=self.spec.robot.body_radius,
            d=self.spec.robot.d,
            parents=[self.spec.formation.parents(k) for k in range(1, self._n)],
            desired=list(frame.desired),
            arena=self.spec.arena,
            walls=self.spec.walls,
            time=self._cycle * self.spec.dt,
            caption=(f"t = {self._cycle * self.spec.dt:.1f} s   max error: local {max(frame.local_errors):.3f} m, "
                     f"global {max(info['global_error'] for info in frame.infos.values()):.3f} m"),
        )
        return self._renderer.render(scene)

    def close(self) -> None:
        """Close the window (if any) and the world, ending the episode; a later ``reset`` builds
        the world again. Until then ``step``, ``state``, ``poses`` and ``desired_points`` raise
        ``RuntimeError``."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._world.close()
        self.agents = []
        self._live = frozenset()
        self._frame = None
        self._closed = True

    # --- extra public API ------------------------------------------------------------
    def set_leader_input(self, v: float, omega: float) -> None:
        """Set the leader's input ``(v0, ω0)`` (m/s, rad/s) for the next steps; needs ``leader="external"``."""
        if not isinstance(self.leader, External):
            raise RuntimeError(f"set_leader_input needs leader='external'; this env's leader is {self.leader!r}")
        self.leader.set_input(v, omega)

    def check_action(self, agent: str, action: Any) -> tuple[float, float]:
        """``(v, ω)`` (m/s, rad/s, clipped to the action box) that ``step`` would take from
        ``action`` for the live follower ``agent``; ``ValueError`` where ``step`` would raise one."""
        if agent not in self._live:
            raise ValueError(f"{agent!r} is not a live agent (live agents: {self.agents})")
        actions = dict.fromkeys(self.agents, self._zero_action)
        actions[agent] = action
        vs, ws = self._parse_actions(actions)
        k = self.agents.index(agent) + 1
        return vs[k], ws[k]

    def poses(self) -> list[tuple[float, float, float]]:
        """True pose ``(x, y, θ)`` of every robot, leader first (m, rad). A simulated world has
        none before the first ``reset()`` or after ``close()``: ``RuntimeError`` (real robots
        stand somewhere, so a world of them answers at any time)."""
        if self.spec.dynamics in WORLDS:  # a simulated world; not the real robots' own
            self._require_episode("poses()")
        w = self._world
        return list(zip(w.x, w.y, w.theta))

    def desired_points(self) -> list[tuple[float, float]]:
        """Leader-anchored desired output point of every follower, world frame (m)."""
        self._require_episode("desired_points()")
        return list(self._frame.desired)

    @property
    def leader_input_sup(self) -> dict[str, float]:
        """Suprema over the episode of the leader input: ``|v0|`` (m/s), ``|ω0|`` (rad/s) and
        ``‖u0‖ = sqrt(v0² + ω0²)`` (SI values, as in the LFS inequality)."""
        return dict(zip(("v", "omega", "norm"), self._u0_sup))

    @property
    def cycle(self) -> int:
        """Steps taken in this episode."""
        return self._cycle

    # --- internals ---------------------------------------------------------------------
    def _make_world(self) -> Any:
        """The world robots move in: anything with ``reset(poses)``, ``step(v, ω)`` (body
        velocities of every robot, leader first, held for one control period), the pose lists
        ``x, y, theta`` and ``close()``. The real-robot env overrides this."""
        spec = self.spec
        return WORLDS[spec.dynamics](self._n, robot=spec.robot, dt=spec.dt, physics_substeps=spec.physics_substeps,
                                     arena=spec.arena, walls=spec.walls)

    def _require_episode(self, what: str) -> None:
        """``RuntimeError`` saying what to call when there are no poses to read."""
        if self._frame is None:
            when = "after close()" if self._closed else "before the first reset()"
            raise RuntimeError(f"{what} called {when}: call reset() first")

    def __getstate__(self) -> dict[str, Any]:
        """Pickling and ``copy.deepcopy``: everything but the render window (a copy opens its own);
        the pymunk world rebuilds its space from its state (bit-exact continuation)."""
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

    def _check_agent(self, agent: str) -> None:
        if agent not in self._agent_set:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    def _reset_state(self) -> None:
        self._cycle = 0
        self._last_v, self._last_w = [0.0] * self._n, [0.0] * self._n
        self._v_body, self._w_body = [0.0] * self._n, [0.0] * self._n
        self._u0 = (0.0, 0.0)
        self._u0_sup = [0.0, 0.0, 0.0]  # |v0|, |ω0|, ‖u0‖
        self._drive.reset()
        if self._renderer is not None:
            self._renderer.reset()

    def _parse_actions(self, actions: dict[str, Any]) -> tuple[list[float], list[float]]:
        """Validated, clipped ``(v, ω)`` of every follower, in lists with a free slot 0 for the leader."""
        if type(actions) is not dict and not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> (v, ω), got {type(actions).__name__}")
        if actions.keys() != self._live:
            missing = [a for a in self.agents if a not in actions]
            unknown = [a for a in actions if a not in self._live]
            parts = []
            if missing:
                parts.append(f"missing actions for {missing}")
            if unknown:
                parts.append(f"actions for unknown or finished agents {unknown}")
            raise ValueError("; ".join(parts) + f" (live agents: {self.agents})")
        v_lim, w_lim = self._v_lim, self._w_lim
        vs, ws = [0.0], [0.0]
        for agent in self.agents:
            a = actions[agent]
            v = w = None
            if type(a) is np.ndarray and a.ndim == 1:
                try:
                    v, w = a.tolist()
                except ValueError:  # not two entries
                    pass
            if type(v) is not float or type(w) is not float:  # not a float vector of 2: check it
                v, w = _coerce_action(agent, a)
            if v - v != 0.0 or w - w != 0.0:  # NaN or ±inf
                raise ValueError(f"action of {agent} is not finite: ({v}, {w})")
            vs.append(v_lim if v > v_lim else (-v_lim if v < -v_lim else v))
            ws.append(w_lim if w > w_lim else (-w_lim if w < -w_lim else w))
        return vs, ws

    def _leader_input(self, t: float) -> tuple[float, float]:
        w = self._world
        v0, w0 = self.leader(t, (w.x[0], w.y[0], w.theta[0]))
        program = self.leader
        if not (math.isfinite(v0) and math.isfinite(w0)):
            raise ValueError(f"leader program {program!r} returned a non-finite input ({v0}, {w0}) at t = {t} s")
        if abs(v0) > program.v_bound + 1e-9 or abs(w0) > program.omega_bound + 1e-9:
            raise ValueError(
                f"leader program {program!r} returned ({v0}, {w0}) at t = {t} s, outside its declared bounds"
            )
        sup = self._u0_sup
        if abs(v0) > sup[0]:
            sup[0] = abs(v0)
        if abs(w0) > sup[1]:
            sup[1] = abs(w0)
        if v0 * v0 + w0 * w0 > sup[2] * sup[2]:
            sup[2] = math.hypot(v0, w0)
        return v0, w0

    def _compute_frame(self) -> Frame:
        """Observations, rewards and infos of the current poses (:class:`FrameKernel`)."""
        w = self._world
        observed = None
        if self._measured:
            self._history.append(self._measure())
            observed = self._history[0]
        frame = self._kernel(
            w.x, w.y, w.theta, self._last_v, self._last_w, self._drive.saturated, self._v_body, self._w_body,
            self._u0, self._cycle * self._dt, observed, self._received(),
        )
        if frame.estimates is not None:
            self._send(frame.estimates)
        return frame

    def _received(self) -> list | None:
        """What every robot's children receive of it now (``shape="leader"``): its estimate of
        the leader frame of ``relay_latency`` steps ago; ``None`` (relay now) with no latency or
        at a reset."""
        relay = self._relay
        return relay[0] if relay else None

    def _send(self, estimates: list) -> None:
        """Every robot sends its estimate of this step (kept for ``relay_latency`` steps); the
        reset's estimates fill the history, as if the robots had stood there."""
        latency = self.spec.relay_latency
        if not latency:
            return
        if self._relay is None:
            self._relay = deque([estimates] * latency, maxlen=latency)
        else:
            self._relay.append(estimates)

    def _measure(self) -> tuple:
        """Reference points as a camera sees them: the true poses plus noise (if any)."""
        spec = self.spec
        w = self._world
        if spec.pose_noise == 0.0 and spec.heading_noise == 0.0:
            return true_refs(w.x, w.y, w.theta, self._d)
        noise = self._noise_rng.standard_normal((3, self._n))
        x = (np.asarray(w.x) + spec.pose_noise * noise[0]).tolist()
        y = (np.asarray(w.y) + spec.pose_noise * noise[1]).tolist()
        th = (np.asarray(w.theta) + spec.heading_noise * noise[2]).tolist()
        return true_refs(x, y, th, self._d)


def _coerce_action(agent: str, a: Any) -> tuple[float, float]:
    try:
        arr = np.asarray(a)
    except Exception as err:  # e.g. ragged sequences
        raise ValueError(f"action of {agent} is not an array of 2 numbers: {a!r} ({err})") from None
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"action of {agent} must be numeric (float), got dtype {arr.dtype} from {a!r}")
    if arr.shape != (2,):
        raise ValueError(f"action of {agent} must have shape (2,) = (v, ω), got shape {arr.shape}")
    return float(arr[0]), float(arr[1])


def vector_env(num_envs: int, **kwargs: Any) -> LeaderFollowerVectorEnv:
    """``num_envs`` envs stepped at once in numpy arrays (:mod:`formation_env.vector_env`): the
    keywords of :func:`parallel_env`, kinematic world only (``dynamics`` defaults to ``"kinematic"``;
    ``"pymunk"`` or a ``render_mode`` raise ``ValueError``). ``leader`` and ``init`` may be lists
    (or tuples) of ``num_envs`` elements, one per env, each what the single env takes."""
    dynamics = kwargs.setdefault("dynamics", "kinematic")
    if dynamics != "kinematic":
        raise ValueError(f"vector_env steps the kinematic world only: dynamics must be 'kinematic', got {dynamics!r}")
    per_env = {key: kwargs.pop(key) for key in ("leader", "init") if isinstance(kwargs.get(key), (list, tuple))}
    if not per_env:
        return LeaderFollowerVectorEnv(num_envs, LeaderFollowerEnv(**kwargs))
    return _per_env_vector_env(integer("num_envs", num_envs, minimum=1), per_env, kwargs)


def _per_env_vector_env(num_envs: int, per_env: dict[str, Any], kwargs: dict[str, Any]) -> LeaderFollowerVectorEnv:
    """:func:`vector_env` with ``leader`` and/or ``init`` given per env (``per_env``): every
    distinct element (a name by value, anything else by identity) is validated by a single env
    built with it (``ValueError`` naming the first env that has it); envs sharing one get one program."""
    for key, values in per_env.items():
        if len(values) != num_envs:
            raise ValueError(f"{key} must list one entry per env ({num_envs} envs), got {len(values)}")
    first: LeaderFollowerEnv | None = None
    programs: dict[Any, LeaderProgram] = {}
    checked: set[tuple[Any, Any]] = set()
    leaders, inits = [], []
    for i in range(num_envs):
        own = {key: values[i] for key, values in per_env.items()}
        key = tuple(_element_key(own.get(name)) for name in ("leader", "init"))
        if key not in checked:
            try:
                single = LeaderFollowerEnv(**kwargs, **own)
            except (ValueError, TypeError) as err:
                raise type(err)(f"{' and '.join(own)} of env {i}: {err}") from None
            checked.add(key)
            programs.setdefault(key[0], single.spec.leader)
            if first is None:
                first = single
        leaders.append(programs[key[0]])
        inits.append(own.get("init", first.init))
    assert first is not None
    several = len(programs) > 1
    return LeaderFollowerVectorEnv(num_envs, first, leaders if several else None, inits)


def _element_key(value: Any) -> Any:
    """Which per-env elements are the same: names by value, other objects by identity."""
    return ("name", value) if isinstance(value, str) else ("object", id(value))


def parallel_env(**kwargs: Any) -> LeaderFollowerEnv:
    """The parallel env (:class:`LeaderFollowerEnv`); keyword arguments as in the module docstring."""
    return LeaderFollowerEnv(**kwargs)


class CheckedActions(BaseWrapper):
    """Checks each agent's action on the AEC ``step`` that brings it.

    ``parallel_to_aec`` stores the actions of a cycle and hands them to the parallel
    ``step`` with the cycle's last agent, so a bad action would surface one or more
    agents late and stay stored, blocking every later cycle. Here it raises the
    parallel env's ``ValueError`` at once and is not stored: the agent can act again.
    """

    def step(self, action: Any) -> None:
        agent = getattr(self, "agent_selection", None)
        if agent is not None and not (self.terminations.get(agent) or self.truncations.get(agent)):
            self.unwrapped.check_action(agent, action)
        super().step(action)


def raw_env(**kwargs: Any) -> AECEnv:
    """The AEC form of the env (``parallel_to_aec``, actions checked on arrival)."""
    return CheckedActions(parallel_to_aec(LeaderFollowerEnv(**kwargs)))


env = raw_env
