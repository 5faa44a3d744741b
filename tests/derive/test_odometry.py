"""RGB-D odometry: a rendered trajectory with exact depth (errors reported and bounded), the convention
(right-handed, y down, z forward, mm, world = first frame), and frames that cannot be tracked."""

import cv2
import numpy as np
import pytest

from piv3etl.derive.odometry import Odometry, rotation_error_deg
from piv3etl.errors import TrackingError

K = np.array([[420.0, 0, 320.0], [0, 420.0, 180.0], [0, 0, 1.0]])
SIZE = (640, 360)


def _pose(rx_deg, ry_deg, rz_deg, t_mm):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.radians([rx_deg, ry_deg, rz_deg]))[0]
    T[:3, 3] = t_mm
    return T


def _render(pose, texture):
    """View of the textured plane Z = 3000 + 0.25·X (mm, world) from camera-to-world ``pose``."""
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    R, o = pose[:3, :3], pose[:3, 3]
    d = rays @ R.T
    n, c = np.array([-0.25, 0.0, 1.0]), 3000.0
    s = (c - o @ n) / (d @ n)  # ray parameter; rays have z = 1 in the camera, so s is the depth
    P = o + d * s[..., None]
    mx = (P[..., 0] * 0.4 + 1024).astype(np.float32)
    my = (P[..., 1] * 0.4 + 1024).astype(np.float32)
    image = cv2.remap(texture, mx, my, cv2.INTER_LINEAR)
    return image, np.rint(s).astype(np.uint16)


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(3)
    base = rng.integers(0, 256, (2048, 2048, 3)).astype(np.uint8)
    return cv2.GaussianBlur(base, (5, 5), 1.2)


def test_rendered_trajectory(texture):
    truth = [_pose(0, 0, 0, [0, 0, 0])]
    for k in range(1, 8):
        truth.append(_pose(0.8 * np.sin(k), 1.5 * k, 0.5 * k, [40.0 * k, -10.0 * k, 25.0 * k]))
    frames = [_render(p, texture) for p in truth]
    world0 = np.linalg.inv(truth[0])
    rot, trans, path = [], [], 0.0
    for k, (pose, step) in enumerate(Odometry(K).track(frames)):
        expected = world0 @ truth[k]
        if k:
            assert step is not None and step.ok and step.reprojection_px < 1.0
            path += np.linalg.norm(truth[k][:3, 3] - truth[k - 1][:3, 3])
        rot.append(rotation_error_deg(pose[:3, :3], expected[:3, :3]))
        trans.append(np.linalg.norm(pose[:3, 3] - expected[:3, 3]))
    print(
        f"rendered trajectory, {len(frames)} frames, {path:.0f} mm: final rotation error {rot[-1]:.3f}°, "
        f"translation error {trans[-1]:.1f} mm ({trans[-1] / path:.2%} of the path)"
    )
    # frame-to-frame PnP on LK-tracked corners with mm-rounded depth: 0.6 % of the path over 8 frames here
    # (ORB keypoints, before: 3–6.5 % depending on the OpenCV version)
    assert max(rot) < 0.2 and trans[-1] < 0.02 * path


def test_convention_y_down_right_handed_millimetres(texture):
    """The camera moves 50 mm down (+y in image terms) and 100 mm forward (+z)."""
    start, moved = _pose(0, 0, 0, [0, 0, 0]), _pose(0, 0, 0, [0, 50.0, 100.0])
    poses = [p for p, _ in Odometry(K).track([_render(start, texture), _render(moved, texture)])]
    assert np.allclose(poses[0], np.eye(4))
    t = poses[1][:3, 3]
    assert t[1] == pytest.approx(50.0, abs=2.0) and t[2] == pytest.approx(100.0, abs=2.0) and abs(t[0]) < 2.0
    assert np.linalg.det(poses[1][:3, :3]) == pytest.approx(1.0)


def test_untrackable_frame_keeps_the_pose(texture):
    good = _render(_pose(0, 0, 0, [0, 0, 0]), texture)
    black = (np.zeros_like(good[0]), np.zeros_like(good[1]))
    out = list(Odometry(K).track([good, black]))
    assert out[1][1] is None and np.allclose(out[1][0], np.eye(4))
    with pytest.raises(TrackingError, match="too few features"):
        Odometry(K).step(good, black[0])
