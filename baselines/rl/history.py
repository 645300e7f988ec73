"""Observation history: the last ``history`` observations of each follower, side by side.

A single observation holds the parents' poses but not their velocities, so a
policy that sees only one cannot tell a moving leader from a resting one.
Stacking the last ``K`` observations lets it infer the motion from the
differences. The stacked vector is ``[o(t−K+1), …, o(t−1), o(t)]``, oldest
first, ``K · 16`` entries; at the start of an episode the missing past is
filled with **repeats of the first observation** (the robots as if at rest
before the episode), not zeros, so a stacked vector always holds real poses.
``history=1`` is the plain observation.

The learner's adapter (:class:`baselines.rl.vec_env.FollowerVecEnv`) and the
torch-free policy (:class:`baselines.learned.NumpyMLPPolicy`) use this same
class, so training and inference stack identically. Numpy only.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from formation_env.validation import integer


def stacked_space(space: spaces.Box, history: int) -> spaces.Box:
    """The ``Box`` of ``history`` stacked observations of ``space`` (the same space for 1)."""
    if history == 1:
        return space
    return spaces.Box(
        low=np.tile(space.low, history), high=np.tile(space.high, history), dtype=space.dtype
    )


class ObservationHistory:
    """Rolling stacks of ``history`` observations of size ``obs_size`` for ``rows`` followers.

    ``buffer`` (``rows × history·obs_size``, ``float32``) holds the stacks; :meth:`fill`
    starts rows afresh (repeats of one observation), :meth:`push` shifts every row by one
    observation and appends the new ones.
    """

    def __init__(self, rows: int, obs_size: int, history: int = 1, dtype: type = np.float32) -> None:
        integer("history", history, minimum=1)
        self.rows, self.obs_size, self.history = int(rows), int(obs_size), int(history)
        self.buffer = np.zeros((self.rows, self.history * self.obs_size), dtype=dtype)

    def fill(self, rows: slice | np.ndarray | list[int], obs: np.ndarray) -> None:
        """Start ``rows`` afresh: every slot of their stacks holds ``obs`` (``len(rows) × obs_size``)."""
        view = self.buffer[rows].reshape(-1, self.history, self.obs_size)
        view[:] = np.asarray(obs, dtype=self.buffer.dtype).reshape(-1, 1, self.obs_size)
        self.buffer[rows] = view.reshape(-1, self.history * self.obs_size)

    def push(self, obs: np.ndarray) -> np.ndarray:
        """Append one observation per row (``rows × obs_size``), dropping the oldest; returns ``buffer``."""
        size = self.obs_size
        if self.history > 1:
            self.buffer[:, :-size] = self.buffer[:, size:]
        self.buffer[:, -size:] = obs
        return self.buffer
