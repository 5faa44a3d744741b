"""Odometry on the corpus' real 5-frame RGB-D sequence with ground-truth poses (Open3D test data; depth in mm,
camera-to-world poses in metres; PrimeSense default intrinsics, as Open3D uses for it)."""

import cv2
import numpy as np

from piv3etl.derive.odometry import Odometry, rotation_error_deg

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1.0]])


def _read_log(path):
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return [np.array([[float(x) for x in r] for r in rows[i + 1 : i + 5]]) for i in range(0, len(rows), 5)]


def test_odometry_follows_the_ground_truth(corpus):
    root = corpus / "rgbd" / "open3d_rgbd"
    truth = _read_log(root / "odometry.log")
    frames = [
        (
            cv2.cvtColor(cv2.imread(str(root / "color" / f"{i:05d}.jpg")), cv2.COLOR_BGR2RGB),
            cv2.imread(str(root / "depth" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED),
        )
        for i in range(5)
    ]
    poses = list(Odometry(K).track(frames))
    for k, (pose, step) in enumerate(poses):
        expected = np.linalg.inv(truth[0]) @ truth[k]
        expected[:3, 3] *= 1000  # m → mm
        if k:
            assert step.ok and step.inliers > 200
        rot = rotation_error_deg(pose[:3, :3], expected[:3, :3])
        trans = np.linalg.norm(pose[:3, 3] - expected[:3, 3])
        path = np.linalg.norm(expected[:3, 3])
        print(f"frame {k}: rotation error {rot:.3f}°, translation error {trans:.1f} mm of {path:.1f} mm")
        # measured: 0.03° and 2.3 mm of 95 mm at frame 4 (LK tracks; ORB matching gave 0.2° and 7 mm)
        assert rot < 0.2 and trans <= 0.05 * path + 1.0
