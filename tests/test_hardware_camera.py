"""ArUco poses recovered from synthetic ceiling-camera images (OpenCV)."""

from __future__ import annotations

import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from formation_env.geometry import wrap_angle  # noqa: E402
from formation_env.hardware.camera import ArucoCamera, apply_homography, homography_from_points  # noqa: E402

W, H = 1600, 1200
SIDE = 0.06  # marker side (m)
DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)

# floor → image: 700 px/m, image y down = floor y up, a mild camera tilt (perspective)
FLOOR_TO_IMAGE = np.array([[700.0, 0.0, 800.0], [0.0, -700.0, 600.0], [0.0, 0.0, 1.0]]) @ np.array(
    [[1.0, 0.02, 0.0], [-0.01, 1.0, 0.0], [0.03, -0.02, 1.0]]
)


def marker_to_floor(pose, n_px, border_px):
    """Marker-image pixels (u right, v down, with a white border) → floor: the marker's top edge
    faces the robot's heading."""
    x, y, th = pose
    total = n_px + 2 * border_px
    scale = SIDE / n_px  # m per marker pixel
    c, s = math.cos(th), math.sin(th)
    # u → −left, v → −forward, about the marker centre
    a = np.array([[0.0, -scale, scale * total / 2], [-scale, 0.0, scale * total / 2], [0.0, 0.0, 1.0]])
    r = np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])
    return r @ a  # (u, v) → (forward, left) → world


def render(poses, ids):
    image = np.full((H, W), 255, np.uint8)
    n_px, border = 120, 30
    for pose, marker in zip(poses, ids):
        tile = np.full((n_px + 2 * border,) * 2, 255, np.uint8)
        tile[border:-border, border:-border] = cv2.aruco.generateImageMarker(DICT, marker, n_px)
        m = FLOOR_TO_IMAGE @ marker_to_floor(pose, n_px, border)
        warped = cv2.warpPerspective(tile, m, (W, H), flags=cv2.INTER_AREA, borderValue=255)
        mask = cv2.warpPerspective(np.ones_like(tile), m, (W, H), flags=cv2.INTER_NEAREST, borderValue=0)
        image[mask > 0] = warped[mask > 0]
    return cv2.cvtColor(cv2.GaussianBlur(image, (3, 3), 0.6), cv2.COLOR_GRAY2BGR)


POSES = [(0.0, 0.0, 0.3), (-0.45, 0.2, 2.5), (0.5, -0.3, -1.9), (0.2, 0.45, math.pi)]


def test_aruco_poses_from_synthetic_images():
    image_to_floor = np.linalg.inv(FLOOR_TO_IMAGE)
    cam = ArucoCamera([7, 3, 12, 21], image_to_floor)
    frame = cam.poses_from_image(render(POSES, [7, 3, 12, 21]), t=0.0)
    for (x, y, th), got in zip(POSES, frame.poses):
        assert got is not None
        assert math.hypot(got[0] - x, got[1] - y) < 0.005
        assert abs(wrap_angle(got[2] - th)) < math.radians(2)


def test_homography_from_reference_markers_and_clicked_corners():
    refs = {40: (-0.9, -0.7), 41: (0.9, -0.7), 42: (0.9, 0.7), 43: (-0.9, 0.7)}
    robots = [(0.1, -0.2, 1.0), (-0.3, 0.3, -2.0)]
    ref_poses = [(x, y, 0.0) for x, y in refs.values()]
    image = render(ref_poses + robots, list(refs) + [5, 6])
    cam = ArucoCamera([5, 6], heading_offsets=[0.1, 0.0])
    cam.calibrate_from_markers(image, refs)
    frame = cam.poses_from_image(image, t=0.0)
    for (x, y, th), got, off in zip(robots, frame.poses, (0.1, 0.0)):
        assert math.hypot(got[0] - x, got[1] - y) < 0.005
        assert abs(wrap_angle(got[2] - th - off)) < math.radians(2)
    # four clicked corners of the arena give the same map
    floor = [(-1.0, -0.8), (1.0, -0.8), (1.0, 0.8), (-1.0, 0.8)]
    clicked = apply_homography(FLOOR_TO_IMAGE, np.array(floor))
    h = homography_from_points(clicked, floor)
    assert np.allclose(apply_homography(h, clicked), floor, atol=1e-6)


def test_impossible_jumps_and_missing_markers_are_rejected():
    cam = ArucoCamera([7, 3], np.linalg.inv(FLOOR_TO_IMAGE))
    first = cam.poses_from_image(render([(0.0, 0.0, 0.0), (0.3, 0.0, 0.0)], [7, 3]), t=0.0)
    assert all(p is not None for p in first.poses)
    jumped = cam.poses_from_image(render([(0.5, 0.0, 0.0)], [7]), t=0.05)  # 10 m/s: impossible
    assert jumped.poses == [None, None] and cam.filter.rejected == 1
    ok = cam.poses_from_image(render([(0.01, 0.0, 0.0), (0.3, 0.0, 0.0)], [7, 3]), t=0.1)
    assert all(p is not None for p in ok.poses)


def test_capture_thread_keeps_the_newest_frame():
    images = [render([(0.1 * k, 0.0, 0.0)], [7]) for k in range(3)]

    class FakeCapture:
        def __init__(self):
            self.k = 0

        def read(self):
            import time

            time.sleep(0.01)
            self.k = min(self.k + 1, len(images))
            return True, images[self.k - 1]

        def release(self):
            pass

    cam = ArucoCamera([7], np.linalg.inv(FLOOR_TO_IMAGE), capture=FakeCapture(), max_speed=100.0)
    cam.start()
    try:
        import time

        time.sleep(0.2)
        frame = cam.read()
        assert frame.poses[0][0] == pytest.approx(0.2, abs=0.005)
    finally:
        cam.close()
