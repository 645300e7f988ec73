"""Run a policy in an env for one episode and record what happened (SI units)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formation_env.plotting import EpisodeRecord, EpisodeRecorder

#: ``policy(observations, infos) -> actions``; only privileged baselines read the infos
Policy = Callable[[dict[str, np.ndarray], dict[str, Any]], dict[str, Any]]


@dataclass
class EpisodeResult:
    """One episode: its record, the frames rendered (if any) and a short summary."""

    record: EpisodeRecord
    frames: list[np.ndarray] = field(default_factory=list)
    steps: int = 0
    returns: dict[str, float] = field(default_factory=dict)
    collided: bool = False
    terminated: bool = False

    @property
    def final_error(self) -> float:
        """Largest local formation error (m) at the end of the episode."""
        return float(self.record.local_error[-1].max())


class ProgressBar:
    """A one-line text progress bar on stderr (silent when ``enabled`` is false)."""

    def __init__(self, total: int, label: str = "", enabled: bool = True, width: int = 30) -> None:
        self.total, self.label, self.enabled, self.width = max(1, total), label, enabled, width
        self.start = time.perf_counter()
        self._last = -1

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        filled = int(self.width * min(done, self.total) / self.total)
        if filled == self._last and done < self.total:
            return
        self._last = filled
        elapsed = time.perf_counter() - self.start
        bar = "#" * filled + "-" * (self.width - filled)
        sys.stderr.write(f"\r{self.label} [{bar}] {done}/{self.total} {elapsed:5.1f} s")
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    def close(self, done: int) -> None:
        if self.enabled and done < self.total:
            self.update(self.total)


def run_episode(
    env: Any,
    policy: Policy,
    seed: int | None = None,
    render: bool = False,
    progress: bool = False,
) -> EpisodeResult:
    """Reset ``env`` (a ``leader_follower_v0`` parallel env) with ``seed`` and run ``policy``
    until the episode ends, recording poses, desired points and errors every step."""
    base = env.unwrapped
    spec = base.spec
    recorder = EpisodeRecorder(
        [spec.formation.parents(k) for k in range(1, spec.formation.n_robots)], spec.robot.d, spec.robot.body_radius
    )
    if hasattr(policy, "reset"):
        policy.reset(seed)
    obs, infos = env.reset(seed=seed)
    frames: list[np.ndarray] = []
    returns = dict.fromkeys(env.possible_agents, 0.0)

    def sample(infos: dict) -> None:
        agents = env.possible_agents
        recorder.append(
            base.cycle * spec.dt,
            base.poses(),
            base.desired_points(),
            [infos[a]["local_error"] for a in agents],
            [infos[a]["global_error"] for a in agents],
        )
        if render:
            frame = env.render()
            if frame is not None:
                frames.append(frame)

    sample(infos)
    bar = ProgressBar(spec.max_cycles, "episode", enabled=progress)
    collided = terminated = False
    steps = 0
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step(policy(obs, infos))
        steps += 1
        for agent, r in rewards.items():
            returns[agent] += r
        collided |= any(info["collision"] for info in infos.values())
        terminated |= any(terms.values())
        sample(infos)
        bar.update(steps)
    bar.close(steps)
    return EpisodeResult(recorder.to_record(), frames, steps, returns, collided, terminated)
