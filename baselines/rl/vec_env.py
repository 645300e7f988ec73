"""``FollowerVecEnv``: copies of ``leader_follower_v0`` as one stable-baselines3 ``VecEnv``;
``VectorFollowerVecEnv``: the same over the vector env (``leader_follower_v0.vector_env``,
kinematic world), every copy stepped in one call.

Every follower of every copy is one sub-environment, and one policy acts for
all of them (parameter sharing): with ``n_envs`` copies of a formation of
``n`` followers, ``num_envs = n_envs · n`` and sub-environment ``i`` is
follower ``i % n`` (in ``possible_agents`` order) of copy ``i // n``.

Spaces
    Observation: the follower observation ``Box`` (16 entries, SI units; see
    :mod:`formation_env.leader_follower_v0`), or ``history`` of them stacked,
    oldest first (:mod:`baselines.rl.history`). Action: ``Box(−1, 1, (2,))``,
    normalised; entry ``a`` is clipped to ``[−1, 1]`` and sent to the robot as
    ``low + (a + 1)/2 · (high − low)`` with ``low, high`` the env's action
    bounds (3pi: ``v ∈ ±0.5 m/s``, ``ω ∈ ±6 rad/s``): :func:`to_robot_action`,
    the same map :class:`baselines.learned.NumpyMLPPolicy` applies.

Episodes
    The env ends all followers of a copy at once, so ``dones`` is ``True`` for
    every sub-environment of a copy whose episode ended. The copy is reset at
    once: the returned observation is the first of the new episode, and
    ``infos[i]["terminal_observation"]`` is the last of the old one (stacked
    like the others). ``infos[i]["TimeLimit.truncated"]`` is ``True`` exactly
    when the episode hit ``max_cycles`` without terminating (so SB3 bootstraps
    its value) and ``False`` on a termination (collision, leaving the arena).
    Every ``infos[i]`` also holds the env's own infos of that follower
    (``local_error`` m, ``collision``, …; the same dict the env returned).

Seeding
    ``seed(s)`` makes the next :meth:`reset` reset copy ``j`` with seed
    ``s + j``; the automatic resets after that continue each copy's own seeded
    stream (the env draws every episode's start and leader parameters from it),
    so a seeded run replays exactly.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import tile_images

from baselines.rl.history import ObservationHistory, stacked_space
from formation_env import leader_follower_v0
from formation_env.validation import integer

#: the learner's action space: (v, ω) normalised to [−1, 1]
NORMALISED_ACTIONS = spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)


def action_scaling(action_space: spaces.Box) -> tuple[np.ndarray, np.ndarray]:
    """``(centre, half_range)`` of the robot's action box (m/s, rad/s), float32."""
    low = np.asarray(action_space.low, dtype=np.float32)
    high = np.asarray(action_space.high, dtype=np.float32)
    return (0.5 * (high + low)).astype(np.float32), (0.5 * (high - low)).astype(np.float32)


