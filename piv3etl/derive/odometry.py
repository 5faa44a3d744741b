"""RGB-D visual odometry for the ZED's left stream: ORB features, depth → 3D points, PnP + RANSAC, refinement.

Convention (the ZED SDK's "IMAGE" frame, which OpenCV's camera frame already is): right-handed, x right, y down,
z forward, millimetres; a pose is the 4×4 camera-to-world matrix, and the world frame is the first frame's
camera. Shapes: images (H, W, 3) uint8 RGB or (H, W) grey, depth (H, W) uint16 mm (0 = none), K (3, 3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator

import cv2
import numpy as np

from piv3etl.errors import Piv3Error

MIN_INLIERS = 20


class TrackingError(Piv3Error, ValueError):
    """Two frames could not be related (too few matches with depth)."""


@dataclass(frozen=True)
class Step:
    """Motion between two frames: ``T`` maps points of the previous camera into the current one
    (X_cur = T · X_prev), with how well it was supported."""

    T: np.ndarray  # (4, 4) float64, translation in mm
    matches: int
    inliers: int
    reprojection_px: float  # RMS over the inliers

    @property
    def ok(self) -> bool:
        return self.inliers >= MIN_INLIERS


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def _check(image: np.ndarray, depth: np.ndarray, K: np.ndarray) -> None:
    if depth.shape != image.shape[:2]:
        raise ValueError(f"depth {depth.shape} does not match image {image.shape[:2]}")
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")


class Odometry:
    """Frame-to-frame tracking: ``track(frames)`` yields (camera-to-world pose, Step or None) per frame."""

    def __init__(self, K: np.ndarray, *, features: int = 2000, ratio: float = 0.8,
                 ransac_px: float = 2.0, min_depth_mm: float = 100.0, max_depth_mm: float = 20000.0):
        self.K = np.asarray(K, dtype=np.float64)
        self.orb = cv2.ORB_create(nfeatures=features)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.ratio, self.ransac_px = ratio, ransac_px
        self.depth_range = (min_depth_mm, max_depth_mm)
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._pose = np.eye(4)

    def _features(self, image: np.ndarray):
        keypoints, descriptors = self.orb.detectAndCompute(_grey(image), None)
        return keypoints, descriptors

    def step(self, prev: tuple[np.ndarray, np.ndarray], cur: np.ndarray) -> Step:
        """Motion from ``prev`` = (image, depth) to the image ``cur``."""
        image0, depth0 = prev
        _check(image0, depth0, self.K)
        kp0, des0 = self._features(image0)
        kp1, des1 = self._features(cur)
        if des0 is None or des1 is None or len(kp0) < MIN_INLIERS or len(kp1) < MIN_INLIERS:
            raise TrackingError("too few features to track (textureless or black frame)")
        pairs = self.matcher.knnMatch(des0, des1, k=2)
        good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        obj, img = [], []
        for m in good:
            u, v = kp0[m.queryIdx].pt
            z = float(depth0[int(round(v)), int(round(u))]) if 0 <= round(v) < depth0.shape[0] and \
                0 <= round(u) < depth0.shape[1] else 0.0
            if self.depth_range[0] <= z <= self.depth_range[1]:
                obj.append(((u - cx) / fx * z, (v - cy) / fy * z, z))
                img.append(kp1[m.trainIdx].pt)
        if len(obj) < MIN_INLIERS:
            raise TrackingError(f"only {len(obj)} matches with depth (need {MIN_INLIERS})")
        obj_a, img_a = np.asarray(obj, np.float64), np.asarray(img, np.float64)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj_a, img_a, self.K, None, reprojectionError=self.ransac_px,
                                                     iterationsCount=500, confidence=0.999,
                                                     flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < MIN_INLIERS:
            raise TrackingError(f"PnP found {0 if inliers is None else len(inliers)} inliers of {len(obj)}")
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(obj_a[idx], img_a[idx], self.K, None, rvec, tvec)
        projected, _ = cv2.projectPoints(obj_a[idx], rvec, tvec, self.K, None)
        rms = float(np.sqrt(np.mean(np.sum((projected[:, 0] - img_a[idx]) ** 2, axis=1))))
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec[:, 0]
        return Step(T, len(obj), len(idx), rms)

    def update(self, image: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, Step | None]:
        """Feed the next frame: (its camera-to-world pose, the step from the previous frame or None). The first
        pose is the identity; a frame that cannot be tracked keeps the previous pose (tracking resumes from it)."""
        step = None
        if self._prev is not None:
            try:
                step = self.step(self._prev, image)
                self._pose = self._pose @ np.linalg.inv(step.T)
            except TrackingError:
                step = None
        self._prev = (image, depth)
        return self._pose.copy(), step

    def track(self, frames: Iterable[tuple[np.ndarray, np.ndarray]]) -> Iterator[tuple[np.ndarray, Step | None]]:
        """``update`` over (image, depth) frames."""
        for image, depth in frames:
            yield self.update(image, depth)


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a⁻¹ · R_b in degrees."""
    cos = (np.trace(R_a.T @ R_b) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
