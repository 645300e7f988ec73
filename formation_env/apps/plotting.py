"""Plots and animations of recorded formation episodes.

Units are SI: positions, lengths and errors in metres, headings in radians,
time in seconds. The leader (robot 0) is referenced by its centre, followers
by their output points ``p = c + d (cos θ, sin θ)``.

matplotlib and Pillow are imported only inside the functions that need them.
Figures made here are standalone :class:`matplotlib.figure.Figure` objects on
the Agg canvas (not registered with ``pyplot``), so saving works without a
display and batch plotting leaks no pyplot state. To show a plot interactively,
pass an ``ax`` from ``matplotlib.pyplot.subplots()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from formation_env.render import robot_colour

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MAX_GIF_FRAMES = 300
"""GIFs with more frames are subsampled by the smallest whole step that fits."""
GIF_COLOURS = 128
"""Size of the shared palette of a GIF."""
_FORMAT_VERSION = 1
_ERROR_KINDS = ("local", "global")
_ARRAY_FIELDS = ("t", "poses", "desired", "local_error", "global_error")


def _colour(index: int) -> tuple[float, float, float]:
    """Robot colour as matplotlib RGB in ``[0, 1]``, matching the pygame renderer."""
    r, g, b = robot_colour(index)
    return r / 255.0, g / 255.0, b / 255.0


def _robot_name(index: int) -> str:
    return "leader" if index == 0 else f"follower {index}"


# --- episode record ------------------------------------------------------------------------
@dataclass(eq=False)
class EpisodeRecord:
    """One episode sampled at ``T`` times for ``N`` robots (leader first).

    Attributes (SI units):

    * ``t`` — ``(T,)`` sample times (s), non-decreasing;
    * ``poses`` — ``(T, N, 3)`` axle centre ``x, y`` (m) and heading ``θ`` (rad);
    * ``desired`` — ``(T, N − 1, 2)`` world desired output points of the followers (m);
    * ``local_error`` — ``(T, N − 1)`` distance (m) of each output point from its
      desired point given its parents' actual poses;
    * ``global_error`` — ``(T, N − 1)`` distance (m) from the leader-anchored formation;
    * ``parents`` — ``parents[k − 1]`` are the parent indices of follower ``k``;
    * ``d`` — output-point offset (m); ``body_radius`` — robot radius ``h`` (m).

    Arrays are stored as ``float64``. Construction raises ``ValueError`` on
    inconsistent shapes, non-finite poses or times, or invalid parents.
    """

    t: np.ndarray
    poses: np.ndarray
    desired: np.ndarray
    local_error: np.ndarray
    global_error: np.ndarray
    parents: tuple[tuple[int, ...], ...]
    d: float
    body_radius: float

    def __post_init__(self) -> None:
        for name in _ARRAY_FIELDS:
            setattr(self, name, np.array(getattr(self, name), dtype=np.float64))
        self.parents = tuple(tuple(int(j) for j in p) for p in self.parents)
        self.d = float(self.d)
        self.body_radius = float(self.body_radius)
        self._validate()

    def _validate(self) -> None:
        if self.t.ndim != 1 or self.t.size == 0:
            raise ValueError(f"t must have shape (T,) with T ≥ 1, got {self.t.shape}")
        T = self.t.size
        if self.poses.ndim != 3 or self.poses.shape[0] != T or self.poses.shape[2] != 3 or self.poses.shape[1] < 1:
            raise ValueError(f"poses must have shape (T={T}, N, 3), got {self.poses.shape}")
        N = self.poses.shape[1]
        expected = {"desired": (T, N - 1, 2), "local_error": (T, N - 1), "global_error": (T, N - 1)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")
        if not np.all(np.isfinite(self.t)):
            raise ValueError("t contains NaN or infinite values")
        if np.any(np.diff(self.t) < 0.0):
            raise ValueError("t must be non-decreasing")
        if not np.all(np.isfinite(self.poses)):
            raise ValueError("poses contain NaN or infinite values")
        if len(self.parents) != N - 1:
            raise ValueError(f"parents must list {N - 1} followers, got {len(self.parents)}")
        for k, parents in enumerate(self.parents, start=1):
            if not 1 <= len(parents) <= 2 or not all(0 <= j < k for j in parents):
                raise ValueError(f"follower {k}: parents {parents} must be one or two robots in 0..{k - 1}")
        if not (math.isfinite(self.d) and self.d >= 0.0):
            raise ValueError(f"d must be finite and non-negative, got {self.d}")
        if not (math.isfinite(self.body_radius) and self.body_radius > 0.0):
            raise ValueError(f"body_radius must be positive, got {self.body_radius}")

    def __eq__(self, other: object) -> bool:
        """Exact equality of every array (NaN equals NaN), the parents, ``d`` and ``body_radius``."""
        if not isinstance(other, EpisodeRecord):
            return NotImplemented
        return (
            self.parents == other.parents
            and self.d == other.d
            and self.body_radius == other.body_radius
            and all(
                np.array_equal(getattr(self, name), getattr(other, name), equal_nan=True)
                for name in _ARRAY_FIELDS
            )
        )

    @property
    def n_steps(self) -> int:
        """Number of samples ``T``."""
        return int(self.t.size)

    @property
    def n_robots(self) -> int:
        """Number of robots ``N``, leader included."""
        return int(self.poses.shape[1])

    def reference_points(self) -> np.ndarray:
        """``(T, N, 2)`` reference points (m): the leader's centre, the followers' output points."""
        points = self.poses[:, :, :2].copy()
        theta = self.poses[:, 1:, 2]
        points[:, 1:, 0] += self.d * np.cos(theta)
        points[:, 1:, 1] += self.d * np.sin(theta)
        return points

    def save(self, path: str | Path) -> Path:
        """Write the record to a compressed ``.npz`` file (suffix added if missing); return its path."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        parents = np.full((len(self.parents), 2), -1, dtype=np.int64)
        for k, p in enumerate(self.parents):
            parents[k, : len(p)] = p
        arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
        np.savez_compressed(
            path,
            **arrays,
            parents=parents,
            d=np.float64(self.d),
            body_radius=np.float64(self.body_radius),
            format_version=np.int64(_FORMAT_VERSION),
        )
        return path

    @classmethod
    def load(cls, path: str | Path) -> EpisodeRecord:
        """Read a record written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            version = int(data["format_version"])
            if version != _FORMAT_VERSION:
                raise ValueError(f"{path}: unsupported episode record format {version}")
            parents = tuple(tuple(int(j) for j in row if j >= 0) for row in data["parents"])
            return cls(
                t=data["t"],
                poses=data["poses"],
                desired=data["desired"],
                local_error=data["local_error"],
                global_error=data["global_error"],
                parents=parents,
                d=float(data["d"]),
                body_radius=float(data["body_radius"]),
            )


class EpisodeRecorder:
    """Collects one sample per step and builds an :class:`EpisodeRecord` (SI units).

    >>> rec = EpisodeRecorder(parents=((0,), (0, 1)), d=0.04, body_radius=0.0475)
    >>> rec.append(t, poses, desired, local_error, global_error)  # doctest: +SKIP
    >>> record = rec.to_record()  # doctest: +SKIP
    """

    def __init__(self, parents: Sequence[Sequence[int]], d: float, body_radius: float) -> None:
        self.parents = tuple(tuple(int(j) for j in p) for p in parents)
        self.d = float(d)
        self.body_radius = float(body_radius)
        self._rows: dict[str, list[np.ndarray]] = {name: [] for name in ("t", "poses", "desired", "local", "global")}

    @classmethod
    def for_env(cls, env: Any) -> EpisodeRecorder:
        """A recorder for ``env``'s formation and robot (its ``unwrapped.spec``)."""
        spec = env.unwrapped.spec
        parents = [spec.formation.parents(k) for k in range(1, spec.formation.n_robots)]
        return cls(parents, spec.robot.d, spec.robot.body_radius)

    def __len__(self) -> int:
        return len(self._rows["t"])

    def sample(self, env: Any, infos: dict[str, dict[str, Any]]) -> None:
        """Add the sample of ``env`` now: its time, poses, desired points and the errors of ``infos``."""
        base, agents = env.unwrapped, env.possible_agents
        self.append(
            base.cycle * base.spec.dt,
            base.poses(),
            base.desired_points(),
            [infos[a]["local_error"] for a in agents],
            [infos[a]["global_error"] for a in agents],
        )

    def append(
        self,
        t: float,
        poses: Any,
        desired: Any,
        local_error: Any,
        global_error: Any,
    ) -> None:
        """Add one sample: time (s), ``(N, 3)`` poses, ``(N − 1, 2)`` desired points, two ``(N − 1,)`` errors (m)."""
        values = (t, poses, desired, local_error, global_error)
        for name, value in zip(self._rows, values):
            self._rows[name].append(np.array(value, dtype=np.float64))

    def clear(self) -> None:
        """Drop all samples."""
        for rows in self._rows.values():
            rows.clear()

    def to_record(self) -> EpisodeRecord:
        """The samples so far as a validated :class:`EpisodeRecord`."""
        if not self._rows["t"]:
            raise ValueError("no samples recorded")
        try:
            stacked = {name: np.stack(rows) for name, rows in self._rows.items()}
        except ValueError as err:
            raise ValueError(f"samples have inconsistent shapes: {err}") from None
        return EpisodeRecord(
            t=stacked["t"],
            poses=stacked["poses"],
            desired=stacked["desired"],
            local_error=stacked["local"],
            global_error=stacked["global"],
            parents=self.parents,
            d=self.d,
            body_radius=self.body_radius,
        )