def to_robot_action(normalised: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Normalised actions ``[…, 2]`` in ``[−1, 1]`` (clipped first) to ``(v m/s, ω rad/s)``, float32."""
    low = np.asarray(low, dtype=np.float32)
    high = np.asarray(high, dtype=np.float32)
    centre, half = 0.5 * (high + low), 0.5 * (high - low)
    a = np.clip(np.asarray(normalised, dtype=np.float32), -1.0, 1.0)
    return (centre + half * a).astype(np.float32)


def to_normalised_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The inverse of :func:`to_robot_action` on the box: ``(v, ω)`` (SI) to ``[−1, 1]``, float32."""
    low = np.asarray(low, dtype=np.float32)
    high = np.asarray(high, dtype=np.float32)
    centre, half = 0.5 * (high + low), 0.5 * (high - low)
    return np.clip((np.asarray(action, dtype=np.float32) - centre) / half, -1.0, 1.0).astype(np.float32)


class _EnvFollowerLayout:
    """The layout both adapters share: sub-environment ``i`` is follower ``i mod F`` of env copy
    ``i // F`` (F followers), and actions are normalised to ``[−1, 1]``. Expects ``n_agents``,
    ``agents``, ``num_envs`` and the action map ``_centre``, ``_half`` set by the subclass."""

    n_agents: int
    agents: list[str]
    num_envs: int
    _centre: np.ndarray
    _half: np.ndarray

    # --- indices ------------------------------------------------------------------------
    def copy_of(self, index: int) -> int:
        """The copy that sub-environment ``index`` belongs to."""
        return int(index) // self.n_agents

    def agent_of(self, index: int) -> str:
        """The follower that sub-environment ``index`` is."""
        return self.agents[int(index) % self.n_agents]

    def _indices(self, indices: None | int | Iterable[int]) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def to_robot(self, normalised: np.ndarray) -> np.ndarray:
        """Normalised actions (clipped to ``[−1, 1]``) to ``(v, ω)`` in m/s, rad/s."""
        a = np.clip(np.asarray(normalised, dtype=np.float32), -1.0, 1.0)
        return (self._centre + self._half * a).astype(np.float32)


class FollowerVecEnv(_EnvFollowerLayout, VecEnv):
    """``n_envs`` copies of a parallel env, one sub-environment per follower (see the module docstring).

    ``make_env``: a callable returning a new ``leader_follower_v0`` parallel env (for
    instance a :class:`baselines.rl.tasks.Task`); without it, the envs are
    ``leader_follower_v0.parallel_env(**env_kwargs)``. ``history``: observations stacked
    per follower (1: none).
    """

    def __init__(
        self,
        make_env: Callable[[], Any] | None = None,
        n_envs: int = 1,
        history: int = 1,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        integer("n_envs", n_envs, minimum=1)
        if make_env is None:

            kwargs = dict(env_kwargs or {})

            def make_env() -> Any:
                return leader_follower_v0.parallel_env(**kwargs)

        elif env_kwargs:
            raise ValueError("give either make_env or env_kwargs, not both")
        self.envs = [make_env() for _ in range(int(n_envs))]
        first = self.envs[0]
        self.agents: list[str] = list(first.possible_agents)
        for env in self.envs[1:]:
            if list(env.possible_agents) != self.agents:
                raise ValueError("every copy must have the same agents")
        self.n_copies = len(self.envs)
        self.n_agents = len(self.agents)
        agent = self.agents[0]
        self.single_observation_space: spaces.Box = first.observation_space(agent)
        self.robot_action_space: spaces.Box = first.action_space(agent)
        self.obs_size = int(np.prod(self.single_observation_space.shape))
        self.history = int(history)
        self._history = ObservationHistory(self.n_copies * self.n_agents, self.obs_size, self.history)
        self._centre, self._half = action_scaling(self.robot_action_space)
        n = self.n_copies * self.n_agents
        self._raw = np.zeros((n, self.obs_size), dtype=np.float32)
        self._actions = np.zeros((n, 2), dtype=np.float32)
        self._copy_seeds: list[int | None] = [None] * self.n_copies
        #: per copy: steps of the current episode, and episodes finished
        self.episode_steps = np.zeros(self.n_copies, dtype=np.int64)
        self.episodes = np.zeros(self.n_copies, dtype=np.int64)
        #: wall time (s) spent in step_wait and reset, for measuring the env's share of training
        self.env_time = 0.0
        super().__init__(n, stacked_space(self.single_observation_space, self.history), NORMALISED_ACTIONS)

    # --- VecEnv API ---------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next :meth:`reset`: copy ``j`` gets ``seed + j``; returns each sub-env's copy seed."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._copy_seeds = [int(seed) + j for j in range(self.n_copies)]
        return [self._copy_seeds[self.copy_of(i)] for i in range(self.num_envs)]

    def reset(self) -> np.ndarray:
        t0 = time.perf_counter()
        n = self.n_agents
        for j, env in enumerate(self.envs):
            options = self._options[j * n] or None
            obs, infos = env.reset(seed=self._copy_seeds[j], options=options)
            self._start(j, obs, infos)
        self._copy_seeds = [None] * self.n_copies
        self._reset_seeds()
        self._reset_options()
        out = self._history.buffer.copy()
        self.env_time += time.perf_counter() - t0
        return out

    def _start(self, j: int, obs: dict, infos: dict) -> None:
        n = self.n_agents
        rows = slice(j * n, (j + 1) * n)
        raw = self._raw
        for k, agent in enumerate(self.agents):
            raw[j * n + k] = obs[agent]
            self.reset_infos[j * n + k] = infos[agent]
        self._history.fill(rows, raw[rows])
        self.episode_steps[j] = 0

    def step_async(self, actions: np.ndarray) -> None:
        np.copyto(self._actions, np.asarray(actions, dtype=np.float32).reshape(self.num_envs, 2))

    def step_wait(self):
        t0 = time.perf_counter()
        n = self.n_agents
        agents = self.agents
        robot = np.clip(self._actions, -1.0, 1.0)
        robot *= self._half
        robot += self._centre
        rows = list(robot)  # 1-D float32 views: the env's fast path
        obs_rows: list[np.ndarray] = []
        rewards: list[float] = []
        infos: list[dict[str, Any]] = []
        ended: list[tuple[int, bool]] = []
        for j, env in enumerate(self.envs):
            obs, rew, terms, truncs, env_infos = env.step(dict(zip(agents, rows[j * n : j * n + n])))
            for agent in agents:
                obs_rows.append(obs[agent])
                rewards.append(rew[agent])
                infos.append(env_infos[agent])
            if not env.agents:  # the env ends every agent at once
                ended.append((j, any(terms.values()) or not any(truncs.values())))
        raw = self._raw
        raw[:] = obs_rows
        stacked = self._history.push(raw)
        dones = np.zeros(self.num_envs, dtype=bool)
        self.episode_steps += 1
        for j, terminated in ended:
            base = j * n
            for k in range(n):
                info = infos[base + k]
                info["terminal_observation"] = stacked[base + k].copy()
                info["TimeLimit.truncated"] = not terminated
            dones[base : base + n] = True
            self.episodes[j] += 1
            obs, reset_infos = self.envs[j].reset()
            self._start(j, obs, reset_infos)
        out = self._history.buffer.copy(), np.array(rewards, dtype=np.float32), dones, infos
        self.env_time += time.perf_counter() - t0
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices: None | int | Iterable[int] = None) -> list[Any]:
        """``attr_name`` of the copy of each sub-environment."""
        return [getattr(self.envs[self.copy_of(i)], attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: None | int | Iterable[int] = None) -> None:
        """Set ``attr_name`` on the copies of the sub-environments (each copy once)."""
        for j in sorted({self.copy_of(i) for i in self._indices(indices)}):
            setattr(self.envs[j], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call ``method_name`` once on each copy the sub-environments belong to; one result per
        sub-environment (a copy's result repeated for each of its followers)."""
        idx = self._indices(indices)
        results = {}
        for j in sorted({self.copy_of(i) for i in idx}):
            results[j] = getattr(self.envs[j], method_name)(*method_args, **method_kwargs)
        return [results[self.copy_of(i)] for i in idx]

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        """Whether each sub-environment's copy is an instance of ``wrapper_class`` (PettingZoo envs
        are not gymnasium wrappers, so normally ``False``)."""
        return [isinstance(self.envs[self.copy_of(i)], wrapper_class) for i in self._indices(indices)]

    def get_images(self) -> list[np.ndarray | None]:
        """One frame per sub-environment (the frame of its copy), if the copies render ``rgb_array``."""
        frames = [env.render() for env in self.envs]
        return [frames[self.copy_of(i)] for i in range(self.num_envs)]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """The copies' frames tiled into one image (``render_mode="rgb_array"``), else ``None``
        (``"human"`` copies draw their own windows)."""
        mode = mode or self.render_mode
        if self.render_mode is None or mode is None:
            return None
        frames = [env.render() for env in self.envs]
        if self.render_mode != "rgb_array" or any(f is None for f in frames):
            return None
        return tile_images(frames)


class VectorFollowerVecEnv(_EnvFollowerLayout, VecEnv):
    """The vector env (:func:`formation_env.leader_follower_v0.vector_env`) as one SB3 ``VecEnv``
    over env × follower: ``num_envs = n_envs · n_followers``, sub-environment ``i`` is follower
    ``i % n`` of env ``i // n``, exactly the layout, spaces, action map, dones, infos and seeding
    of :class:`FollowerVecEnv` (see the module docstring), with every env stepped in one call.

    ``task``: a :class:`baselines.rl.tasks.Task` (its world must be kinematic), or ``None`` and
    ``env_kwargs`` for ``vector_env``. A leader or start mixture of the task is honoured per env:
    the vector env keeps one copy of a program it cannot evaluate in arrays per env (its
    :class:`~formation_env.leaders.BatchedLeader`), reset with that env's own generator, so
    env ``j`` draws its programs and starts as a single env of the task seeded alike.

    ``infos[i]`` holds ``terminal_observation`` and ``TimeLimit.truncated`` when the episode of
    its env ended, and nothing else (one small dict per sub-environment and step is what SB3
    needs); the env's figures of the last step are in :attr:`last_infos` as the vector env's
    arrays (``local_error`` ``(n_envs, n_followers)`` m, ``collision``, …).
    """

    def __init__(
        self,
        task: Any = None,
        n_envs: int = 1,
        history: int = 1,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        integer("n_envs", n_envs, minimum=1)
        if task is not None and env_kwargs:
            raise ValueError("give either task or env_kwargs, not both")
        if task is not None:
            if getattr(task, "dynamics", "kinematic") != "kinematic":
                raise ValueError(
                    f"the vector env steps the kinematic world only; this task's dynamics is {task.dynamics!r} "
                    "(train it on FollowerVecEnv)"
                )
            kwargs = task.env_kwargs()
        else:
            kwargs = dict(env_kwargs or {})
        self.env = leader_follower_v0.vector_env(int(n_envs), **kwargs)
        self.agents: list[str] = list(self.env.possible_agents)
        self.n_copies = self.env.num_envs
        self.n_agents = len(self.agents)
        self.single_observation_space: spaces.Box = self.env.single_observation_space
        self.robot_action_space: spaces.Box = self.env.single_action_space
        self.obs_size = int(np.prod(self.single_observation_space.shape))
        self.history = int(history)
        n = self.n_copies * self.n_agents
        self._history = ObservationHistory(n, self.obs_size, self.history)
        self._centre, self._half = action_scaling(self.robot_action_space)
        self._actions = np.zeros((n, 2), dtype=np.float32)
        self._seed: int | None = None
        self.episode_steps = np.zeros(self.n_copies, dtype=np.int64)
        self.episodes = np.zeros(self.n_copies, dtype=np.int64)
        self.env_time = 0.0  #: wall time (s) in step_wait and reset
        self.last_infos: dict[str, Any] = {}
        super().__init__(n, stacked_space(self.single_observation_space, self.history), NORMALISED_ACTIONS)

    # --- VecEnv API ---------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next :meth:`reset`: env ``j`` gets ``seed + j``; returns each sub-env's env seed."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._seed = int(seed)
        return [self._seed + self.copy_of(i) for i in range(self.num_envs)]

    def reset(self) -> np.ndarray:
        t0 = time.perf_counter()
        if any(self._options):
            raise ValueError(f"the vector env's reset takes no options, got {self._options[0]!r}")
        obs, infos = self.env.reset(seed=self._seed)
        self._seed = None
        self._reset_seeds()
        self._reset_options()
        self._history.fill(slice(None), obs.reshape(self.num_envs, self.obs_size))
        self.episode_steps[:] = 0
        self.last_infos = infos
        self.reset_infos = [{} for _ in range(self.num_envs)]
        out = self._history.buffer.copy()
        self.env_time += time.perf_counter() - t0
        return out

    def step_async(self, actions: np.ndarray) -> None:
        np.copyto(self._actions, np.asarray(actions, dtype=np.float32).reshape(self.num_envs, 2))

    def step_wait(self):
        t0 = time.perf_counter()
        n, size = self.n_agents, self.obs_size
        robot = np.clip(self._actions, -1.0, 1.0)
        robot *= self._half
        robot += self._centre
        obs, rewards, terminated, truncated, infos = self.env.step(robot.reshape(self.n_copies, n, 2))
        done_env = terminated | truncated
        self.episode_steps += 1
        dones = np.repeat(done_env, n)
        sub_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if done_env.any():
            ended = np.flatnonzero(done_env)
            last = obs.copy()
            last[ended] = infos["final_obs"][ended]
            stacked = self._history.push(last.reshape(self.num_envs, size))
            rows = (ended[:, None] * n + np.arange(n)).ravel()
            for r in rows:
                j = r // n
                sub_infos[r]["terminal_observation"] = stacked[r].copy()
                sub_infos[r]["TimeLimit.truncated"] = bool(truncated[j])
            self._history.fill(rows, obs[ended].reshape(-1, size))
            self.episodes[ended] += 1
            self.episode_steps[ended] = 0
        else:
            self._history.push(obs.reshape(self.num_envs, size))
        self.last_infos = infos
        out = (self._history.buffer.copy(), rewards.reshape(-1).astype(np.float32), dones, sub_infos)
        self.env_time += time.perf_counter() - t0
        return out

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices: None | int | Iterable[int] = None) -> list[Any]:
        """``attr_name`` of the vector env, once per sub-environment (``render_mode``: ``None``, it
        does not render)."""
        value = getattr(self.env, attr_name, None) if attr_name == "render_mode" else getattr(self.env, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: None | int | Iterable[int] = None) -> None:
        """Set ``attr_name`` on the vector env (shared by every sub-environment)."""
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call ``method_name`` once on the vector env; its result repeated per sub-environment."""
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        """``False`` for every sub-environment: the vector env wraps nothing."""
        return [isinstance(self.env, wrapper_class) for _ in self._indices(indices)]

    def get_images(self) -> list[np.ndarray | None]:
        """The vector env does not render: ``None`` per sub-environment."""
        return [None] * self.num_envs

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """The vector env does not render: ``None``."""
        return None
