"""Run a policy in an env for one episode and record what happened (SI units).

:func:`run_episode` returns an :class:`EpisodeResult`: the
:class:`~formation_env.apps.plotting.EpisodeRecord` (poses, desired points, errors)
and an :class:`EpisodeTrace` of what :mod:`formation_env.metrics` needs (the
commands sent, the leader's input, separations, contact and saturation flags).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formation_env.apps.plotting import EpisodeRecord, EpisodeRecorder

#: ``policy(observations, infos) -> actions``; only privileged baselines read the infos
Policy = Callable[[dict[str, np.ndarray], dict[str, Any]], dict[str, Any]]


@dataclass(eq=False)
class EpisodeTrace:
    """Per-sample data of one episode for :func:`formation_env.metrics.episode_metrics`.

    ``T`` samples (the start, then one after every step) of ``F`` followers, SI units:

    * ``t`` — ``(T,)`` sample times (s); ``local_error``, ``global_error`` — ``(T, F)`` (m);
    * ``actions`` — ``(T − 1, F, 2)``: the ``(v m/s, ω rad/s)`` each follower's policy
      sent at each step, before the env clipped them;
    * ``leader_input`` — ``(T, 2)``: the leader's ``(v0 m/s, ω0 rad/s)`` over the step that
      ended at each sample (``(0, 0)`` at the start);
    * ``min_center_distance`` — ``(T, F)``: each follower's centre distance to its
      nearest robot (m); ``collision``, ``saturated`` — ``(T, F)`` booleans from the infos
      (contact; the wheels hit their speed limit over the step);
    * ``v_max`` (m/s), ``omega_max`` (rad/s): the action box; ``dt`` (s): control period;
      ``leader_input_sup``: ``env.unwrapped.leader_input_sup`` at the end.
    """

    t: np.ndarray
    local_error: np.ndarray
    global_error: np.ndarray
    actions: np.ndarray
    leader_input: np.ndarray
    min_center_distance: np.ndarray
    collision: np.ndarray
    saturated: np.ndarray
    v_max: float
    omega_max: float
    dt: float
    leader_input_sup: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T, F = np.shape(self.local_error)
        expected = {
            "t": (T,), "global_error": (T, F), "actions": (T - 1, F, 2), "leader_input": (T, 2),
            "min_center_distance": (T, F), "collision": (T, F), "saturated": (T, F),
        }
        for name, shape in expected.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {np.shape(getattr(self, name))}")

    @property
    def n_steps(self) -> int:
        """Steps taken (``T − 1``)."""
        return int(self.actions.shape[0])


class TraceRecorder:
    """Collects the :class:`EpisodeTrace` data of one episode, one sample per step."""

    def __init__(self, agents: list[str]) -> None:
        self.agents = list(agents)
        self._t: list[float] = []
        self._local: list[list[float]] = []
        self._global: list[list[float]] = []
        self._actions: list[np.ndarray] = []
        self._u0: list[tuple[float, float]] = []
        self._distance: list[list[float]] = []
        self._collision: list[list[bool]] = []
        self._saturated: list[list[bool]] = []

    def sample(self, t: float, infos: dict[str, dict[str, Any]]) -> None:
        """Add the infos of one sample at time ``t`` (s)."""
        rows = [infos[a] for a in self.agents]
        self._t.append(float(t))
        self._local.append([r["local_error"] for r in rows])
        self._global.append([r["global_error"] for r in rows])
        v0, w0 = rows[0]["leader_input"]
        self._u0.append((float(v0), float(w0)))
        self._distance.append([r["min_center_distance"] for r in rows])
        self._collision.append([bool(r["collision"]) for r in rows])
        self._saturated.append([bool(r["saturated"]) for r in rows])

    def action(self, actions: dict[str, Any]) -> None:
        """Add the commands sent at one step (copied)."""
        self._actions.append(np.array([np.asarray(actions[a], dtype=np.float64).reshape(2) for a in self.agents]))

    def to_trace(self, v_max: float, omega_max: float, dt: float, sup: dict[str, float]) -> EpisodeTrace:
        F = len(self.agents)
        actions = np.stack(self._actions) if self._actions else np.zeros((0, F, 2))
        return EpisodeTrace(
            t=np.array(self._t, dtype=np.float64),
            local_error=np.array(self._local, dtype=np.float64).reshape(-1, F),
            global_error=np.array(self._global, dtype=np.float64).reshape(-1, F),
            actions=actions,
            leader_input=np.array(self._u0, dtype=np.float64).reshape(-1, 2),
            min_center_distance=np.array(self._distance, dtype=np.float64).reshape(-1, F),
            collision=np.array(self._collision, dtype=bool).reshape(-1, F),
            saturated=np.array(self._saturated, dtype=bool).reshape(-1, F),
            v_max=float(v_max),
            omega_max=float(omega_max),
            dt=float(dt),
            leader_input_sup=dict(sup),
        )


@dataclass
class EpisodeResult:
    """One episode: its record, the frames rendered (if any), a short summary and the
    :class:`EpisodeTrace` for metrics."""

    record: EpisodeRecord
    frames: list[np.ndarray] = field(default_factory=list)
    steps: int = 0
    returns: dict[str, float] = field(default_factory=dict)
    collided: bool = False
    terminated: bool = False
    trace: EpisodeTrace | None = None

    @property
    def final_error(self) -> float:
        """Largest local formation error (m) at the end of the episode."""
        return float(self.record.local_error[-1].max())


class ProgressBar:
    """A one-line text progress bar on stderr (silent when ``enabled`` is false).

    ``total`` counts the work units (episodes, steps) and ``phases`` the named
    phases that follow them (writing tables, plotting): the bar reaches 100 %
    only when the last phase has finished (:meth:`close`), and the phase under
    way is shown beside the bar (:meth:`phase`).
    """

    def __init__(self, total: int, label: str = "", enabled: bool = True, width: int = 30,
                 phases: int = 0) -> None:
        self.units, self.phases = max(1, total), max(0, int(phases))
        self.total = self.units + self.phases
        self.label, self.enabled, self.width = label, enabled, width
        self.start = time.perf_counter()
        self._last = -1
        self._done = 0
        self._phases_done = 0
        self._note = ""
        self._in_phase = False
        self._shown = 0

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        done = min(self._done, self.total)
        filled = int(self.width * done / self.total)
        if filled == self._last and done < self.total and not force:
            return
        self._last = filled
        elapsed = time.perf_counter() - self.start
        bar = "#" * filled + "-" * (self.width - filled)
        units = min(self._done, self.units) if not self.phases else min(self._done - self._phases_done, self.units)
        text = f"{self.label} [{bar}] {units}/{self.units} {elapsed:5.1f} s"
        if self._note:
            text += f"  {self._note}"
        pad = " " * max(0, self._shown - len(text))
        self._shown = len(text)
        sys.stderr.write(f"\r{text}{pad}")
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    def update(self, done: int) -> None:
        """``done`` work units (of ``total``) are finished."""
        self._done = min(int(done), self.units) + self._phases_done
        self._draw()

    def phase(self, note: str) -> None:
        """A named phase begins (the previous one, if any, is finished); shown beside the bar."""
        if self._in_phase and self._phases_done < self.phases:
            self._phases_done += 1
            self._done += 1
        self._in_phase = True
        self._note = note + " …"
        self._draw(force=True)

    def close(self, done: int | None = None) -> None:
        """Everything is finished: draw the full bar (once)."""
        if not self.enabled or self._done >= self.total:
            self._done = self.total
            return
        self._phases_done = self.phases
        self._done = self.total
        self._note = "done" if self.phases else ""
        self._draw(force=True)


# --- outputs ---------------------------------------------------------------------------------------
def _writable_dir(path: Path, what: str) -> None:
    """``ValueError`` unless ``path`` (a folder to be created or written into) can be: its nearest
    existing ancestor must be a writable folder."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ValueError(f"{what}: {probe} exists and is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{what}: folder {probe} is not writable")
    try:  # the permission bits do not tell everything (root, read-only or virtual file systems)
        fd, name = tempfile.mkstemp(dir=probe, prefix=".write-probe-")
    except OSError as err:
        raise ValueError(f"{what}: cannot write into folder {probe} ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(name)


def check_output_dir(path: str | Path, flag: str = "--out") -> Path:
    """The output folder ``path`` as a :class:`~pathlib.Path`, checked before any work is done:
    ``ValueError`` naming ``flag`` if it is empty, exists and is not a folder, or cannot be created
    or written into."""
    if str(path) == "":
        raise ValueError(f"{flag} must name a folder, got ''")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{flag} {out}: exists and is not a folder")
    _writable_dir(out, f"{flag} {out}")
    return out


def check_output_file(path: str | Path, suffixes: tuple[str, ...], flag: str = "--out") -> Path:
    """The output file ``path``, checked before any work is done: ``ValueError`` naming ``flag`` if
    its suffix is not one of ``suffixes`` (lower case, with the dot), it is an existing folder, or
    its folder cannot be created or written into."""
    out = Path(path)
    if out.suffix.lower() not in suffixes:
        raise ValueError(f"{flag} {str(path)!r}: the file must end in {' or '.join(suffixes)}")
    if out.is_dir():
        raise ValueError(f"{flag} {out}: is a folder, not a file")
    if out.exists() and not os.access(out, os.W_OK):
        raise ValueError(f"{flag} {out}: the file is not writable")
    _writable_dir(out.parent, f"{flag} {out}")
    return out


def clear_owned(out: Path, patterns: tuple[str, ...]) -> list[Path]:
    """Delete the files in folder ``out`` a run writes (glob ``patterns``), left by an earlier run,
    so that the folder holds only this run's results; return what was deleted. Nothing else in
    ``out`` is touched."""
    removed: list[Path] = []
    if not out.is_dir():
        return removed
    for pattern in patterns:
        for path in sorted(out.glob(pattern)):
            if path.is_file():
                path.unlink()
                removed.append(path)
    return removed


def run_episode(
    env: Any,
    policy: Policy,
    seed: int | None = None,
    render: bool = False,
    progress: bool = False,
) -> EpisodeResult:
    """Reset ``env`` (a ``leader_follower_v0`` parallel env) with ``seed`` and run ``policy``
    until the episode ends, recording poses, desired points and errors every step (the
    ``record``) and the commands, leader input, separations and flags (the ``trace``)."""
    base = env.unwrapped
    spec = base.spec
    recorder = EpisodeRecorder.for_env(env)
    if hasattr(policy, "reset"):
        policy.reset(seed)
    obs, infos = env.reset(seed=seed)
    tracer = TraceRecorder(env.possible_agents)
    frames: list[np.ndarray] = []
    returns = dict.fromkeys(env.possible_agents, 0.0)

    def sample(infos: dict) -> None:
        recorder.sample(env, infos)
        tracer.sample(base.cycle * spec.dt, infos)
        if render:
            frame = env.render()
            if frame is not None:
                frames.append(frame)

    sample(infos)
    bar = ProgressBar(spec.max_cycles, "episode", enabled=progress)
    collided = terminated = False
    steps = 0
    while env.agents:
        actions = policy(obs, infos)
        obs, rewards, terms, truncs, infos = env.step(actions)
        tracer.action(actions)
        steps += 1
        for agent, r in rewards.items():
            returns[agent] += r
        collided |= any(info["collision"] for info in infos.values())
        terminated |= any(terms.values())
        sample(infos)
        bar.update(steps)
    bar.close(steps)
    space = env.action_space(env.possible_agents[0])
    trace = tracer.to_trace(float(space.high[0]), float(space.high[1]), spec.dt, base.leader_input_sup)
    return EpisodeResult(recorder.to_record(), frames, steps, returns, collided, terminated, trace)
