"""Where the real env's poses come from: a ceiling camera, a simulated camera, a replay.

Every source has ``read() -> PoseFrame`` (the newest poses it has, every robot,
leader first; ``None`` for a robot it does not see), ``start()`` and ``close()``.
A :class:`PoseFrame`'s ``t`` is the *capture* time on the run's clock (s), so
the age of a pose is ``clock.now() − t``. Poses are ``(x, y, θ)`` of the robot's
axle centre on the floor (m, rad).

* :class:`ArucoCamera` — ArUco markers (``cv2.aruco.ArucoDetector``) on the robots,
  a homography image → floor fitted from reference markers or four clicked
  corners (``cv2.findHomography``), heading from the marker centre to the midpoint
  of its top edge plus a per-robot offset, optional parallax correction for the
  marker's height, rejection of physically impossible jumps, and a capture thread
  that keeps only the newest frame.
* :class:`SimulatedCamera` — the true poses of emulated or simulated robots with
  Gaussian noise and a latency.
* :class:`ReplaySource` — the poses of a recorded run log, in order.

OpenCV is imported inside :class:`ArucoCamera` only.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from formation_env.geometry import wrap_angle
from formation_env.hardware.clock import RealClock
from formation_env.hardware.log import read_log

Pose = tuple[float, float, float]


class PoseFrame(NamedTuple):
    """Poses seen at capture time ``t`` (clock s), leader first; ``None`` for a robot not seen."""

    t: float
    poses: list[Pose | None]


class JumpFilter:
    """Rejects a robot's pose if it moved farther than ``max_speed · Δt + tolerance`` (m) or
    turned faster than ``max_turn_rate`` (rad/s) since its last accepted pose; after
    ``reacquire_after`` s without an accepted pose, the next one is accepted again."""

    def __init__(self, n: int, max_speed: float = 1.5, max_turn_rate: float = 15.0,
                 tolerance: float = 0.02, reacquire_after: float = 1.0) -> None:
        self.max_speed, self.max_turn_rate = max_speed, max_turn_rate
        self.tolerance, self.reacquire_after = tolerance, reacquire_after
        self.last: list[tuple[float, Pose] | None] = [None] * n
        self.rejected = 0

    def __call__(self, t: float, poses: list[Pose | None]) -> list[Pose | None]:
        out: list[Pose | None] = []
        for i, pose in enumerate(poses):
            prev = self.last[i]
            if pose is not None and prev is not None:
                dt = max(t - prev[0], 0.0)
                (px, py, pth) = prev[1]
                jump = math.hypot(pose[0] - px, pose[1] - py)
                turn = abs(wrap_angle(pose[2] - pth))
                if dt < self.reacquire_after and (
                    jump > self.max_speed * dt + self.tolerance or turn > self.max_turn_rate * dt + 0.2
                ):
                    self.rejected += 1
                    out.append(None)
                    continue
            if pose is not None:
                self.last[i] = (t, pose)
            out.append(pose)
        return out


# --- homographies ------------------------------------------------------------------------
def homography_from_points(image_points: Sequence[Sequence[float]], floor_points: Sequence[Sequence[float]]):
    """Image → floor homography (3×3, floor in metres) from ≥ 4 point pairs, e.g. four clicked corners."""
    import cv2

    src = np.asarray(image_points, dtype=np.float64).reshape(-1, 2)
    dst = np.asarray(floor_points, dtype=np.float64).reshape(-1, 2)
    if len(src) < 4 or len(src) != len(dst):
        raise ValueError(f"a homography needs ≥ 4 matching point pairs, got {len(src)} and {len(dst)}")
    H, _ = cv2.findHomography(src, dst, 0 if len(src) == 4 else cv2.RANSAC, 0.01)
    if H is None:
        raise ValueError("cv2.findHomography failed: are the points degenerate (collinear)?")
    return H


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map ``(n, 2)`` points through a 3×3 homography."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    q = np.c_[p, np.ones(len(p))] @ np.asarray(H, dtype=np.float64).T
    return q[:, :2] / q[:, 2:3]


def _diagonal_centre(c: np.ndarray) -> np.ndarray:
    """Intersection of a quadrilateral's diagonals (the projected centre of a square)."""
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    denom = r[0] * s[1] - r[1] * s[0]
    if abs(denom) < 1e-12:
        return c.mean(axis=0)
    t = ((q[0] - p[0]) * s[1] - (q[1] - p[1]) * s[0]) / denom
    return p + t * r