# --- figures -------------------------------------------------------------------------------
def new_figure(figsize: tuple[float, float]) -> Figure:
    """A standalone figure on the Agg canvas (no display, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _check_record(record: Any) -> EpisodeRecord:
    if not isinstance(record, EpisodeRecord):
        raise TypeError(f"expected an EpisodeRecord, got {type(record).__name__}")
    return record


def snapshot_indices(n_steps: int, snapshots: int) -> np.ndarray:
    """``snapshots`` sample indices evenly spaced over ``0 .. n_steps − 1`` (first and last included)."""
    if snapshots < 0:
        raise ValueError(f"snapshots must be non-negative, got {snapshots}")
    if snapshots == 0:
        return np.zeros(0, dtype=int)
    return np.unique(np.round(np.linspace(0, n_steps - 1, snapshots)).astype(int))


def plot_trajectories(record: EpisodeRecord, ax: Axes | None = None, snapshots: int = 5) -> Axes:
    """Paths of every robot's reference point with robots drawn at ``snapshots`` times.

    At each snapshot the robots are discs of radius ``h`` with a heading tick,
    joined by their formation links (follower output point to parent reference
    point), with the followers' desired output points as ``+``. Line ``i`` of
    the axes is robot ``i``'s path. Axes are in metres with equal aspect.
    Returns the axes.
    """
    record = _check_record(record)
    if ax is None:
        ax = new_figure((6.0, 6.0)).add_subplot()
    refs = record.reference_points()
    for i in range(record.n_robots):
        ax.plot(refs[:, i, 0], refs[:, i, 1], color=_colour(i), lw=1.6, label=_robot_name(i), zorder=2)
    for n, index in enumerate(snapshot_indices(record.n_steps, snapshots)):
        _draw_snapshot(ax, record, refs, int(index), label_links=(n == 0))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, color="0.9", lw=0.6)
    ax.legend(loc="best", fontsize="small", framealpha=0.85)
    return ax


def _draw_snapshot(ax: Axes, record: EpisodeRecord, refs: np.ndarray, index: int, label_links: bool) -> None:
    from matplotlib.patches import Circle

    h = record.body_radius
    for k, parents in enumerate(record.parents, start=1):
        for j in parents:
            ax.plot(
                [refs[index, k, 0], refs[index, j, 0]],
                [refs[index, k, 1], refs[index, j, 1]],
                color="0.35", lw=0.8, ls="--", zorder=3,
                label="formation links" if label_links and k == 1 else None,
            )
    for i in range(record.n_robots):
        x, y, th = record.poses[index, i]
        colour = _colour(i)
        ax.add_patch(Circle((x, y), h, facecolor=colour, edgecolor="0.15", lw=0.8, alpha=0.85, zorder=4))
        ax.plot([x, x + h * math.cos(th)], [y, y + h * math.sin(th)], color="0.1", lw=1.0, zorder=5)
    ax.scatter(
        record.desired[index, :, 0], record.desired[index, :, 1],
        marker="+", s=30, linewidths=0.9, color="0.15", zorder=6,
        label="desired output points" if label_links else None,
    )
    leader = record.poses[index, 0]
    ax.annotate(
        f"{record.t[index]:.3g} s",
        (leader[0], leader[1]),
        xytext=(0, 9),
        textcoords="offset points",
        ha="center",
        fontsize="x-small",
        color="0.25",
        zorder=6,
    )


def plot_errors(
    record: EpisodeRecord, ax: Axes | None = None, kind: str = "local", log: bool = False
) -> Axes:
    """Formation error (m) of every follower against time (s); ``kind`` is ``"local"`` or ``"global"``.

    Line ``k − 1`` of the axes holds follower ``k``'s error, unmodified. With
    ``log`` the error axis is logarithmic (zero errors are clipped). Returns the axes.
    """
    record = _check_record(record)
    if kind not in _ERROR_KINDS:
        raise ValueError(f"kind must be one of {_ERROR_KINDS}, got {kind!r}")
    if ax is None:
        ax = new_figure((6.0, 4.0)).add_subplot()
    errors = record.local_error if kind == "local" else record.global_error
    for k in range(1, record.n_robots):
        ax.plot(record.t, errors[:, k - 1], color=_colour(k), lw=1.4, label=_robot_name(k))
    if log:
        ax.set_yscale("log", nonpositive="clip")
    else:
        ax.set_ylim(bottom=0.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{kind} formation error (m)")
    ax.grid(True, which="both" if log else "major", color="0.9", lw=0.6)
    ax.legend(loc="best", fontsize="small", framealpha=0.85)
    return ax


def plot_episode(record: EpisodeRecord, path: str | Path | None = None, title: str | None = None) -> Figure:
    """Trajectories on the left, local and global errors stacked on the right.

    Saves a PNG to ``path`` when given (parent directories are created). Returns the figure.
    """
    record = _check_record(record)
    figure = new_figure((12.0, 5.5))
    grid = figure.add_gridspec(2, 2, width_ratios=(1.1, 1.0))
    plot_trajectories(record, figure.add_subplot(grid[:, 0]))
    top = figure.add_subplot(grid[0, 1])
    plot_errors(record, top, kind="local")
    bottom = figure.add_subplot(grid[1, 1], sharex=top)
    plot_errors(record, bottom, kind="global")
    top.set_xlabel("")
    if title:
        figure.suptitle(title)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=110)
    return figure


# --- animation -----------------------------------------------------------------------------
def _check_frames(frames: Sequence[np.ndarray]) -> list[np.ndarray]:
    if len(frames) == 0:
        raise ValueError("no frames to save")
    out = []
    shape = None
    for n, frame in enumerate(frames):
        array = np.asarray(frame)
        if array.ndim != 3 or array.shape[2] not in (3, 4) or array.dtype != np.uint8:
            raise ValueError(f"frame {n} must be a (H, W, 3) or (H, W, 4) uint8 array, got {array.shape} {array.dtype}")
        if shape is not None and array.shape != shape:
            raise ValueError(f"frame {n} has shape {array.shape}, the first frame {shape}")
        shape = array.shape
        out.append(array[:, :, :3])
    return out


def gif_frame_step(n_frames: int, max_frames: int = MAX_GIF_FRAMES) -> int:
    """Subsampling step for a GIF of ``n_frames``: the smallest whole step leaving ≤ ``max_frames``."""
    return max(1, math.ceil(n_frames / max_frames))


def save_animation(frames: Sequence[np.ndarray], path: str | Path, fps: int = 20) -> Path:
    """Save rendered frames as a GIF, or the last frame as a PNG; return the path.

    ``.gif``: every :func:`gif_frame_step`-th frame, at ``fps / step`` frames per
    second so the playback keeps real time, quantised to one shared palette of
    :data:`GIF_COLOURS` colours, looping. Consecutive identical frames are merged
    by Pillow into one longer frame. ``.png``: the last frame only.
    """
    from PIL import Image

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".png"):
        raise ValueError(f"save_animation writes .gif or .png files, got {path.name!r}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    arrays = _check_frames(frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        Image.fromarray(arrays[-1]).save(path)
        return path
    step = gif_frame_step(len(arrays))
    images = [Image.fromarray(a) for a in arrays[::step]]
    palette = _shared_palette(images)
    quantised = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    quantised[0].save(
        path,
        save_all=True,
        append_images=quantised[1:],
        duration=max(20, round(1000.0 * step / fps)),
        loop=0,
        optimize=True,
        disposal=1,
    )
    return path


def _shared_palette(images: list[Any], samples: int = 8) -> Any:
    """A palette image built from up to ``samples`` evenly spaced frames."""
    from PIL import Image

    picks = [images[int(i)] for i in np.unique(np.linspace(0, len(images) - 1, samples).round().astype(int))]
    width, height = picks[0].size
    montage = Image.new("RGB", (width, height * len(picks)))
    for n, image in enumerate(picks):
        montage.paste(image, (0, n * height))
    return montage.quantize(colors=GIF_COLOURS, method=Image.Quantize.MEDIANCUT)
