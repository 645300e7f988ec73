"""The evaluation curve of a training run, and the progress bar that shows it as it goes.

:func:`evaluation_error` runs the model's deterministic actions on fixed episodes (a ``VecEnv``
seeded alike every time, the kinematic world) and returns the mean local error (m) over every
follower and step, an episode that ends early holding its last error. :class:`EvaluationProgress`
(an SB3 callback) calls it every ``every`` timesteps and at the end, writes the points to
``eval_curve.csv`` and shows the last one on a ``tqdm`` progress bar.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

#: the fixed episodes' seed
EVAL_SEED = 10_000


def local_errors(venv: Any, step_infos: list[dict[str, Any]]) -> np.ndarray:
    """Every sub-environment's local error (m) at the last step (before an automatic reset): from
    the vector env's arrays, or from the step's infos (:class:`~baselines.rl.vec_env.FollowerVecEnv`)."""
    if hasattr(venv, "local_errors"):
        return venv.local_errors()
    infos = getattr(venv, "last_infos", None)
    if infos is not None:
        return np.asarray(infos.get("final_info", infos)["local_error"], dtype=np.float64).reshape(-1)
    return np.array([info["local_error"] for info in step_infos], dtype=np.float64)


def evaluation_error(model: Any, venv: Any, steps: int) -> tuple[float, int]:
    """``(mean local error m, sub-environments ended early)`` of ``model``'s deterministic
    actions over the first ``steps`` steps of ``venv`` after ``venv.seed(EVAL_SEED)``."""
    venv.seed(EVAL_SEED)
    obs = venv.reset()
    alive = np.ones(venv.num_envs, dtype=bool)
    last = np.zeros(venv.num_envs)
    total, early = 0.0, 0
    for t in range(steps):
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, dones, infos = venv.step(actions)
        errors = local_errors(venv, infos)
        last[alive] = errors[alive]
        total += float(last.mean())
        ended = alive & dones
        if t < steps - 1:
            early += int(ended.sum())
        alive &= ~ended
    return total / steps, early


class EvaluationProgress(BaseCallback):
    """A progress bar over ``total`` timesteps with the evaluation error every ``every`` timesteps
    (0: none) on ``make_eval_env()``'s fixed episodes of ``steps`` steps; the curve goes to ``csv_path``."""

    def __init__(self, total: int, every: int, make_eval_env: Callable[[], Any], steps: int,
                 csv_path: Path | None = None, bar: bool = True) -> None:
        super().__init__()
        self.total, self.every, self.steps = int(total), int(every), int(steps)
        self.make_eval_env, self.csv_path, self.show = make_eval_env, csv_path, bar
        self.points: list[dict[str, float]] = []
        self.seconds = 0.0  #: wall time spent evaluating
        self._next = 0
        self._env = None
        self._bar = None
        self._t0 = 0.0

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        if self.show:
            from tqdm import tqdm  # noqa: PLC0415 (SB3's progress-bar dependency)

            self._bar = tqdm(total=self.total, unit="step", dynamic_ncols=True)

    def _record(self) -> None:
        t0 = time.perf_counter()
        if self._env is None:
            self._env = self.make_eval_env()
        error, early = evaluation_error(self.model, self._env, self.steps)
        self.seconds += time.perf_counter() - t0
        point = {"timesteps": int(self.model.num_timesteps), "eval_error_m": error, "early_ends": early,
                 "wall_s": time.perf_counter() - self._t0}
        self.points.append(point)
        if self._bar is not None:
            self._bar.set_postfix_str(f"eval error {error:.4f} m ({early} early ends)")
        if self.csv_path is not None:
            with open(self.csv_path, "w", newline="", encoding="utf-8") as f:
                writer = csv.DictWriter(f, fieldnames=list(point))
                writer.writeheader()
                writer.writerows(self.points)

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.update(self.model.num_timesteps - self._bar.n)
        if self.every and self.model.num_timesteps >= self._next:
            self._record()
            self._next = self.model.num_timesteps + self.every
        return True

    def _on_training_end(self) -> None:
        if self.every:
            self._record()
        if self._bar is not None:
            self._bar.update(self.model.num_timesteps - self._bar.n)
            self._bar.close()
        if self._env is not None:
            self._env.close()