class FrameGrabber:
    """Reads a capture (anything with ``read() -> (ok, image)``, e.g. ``cv2.VideoCapture``) in a
    thread and keeps only the newest frame with its clock timestamp (s)."""

    def __init__(self, capture: Any, clock: Any = None) -> None:
        self.capture = capture
        self.clock = clock or RealClock()
        self._frame: tuple[float, Any] | None = None
        self._seq = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.failures = 0

    def start(self) -> FrameGrabber:
        if self._thread is None:
            try:  # small driver buffers keep frames young
                import cv2

                self.capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            except Exception:  # noqa: BLE001 - not every capture has set()
                pass
            self._thread = threading.Thread(target=self._run, name="frame-grabber", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            ok, image = self.capture.read()
            t = self.clock.now()
            if not ok or image is None:
                self.failures += 1
                time.sleep(0.005)
                continue
            with self._cond:
                self._frame = (t, image)
                self._seq += 1
                self._cond.notify_all()

    def newest(self, after: int = -1, timeout: float = 0.5) -> tuple[int, float, Any] | None:
        """``(sequence, t, image)`` of the newest frame newer than sequence ``after``; None on timeout."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq > after and self._frame is not None, timeout)
            if self._frame is None or self._seq <= after:
                return None
            return self._seq, self._frame[0], self._frame[1]

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        release = getattr(self.capture, "release", None)
        if release is not None:
            release()


class ArucoCamera:
    """Robot poses from ArUco markers seen by a ceiling camera.

    Args:
        marker_ids: the marker id of every robot, leader first.
        homography: image → floor 3×3 (metres); or fit one with :meth:`calibrate_from_markers`
            or :func:`homography_from_points`.
        capture: a frame source for :meth:`start`/:meth:`read` (``cv2.VideoCapture``, …).
        dictionary: name of a predefined ArUco dictionary (``"DICT_4X4_50"``).
        heading_offsets: per robot, added to the marker's heading (rad).
        marker_offsets: per robot, the axle centre's position in the marker's frame
            (forward, left; m) if the marker is not centred on the axle.
        parallax: ``(camera_x, camera_y, camera_height, marker_height)`` (m): markers
            ``marker_height`` above the floor appear displaced outward by the ratio
            of heights; the correction pulls them back. None: no correction.
        undistort: ``(camera_matrix, dist_coeffs)`` to undistort images first.
        max_speed, max_turn_rate: physically possible motion for the jump filter (m/s, rad/s).
        clock: timestamps (s).
    """

    def __init__(
        self,
        marker_ids: Sequence[int],
        homography: np.ndarray | None = None,
        *,
        capture: Any = None,
        dictionary: str = "DICT_4X4_50",
        heading_offsets: Sequence[float] | None = None,
        marker_offsets: Sequence[tuple[float, float]] | None = None,
        parallax: tuple[float, float, float, float] | None = None,
        undistort: tuple[np.ndarray, np.ndarray] | None = None,
        max_speed: float = 1.5,
        max_turn_rate: float = 15.0,
        clock: Any = None,
    ) -> None:
        import cv2

        self._cv2 = cv2
        self.marker_ids = [int(i) for i in marker_ids]
        if len(set(self.marker_ids)) != len(self.marker_ids):
            raise ValueError(f"marker ids must be distinct, got {self.marker_ids}")
        n = len(self.marker_ids)
        self.homography = None if homography is None else np.asarray(homography, dtype=np.float64)
        self.heading_offsets = list(heading_offsets) if heading_offsets is not None else [0.0] * n
        self.marker_offsets = list(marker_offsets) if marker_offsets is not None else [(0.0, 0.0)] * n
        if len(self.heading_offsets) != n or len(self.marker_offsets) != n:
            raise ValueError("heading_offsets and marker_offsets need one entry per robot")
        self.parallax = parallax
        self.undistort = undistort
        self.clock = clock or RealClock()
        if not hasattr(cv2.aruco, dictionary):
            raise ValueError(f"unknown ArUco dictionary {dictionary!r}")
        self.dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        self.filter = JumpFilter(n, max_speed, max_turn_rate)
        self._grabber = FrameGrabber(capture, self.clock) if capture is not None else None
        self._seq = -1

    # --- detection ------------------------------------------------------------------------
    def _gray(self, image: np.ndarray) -> np.ndarray:
        cv2 = self._cv2
        if self.undistort is not None:
            image = cv2.undistort(image, *self.undistort)
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image

    def detect(self, image: np.ndarray) -> dict[int, np.ndarray]:
        """Every marker in the image: id → its 4 corners in pixels (top-left, top-right,
        bottom-right, bottom-left in the marker's own frame), shape (4, 2)."""
        corners, ids, _ = self.detector.detectMarkers(self._gray(image))
        if ids is None:
            return {}
        return {int(i): np.asarray(c, dtype=np.float64).reshape(4, 2) for i, c in zip(ids.ravel(), corners)}

    def calibrate_from_markers(self, image: np.ndarray, reference: dict[int, tuple[float, float]]) -> np.ndarray:
        """Fit (and keep) the homography from reference markers: id → floor position of
        its centre (m). Needs ≥ 4 of them visible."""
        seen = self.detect(image)
        ids = [i for i in reference if i in seen]
        if len(ids) < 4:
            raise ValueError(f"need ≥ 4 reference markers in view, saw {ids} of {sorted(reference)}")
        img = [_diagonal_centre(seen[i]) for i in ids]
        self.homography = homography_from_points(img, [reference[i] for i in ids])
        return self.homography

    def _to_floor(self, points: np.ndarray) -> np.ndarray:
        p = apply_homography(self.homography, points)
        if self.parallax is not None:
            cx, cy, height, h = self.parallax
            p = np.array([cx, cy]) + (p - np.array([cx, cy])) * (1.0 - h / height)
        return p

    def poses_from_image(self, image: np.ndarray, t: float | None = None, *, filtered: bool = True) -> PoseFrame:
        """The robots' floor poses in one image (``None`` for markers not seen or rejected jumps)."""
        if self.homography is None:
            raise RuntimeError("ArucoCamera has no homography: calibrate first")
        t = self.clock.now() if t is None else t
        seen = self.detect(image)
        poses: list[Pose | None] = []
        for k, marker in enumerate(self.marker_ids):
            if marker not in seen:
                poses.append(None)
                continue
            floor = self._to_floor(seen[marker])
            centre = floor.mean(axis=0)
            top = 0.5 * (floor[0] + floor[1])
            heading = math.atan2(top[1] - centre[1], top[0] - centre[0])
            fx, fy = self.marker_offsets[k]
            c, s = math.cos(heading), math.sin(heading)
            x = centre[0] + c * fx - s * fy
            y = centre[1] + s * fx + c * fy
            poses.append((float(x), float(y), wrap_angle(heading + self.heading_offsets[k])))
        return PoseFrame(t, self.filter(t, poses) if filtered else poses)

    # --- streaming --------------------------------------------------------------------------
    def start(self) -> ArucoCamera:
        if self._grabber is None:
            raise RuntimeError("ArucoCamera has no capture to start")
        self._grabber.start()
        return self

    def read(self, timeout: float = 0.5) -> PoseFrame:
        """Poses from the newest frame not yet used; a frame of ``None`` poses (with the old
        timestamp) if no new frame came within ``timeout`` s."""
        got = self._grabber.newest(self._seq, timeout) if self._grabber is not None else None
        if got is None:
            return PoseFrame(-math.inf, [None] * len(self.marker_ids))
        self._seq, t, image = got
        return self.poses_from_image(image, t)

    def close(self) -> None:
        if self._grabber is not None:
            self._grabber.close()


class SimulatedCamera:
    """Poses of simulated or emulated robots as a camera would report them.

    Args:
        truth: ``() -> [(x, y, θ), ...]`` the true poses now (e.g. ``EmulatedFleet.poses``).
        clock: the run's clock (s).
        noise: standard deviation of the position noise (m).
        heading_noise: standard deviation of the heading noise (rad).
        latency: age of the poses returned (s): the newest true poses at least this old.
        seed: noise seed.
    """

    def __init__(self, truth: Callable[[], Sequence[Pose]], clock: Any = None, *, noise: float = 0.0,
                 heading_noise: float = 0.0, latency: float = 0.0, seed: int = 0) -> None:
        self.truth = truth
        self.clock = clock or RealClock()
        self.noise, self.heading_noise, self.latency = float(noise), float(heading_noise), float(latency)
        self._rng = np.random.default_rng(seed)
        self._history: deque[tuple[float, list[Pose]]] = deque()
        self.hidden: set[int] = set()

    def start(self) -> SimulatedCamera:
        return self

    def hide(self, robot: int) -> None:
        """Stop seeing a robot's marker (it reads as ``None``)."""
        self.hidden.add(robot)

    def show(self, robot: int) -> None:
        self.hidden.discard(robot)

    def read(self) -> PoseFrame:
        now = self.clock.now()
        self._history.append((now, [tuple(map(float, p)) for p in self.truth()]))
        while len(self._history) > 1 and self._history[1][0] <= now - self.latency + 1e-9:
            self._history.popleft()
        t, poses = self._history[0]
        out: list[Pose | None] = []
        for i, (x, y, th) in enumerate(poses):
            if i in self.hidden:
                out.append(None)
                continue
            n = self._rng.standard_normal(3)
            out.append((x + self.noise * n[0], y + self.noise * n[1], wrap_angle(th + self.heading_noise * n[2])))
        return PoseFrame(t, out)

    def close(self) -> None:
        pass


class ReplayFinished(EOFError):
    """A :class:`ReplaySource` has no more recorded poses."""


class ReplaySource:
    """The pose frames of a run log (:mod:`formation_env.hardware.log`), one per ``read()``.

    Each frame keeps its recorded age: its ``t`` is ``clock.now()`` minus the age the
    poses had when they were recorded, so staleness checks behave as in the recorded run.
    """

    def __init__(self, log: Any, clock: Any = None) -> None:

        records = read_log(log) if not isinstance(log, list) else log
        self.frames = [r for r in records if r.get("kind") == "poses"]
        self.clock = clock or RealClock()
        self._i = 0

    def start(self) -> ReplaySource:
        return self

    def __len__(self) -> int:
        return len(self.frames)

    def read(self) -> PoseFrame:
        if self._i >= len(self.frames):
            raise ReplayFinished(f"replay finished after {len(self.frames)} pose frames")
        rec = self.frames[self._i]
        self._i += 1
        age = float(rec["t"]) - float(rec.get("t_capture", rec["t"]))
        poses = [None if p is None else tuple(p) for p in rec["poses"]]
        return PoseFrame(self.clock.now() - age, poses)

    def close(self) -> None:
        pass
