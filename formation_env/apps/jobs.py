"""One episode of the comparison, by name: what a worker process (local or Ray) runs.

A :class:`Job` names everything an episode needs (policy, leader program, start, seed,
length, world), so that any process builds the same env and policy from it and
:func:`run_job` returns the same :class:`Episode` wherever it runs. Units: metres, seconds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from baselines import make_policy
from formation_env import leader_follower_v0
from formation_env.apps.rollout import run_episode
from formation_env.leaders import Circle, FigureEight, LeaderProgram, RandomSmooth, Stop, StopAndGo, Straight
from formation_env.metrics import episode_metrics, error_norm

#: leader programs by name: a factory (a fresh program per episode) and a description
LEADERS: dict[str, tuple[Callable[[], LeaderProgram], str]] = {
    "stop": (Stop, "stopped"),
    "straight": (lambda: Straight(v=0.1), "straight, 0.1 m/s"),
    "circle_0.05": (lambda: Circle(v=0.05, radius=1.0), "circle r = 1 m, 0.05 m/s"),
    "circle_0.1": (lambda: Circle(v=0.1, radius=1.0), "circle r = 1 m, 0.1 m/s"),
    "circle_0.2": (lambda: Circle(v=0.2, radius=1.0), "circle r = 1 m, 0.2 m/s"),
    "figure8": (lambda: FigureEight(v=0.1, radius=0.45), "figure eight, 0.1 m/s"),
    "random": (RandomSmooth, "smooth random input"),
    "stop_and_go": (lambda: StopAndGo(v=0.1, radius=1.0, go=8.0, stop=4.0), "stop and go, 0.1 m/s"),
}
#: the leader-frame (global) error metrics beside the local ones: (key, unit, description)
GLOBAL_METRICS: tuple[tuple[str, str, str], ...] = (
    ("global_mean_error", "m", "time average of ‖x̃_g‖, the error to the leader-anchored formation"),
    ("global_peak_error", "m", "largest ‖x̃_g‖"),
    ("global_steady_error", "m", "time average of ‖x̃_g‖ over the final window"),
)
# --- jobs ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """One episode to run: everything a worker process needs, by name."""

    policy: str  #: label in the tables
    spec: str  #: name or path for ``baselines.make_policy``
    privileged: bool
    leader: str
    start: str
    seed: int
    max_cycles: int
    dynamics: str
    keep_record: bool


@dataclass
class Episode:
    """One episode's metrics (see :mod:`formation_env.metrics`), its ``‖x̃‖`` series and maybe its record."""

    policy: str
    privileged: bool
    leader: str
    start: str
    seed: int
    dynamics: str
    steps: int
    terminated: bool
    metrics: dict[str, Any]
    t: np.ndarray
    error: np.ndarray
    record: Any = None
    #: ``‖x̃_g(t)‖`` (m), the leader-frame (global) error norm at the times ``t``
    global_error: np.ndarray | None = None

    def row(self) -> dict[str, Any]:
        """The CSV/JSON row: identification, then every metric."""
        out = {
            "policy": self.policy, "privileged": self.privileged, "leader": self.leader, "start": self.start,
            "seed": self.seed, "dynamics": self.dynamics, "steps": self.steps, "terminated": self.terminated,
        }
        out.update(self.metrics)
        return out


def make_env(leader: str, start: str, max_cycles: int, dynamics: str = "pymunk"):
    """The comparison's env: the default ``leader_follower_v0`` with this leader program and start,
    contacts not ending the episode."""

    if leader not in LEADERS:
        raise ValueError(f"unknown leader program {leader!r}; known: {list(LEADERS)}")
    return leader_follower_v0.parallel_env(
        leader=LEADERS[leader][0](), init=start, max_cycles=max_cycles, dynamics=dynamics,
        terminate_on_collision=False,
    )


def run_job(job: Job) -> Episode:
    """Run one episode in a fresh env with a fresh policy; return its metrics."""

    env = make_env(job.leader, job.start, job.max_cycles, job.dynamics)
    policy = make_policy(job.spec, env, seed=job.seed)
    result = run_episode(env, policy, seed=job.seed)
    env.close()
    trace = result.trace
    metrics = episode_metrics(trace)
    metrics.update(global_metrics(trace))
    return Episode(
        job.policy, job.privileged, job.leader, job.start, job.seed, job.dynamics, result.steps, result.terminated,
        metrics, trace.t, error_norm(trace.local_error), result.record if job.keep_record else None,
        error_norm(trace.global_error),
    )


def global_metrics(trace: Any) -> dict[str, float]:
    """The metrics of :data:`GLOBAL_METRICS` (m): mean, peak and steady-state error of the trace's
    ``global_error`` (each follower's distance from its slot in the formation anchored at the
    leader's actual pose), by the same rules as the local ones in :mod:`formation_env.metrics`."""
    values = episode_metrics(SimpleNamespace(t=trace.t, local_error=trace.global_error))
    return {"global_mean_error": values["mean_error"], "global_peak_error": values["peak_error"],
            "global_steady_error": values["steady_error"]}
