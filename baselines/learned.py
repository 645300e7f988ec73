"""A learned follower policy, run with numpy alone (no torch).

``NumpyMLPPolicy.for_env(env, path=...)`` reads a ``.npz`` written by
:func:`baselines.rl.export.export_policy` (the deterministic actor of an SB3
PPO or SAC ``MlpPolicy``) and checks that the env's observations fit it, as
every policy is built (:class:`baselines.policy.Policy`); in two steps,
``NumpyMLPPolicy.load(path).bind_env(env)``. ``policy(obs) -> {agent: (v m/s,
ω rad/s)}`` evaluates all followers in one batch:

1. stack each follower's last ``history`` observations, oldest first (the
   first observation of an episode repeated for the missing past;
   :mod:`baselines.rl.history`);
2. normalise them with the exported statistics, if any:
   ``clip((o − mean) / sqrt(var + eps), ±clip)``;
3. the MLP: hidden layers with the exported activation, a linear output;
4. the output map of ``predict(deterministic=True)``: PPO clips the mean to
   ``[−1, 1]``, SAC takes its ``tanh``;
5. ``a ∈ [−1, 1]`` to robot units: ``low + (a + 1)/2 · (high − low)``, as
   :class:`baselines.rl.vec_env.FollowerVecEnv` does during training.

``reset()`` clears the history; call it at the start of every episode.

``policy.batch(obs)`` is the same policy over a whole batch of envs, ``obs`` of shape
``(num_envs, n_followers, 16)`` as :func:`formation_env.leader_follower_v0.vector_env`
returns them, answering ``(num_envs, n_followers, 2)`` ``(v m/s, ω rad/s)``: one pass of the
MLP over every follower of every env. A policy with a history keeps one stack per env and
follower; ``batch(obs, fresh=mask)`` starts the envs of ``mask`` afresh (those whose episode
began with this observation, the vector env's ``_final_obs`` after an autoreset), and the first
call, or :meth:`NumpyMLPPolicy.reset_batch`, starts them all. Each row equals the dict
interface on that env's followers (``tests/test_vector_training.py``).

A policy is trained on one formation, which its file records (``env_json``); ``for_env``
(and ``bind_env``) refuses an env of another formation with a ``ValueError`` unless
``allow_other_formation=True``, which warns with :class:`OtherFormationWarning` instead (as
does a file that records no formation). Files are checked on load
(:mod:`baselines.policy_file`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from baselines.checks import check_agents
from baselines.policy_file import FORMAT, PolicyFileError, check_policy_arrays, read_policy_arrays
from baselines.rl.history import ObservationHistory
from formation_env.formation import PRESETS, FormationSpec, preset
from formation_env.observation import check_observation

#: what a formation-general policy file records as its training formation (``baselines.rl.general``)
FORMATION_GENERAL = "general"

__all__ = ["FORMAT", "FORMATION_GENERAL", "NumpyMLPPolicy", "OtherFormationWarning", "PolicyFileError"]


class OtherFormationWarning(UserWarning):
    """A learned policy serves a formation other than the one its file records it was trained
    on, or its file records none. Filter it with ``warnings.simplefilter("ignore",
    OtherFormationWarning)`` (or ``"error"`` to refuse)."""


def _same_geometry(a: FormationSpec, b: FormationSpec, tol: float = 1e-9) -> bool:
    """Whether two formations have the same parents and desired points (m), whatever their names."""
    if a.n_followers != b.n_followers:
        return False
    return all(
        fa.parents == fb.parents and math.dist(fa.desired, fb.desired) <= tol
        for fa, fb in zip(a.followers, b.followers)
    )

_ACTIVATIONS = {
    "tanh": np.tanh,
    "relu": lambda x: np.maximum(x, 0.0),
    "elu": lambda x: np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0))),
    "silu": lambda x: x / (1.0 + np.exp(-x)),
}


class NumpyMLPPolicy:
    """The exported deterministic actor of an SB3 MLP policy (see the module docstring)."""

    label = "learned"

    def __init__(self, arrays: dict[str, np.ndarray], source: str = "") -> None:
        """The policy of an exported file's ``arrays`` (``source``: its path, for messages);
        :class:`~baselines.policy_file.PolicyFileError` naming the key for any array that is
        missing or wrong (:func:`~baselines.policy_file.check_policy_arrays`)."""
        spec = check_policy_arrays(arrays, source)
        # float64 weights: the matmuls are tiny and match torch's float32 to ~1e-7
        self.weights: list[np.ndarray] = spec["weights"]  # (in, out) per layer
        self.biases: list[np.ndarray] = spec["biases"]
        self.activation: str = spec["activation"]
        self._act = _ACTIVATIONS[self.activation]
        self.output: str = spec["output"]
        self.mean_clip: float = spec["mean_clip"]
        self.history: int = spec["history"]
        self.obs_size: int = spec["obs_size"]
        self.n_inputs = self.weights[0].shape[0]
        self.action_low: np.ndarray = spec["action_low"]
        self.action_high: np.ndarray = spec["action_high"]
        self._centre = 0.5 * (self.action_high + self.action_low)
        self._half = 0.5 * (self.action_high - self.action_low)
        self.obs_norm: bool = spec["obs_norm"]
        if self.obs_norm:
            self.obs_mean = spec["obs_mean"]
            self.obs_scale = spec["obs_scale"]
            self.obs_clip = spec["obs_clip"]
        self.algo: str = spec["algo"]
        self.env_settings: dict[str, Any] = spec["env_settings"]
        self.metadata: dict[str, Any] = spec["metadata"]
        self.source = source
        self.agents: list[str] = []
        self.diagnostics: dict[str, Any] = {}  #: nothing to report
        self._rows: dict[str, int] = {}
        self._history: ObservationHistory | None = None
        self._started = np.zeros(0, dtype=bool)  #: per follower: its stack holds this episode's observations
        self._batch_history: ObservationHistory | None = None  #: stacks of :meth:`batch`, one per env × follower

    # --- construction -------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> NumpyMLPPolicy:
        """Read an exported ``.npz`` (no pickle) and check every array:
        :class:`~baselines.policy_file.PolicyFileError` (a ``ValueError``) naming the file, and
        the key, for a missing, truncated, empty or non-zip file, a missing key or a wrong array."""
        path = Path(path)
        return cls(read_policy_arrays(path), source=str(path))

    @property
    def trained_formation(self) -> FormationSpec | None:
        """The formation the file records the policy was trained on (its ``env_json``
        ``"formation"``, a preset name), or ``None`` if it records none this package knows."""
        name = self.env_settings.get("formation")
        if not isinstance(name, str) or name not in PRESETS:
            return None
        return preset(name)

    def check_formation(self, formation: FormationSpec, *, allow_other_formation: bool = False) -> None:
        """Check ``formation`` against the one the policy was trained on (by what its file records):

        * the same geometry (parents and desired points; the name does not matter): silent;
        * another formation: ``ValueError`` naming both, unless ``allow_other_formation``, then
          an :class:`OtherFormationWarning` (the shipped triangle policy, for one, fails on the
          other presets: large errors and collisions);
        * the file records no known formation: an :class:`OtherFormationWarning` (it cannot be
          checked);
        * the file records ``"general"`` (trained on every preset and random formations,
          ``formation-env train --formation general``): silent, any formation."""
        if self.env_settings.get("formation") == FORMATION_GENERAL:
            return
        trained = self.trained_formation
        who = f"the policy {self.source or '(arrays)'}"
        if trained is None:
            recorded = self.env_settings.get("formation")
            warnings.warn(
                f"{who} records no training formation this package knows ({recorded!r}), so it cannot be "
                f"checked against the {formation.name!r} formation it is used for",
                OtherFormationWarning, stacklevel=3,
            )
            return
        if _same_geometry(trained, formation):
            return
        message = (
            f"{who} was trained on the {trained.name!r} formation; this env's formation is {formation.name!r} "
            "with other parents or desired points, where it has never been tried"
        )
        if not allow_other_formation:
            raise ValueError(message + " (pass allow_other_formation=True to use it anyway, with a warning)")
        warnings.warn(message, OtherFormationWarning, stacklevel=3)

    @classmethod
    def for_env(cls, env: Any, path: str | Path, *, allow_other_formation: bool = False) -> NumpyMLPPolicy:
        """The policy of the exported file at ``path``, bound to ``env``'s followers:
        :meth:`load` then :meth:`bind_env` (every error of both)."""
        return cls.load(path).bind_env(env, allow_other_formation=allow_other_formation)

    def bind_env(self, env: Any, *, allow_other_formation: bool = False) -> NumpyMLPPolicy:
        """Bind to ``env``'s followers; ``ValueError`` if its observations or actions do not fit,
        or if its formation is not the one the policy was trained on and not
        ``allow_other_formation`` (:meth:`check_formation`). Returns ``self``."""
        agents = list(env.possible_agents)
        shape = env.observation_space(agents[0]).shape
        size = int(np.prod(shape))
        if size != self.obs_size:
            raise ValueError(
                f"the policy {self.source} takes observations of {self.obs_size} entries; this env's have {size}"
            )
        space = env.action_space(agents[0])
        if space.shape != (2,):
            raise ValueError(f"the policy acts (v, ω); this env's action space is {space}")
        spec = getattr(getattr(env, "unwrapped", env), "spec", None)
        formation = getattr(spec, "formation", None)
        if isinstance(formation, FormationSpec):
            self.check_formation(formation, allow_other_formation=allow_other_formation)
        self.bind(agents)
        return self

    def bind(self, agents: list[str]) -> NumpyMLPPolicy:
        """Serve the followers ``agents`` (one row of the batch each); clears the history."""
        self.agents = list(agents)
        self._rows = {a: i for i, a in enumerate(self.agents)}
        self._history = ObservationHistory(len(self.agents), self.obs_size, self.history, dtype=np.float64)
        self._started = np.zeros(len(self.agents), dtype=bool)
        return self

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget the observation history."""
        if self._history is not None:
            self._started[:] = False

    # --- inference ----------------------------------------------------------------------
    def normalised_actions(self, inputs: np.ndarray) -> np.ndarray:
        """The actor on a batch of (stacked) observations ``[N, history·obs_size]``: actions in
        ``[−1, 1]``, what ``model.predict(inputs, deterministic=True)`` gives."""
        x = np.asarray(inputs, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            x = x.reshape(-1, self.n_inputs)
        if self.obs_norm:
            x = np.clip((x - self.obs_mean) * self.obs_scale, -self.obs_clip, self.obs_clip)
        act = self._act
        with np.errstate(over="ignore", invalid="ignore"):  # huge finite weights: caught below
            for w, b in zip(self.weights[:-1], self.biases[:-1]):
                x = act(x @ w + b)
            x = x @ self.weights[-1] + self.biases[-1]
        if not np.all(np.isfinite(x)):
            raise ValueError(f"the policy {self.source or '(arrays)'} computed a non-finite action from finite "
                             "inputs: its weights overflow float64")
        if self.mean_clip != np.inf:
            x = np.clip(x, -self.mean_clip, self.mean_clip)
        x = np.tanh(x) if self.output == "tanh" else np.clip(x, -1.0, 1.0)
        return x.astype(np.float32)

    def to_robot(self, normalised: np.ndarray) -> np.ndarray:
        """``[−1, 1]`` actions (clipped) to ``(v m/s, ω rad/s)``, float32, as the training adapter maps them."""
        a = np.clip(np.asarray(normalised, dtype=np.float32), -1.0, 1.0)
        return (self._centre + self._half * a).astype(np.float32)

    def reset_batch(self) -> None:
        """Forget the stacks of :meth:`batch`: its next call starts every env afresh."""
        self._batch_history = None

    def _batch_rows(self, observations: Any) -> np.ndarray:
        """``(num_envs, n_followers, obs_size)`` float64 observations; ``ValueError`` for another
        shape, a non-numeric dtype, or a non-finite entry (naming the env and follower)."""
        obs = np.asarray(observations)
        if obs.dtype.kind not in "fiu":
            raise ValueError(f"batch observations must be numeric, got dtype {obs.dtype}")
        if obs.ndim != 3 or obs.shape[-1] != self.obs_size or obs.shape[0] < 1 or obs.shape[1] < 1:
            raise ValueError(
                f"batch observations must have shape (num_envs, n_followers, {self.obs_size}), got {obs.shape}"
            )
        finite = np.isfinite(obs).all(axis=-1)
        if not finite.all():
            i, k = np.argwhere(~finite)[0]
            who = self.agents[k] if k < len(self.agents) else f"follower index {k}"
            raise ValueError(f"observation of {who} in env {i} is not finite: {obs[i, k].tolist()}")
        return obs.astype(np.float64, copy=False)

    def batch(self, observations: Any, fresh: Any = None) -> np.ndarray:
        """``(v, ω)`` (m/s, rad/s, float32) of shape ``(num_envs, n_followers, 2)`` for the
        observations ``(num_envs, n_followers, obs_size)`` of a batch of envs (see the module
        docstring). ``fresh``: ``(num_envs,)`` bool, the envs whose episode starts with these
        observations (their history stacks restart); ignored without a history."""
        obs = self._batch_rows(observations)
        n_env, n_fol, size = obs.shape
        rows = obs.reshape(n_env * n_fol, size)
        if self.history == 1:
            inputs = rows
        else:
            hist = self._batch_history
            if hist is None or hist.rows != n_env * n_fol:  # first call, or another batch: all afresh
                hist = self._batch_history = ObservationHistory(n_env * n_fol, size, self.history, dtype=np.float64)
                start = np.ones(n_env, dtype=bool)
            else:
                start = np.zeros(n_env, dtype=bool) if fresh is None else np.asarray(fresh, dtype=bool)
                if start.shape != (n_env,):
                    raise ValueError(f"fresh must be {n_env} booleans (one per env), got shape {start.shape}")
            hist.push(rows)
            if start.any():
                mask = np.repeat(start, n_fol)
                hist.fill(mask, rows[mask])
            inputs = hist.buffer
        actions = self._centre + self._half * self.normalised_actions(inputs)
        return actions.reshape(n_env, n_fol, 2)

    def _observation_rows(self, agents: list[str], observations: dict[str, np.ndarray]) -> np.ndarray:
        """The agents' observations as float64 rows; ``ValueError`` naming the agent for a
        wrong shape or dtype or a non-finite entry (never a NaN command)."""
        try:
            obs = np.array([observations[a] for a in agents])
        except (ValueError, TypeError):  # ragged
            obs = None
        if (
            obs is None
            or obs.dtype.kind not in "fiu"
            or obs.shape != (len(agents), self.obs_size)
            or not np.isfinite(obs).all()
        ):
            for a in agents:  # find the bad one and say what is wrong with it
                check_observation(a, observations[a])
            raise ValueError(f"observations must be {self.obs_size} finite numbers each, got {observations!r}")
        return obs.astype(np.float64, copy=False)

    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """``(v, ω)`` (m/s, rad/s, float32) for every follower in ``observations``."""
        if self._history is None and isinstance(observations, Mapping):  # not bound yet: these followers
            self.bind(list(observations))
        check_agents(self.agents, observations, f"the learned policy {self.source}".rstrip())
        agents = [a for a in self.agents if a in observations]
        if not agents:  # no follower left to act (as every policy answers)
            return {}
        hist = self._history
        obs = self._observation_rows(agents, observations)
        if len(agents) == len(self.agents):  # the usual case: every follower, one shift of the whole buffer
            if self._started.all():
                hist.push(obs)
            else:
                fresh = ~self._started
                hist.push(obs)
                hist.fill(fresh, obs[fresh])
                self._started[:] = True
            inputs = hist.buffer
        else:  # some followers only: the others' stacks wait
            rows = np.array([self._rows[a] for a in agents], dtype=np.intp)
            buf, size = hist.buffer, self.obs_size
            old = self._started[rows]
            shifted = buf[rows]
            if self.history > 1:
                shifted[:, :-size] = shifted[:, size:]
            shifted[:, -size:] = obs
            shifted[~old] = np.tile(obs[~old], self.history)
            buf[rows] = shifted
            self._started[rows] = True
            inputs = shifted
        actions = self._centre + self._half * self.normalised_actions(inputs)  # already within [−1, 1]
        return dict(zip(agents, actions))
