"""RGB-D visual odometry for the ZED's left stream: corners tracked with pyramidal Lucas–Kanade (forward-backward
checked, sub-pixel; ORB matching when too few survive, e.g. after a jump), depth → 3D points, PnP + RANSAC, and
Levenberg–Marquardt refinement.

Convention (the ZED SDK's "IMAGE" frame, which OpenCV's camera frame already is): right-handed, x right, y down,
z forward, millimetres; a pose is the 4×4 camera-to-world matrix, and the world frame is the first frame's
camera. Shapes: images (H, W, 3) uint8 RGB or (H, W) grey, depth (H, W) uint16 mm (0 = none), K (3, 3).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from piv3etl.errors import TrackingError

MIN_INLIERS = 20
MIN_FLOW_TRACKS = 60  # fewer LK tracks with depth than this → fall back to ORB matching
FB_MAX_PX = 0.5  # forward-backward LK disagreement above this → the track is dropped
LK_WINDOW = (21, 21)
LK_LEVELS = 4
LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.01)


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

    def __init__(
        self,
        K: np.ndarray,
        *,
        features: int = 2000,
        ratio: float = 0.8,
        ransac_px: float = 2.0,
        min_depth_mm: float = 100.0,
        max_depth_mm: float = 20000.0,
    ):
        self.K = np.asarray(K, dtype=np.float64)
        self.features = features
        self.orb = cv2.ORB_create(nfeatures=features)  # type: ignore[attr-defined]  # missing from OpenCV's stubs
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.ratio, self.ransac_px = ratio, ransac_px
        self.depth_range = (min_depth_mm, max_depth_mm)
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._pose = np.eye(4)

    def _orb_matches(self, grey0: np.ndarray, grey1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kp0, des0 = self.orb.detectAndCompute(grey0, None)
        kp1, des1 = self.orb.detectAndCompute(grey1, None)
        if des0 is None or des1 is None or len(kp0) < MIN_INLIERS or len(kp1) < MIN_INLIERS:
            return np.empty((0, 2)), np.empty((0, 2))
        pairs = self.matcher.knnMatch(des0, des1, k=2)
        good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        return (
            np.array([kp0[m.queryIdx].pt for m in good]).reshape(-1, 2),
            np.array([kp1[m.trainIdx].pt for m in good]).reshape(-1, 2),
        )

    def _flow_tracks(self, grey0: np.ndarray, grey1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corners of ``grey0`` and where LK finds them in ``grey1``, kept only if tracking back lands within
        ``FB_MAX_PX`` of the start (sub-pixel positions: ORB's pyramid-level keypoints are far coarser)."""
        corners = cv2.goodFeaturesToTrack(
            grey0, maxCorners=self.features, qualityLevel=0.01, minDistance=7, blockSize=7
        )
        if corners is None or len(corners) < MIN_INLIERS:
            return np.empty((0, 2)), np.empty((0, 2))
        p0 = corners.astype(np.float32)
        lk = {"winSize": LK_WINDOW, "maxLevel": LK_LEVELS, "criteria": LK_CRITERIA}
        # OpenCV's stubs want an initial guess for nextPts; None (no guess) is what the C++ API documents.
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(grey0, grey1, p0, None, **lk)  # type: ignore[call-overload]
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(grey1, grey0, p1, None, **lk)  # type: ignore[call-overload]
        good = (ok1[:, 0] == 1) & (ok2[:, 0] == 1) & (np.linalg.norm((back - p0)[:, 0], axis=1) < FB_MAX_PX)
        return p0[good, 0].astype(np.float64), p1[good, 0].astype(np.float64)

    def _points_with_depth(self, uv: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """3D points (mm, previous camera) of pixels ``uv`` (N, 2), and which had a usable depth.

        Depth is interpolated bilinearly at the sub-pixel position when the four neighbours are valid and within
        2 % of each other (a surface), else the nearest pixel's (an edge: do not blend foreground and background).
        """
        h, w = depth.shape
        x0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 2)
        y0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 2)
        fx_, fy_ = np.clip(uv[:, 0] - x0, 0, 1), np.clip(uv[:, 1] - y0, 0, 1)
        d = depth.astype(np.float64)
        n = np.stack([d[y0, x0], d[y0, x0 + 1], d[y0 + 1, x0], d[y0 + 1, x0 + 1]], axis=1)
        bilinear = (
            (1 - fx_) * (1 - fy_) * n[:, 0]
            + fx_ * (1 - fy_) * n[:, 1]
            + (1 - fx_) * fy_ * n[:, 2]
            + fx_ * fy_ * n[:, 3]
        )
        smooth = (n.min(axis=1) > 0) & (n.max(axis=1) <= 1.02 * n.min(axis=1))
        near = d[np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1), np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)]
        z = np.where(smooth, bilinear, near)
        usable = (z >= self.depth_range[0]) & (z <= self.depth_range[1])
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        points = np.stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z], axis=1)
        return points, usable

    def step(self, prev: tuple[np.ndarray, np.ndarray], cur: np.ndarray) -> Step:
        """Motion from ``prev`` = (image, depth) to the image ``cur``."""
        image0, depth0 = prev
        _check(image0, depth0, self.K)
        grey0, grey1 = _grey(image0), _grey(cur)
        uv0, uv1 = self._flow_tracks(grey0, grey1)
        points, usable = self._points_with_depth(uv0, depth0)
        if usable.sum() < MIN_FLOW_TRACKS:  # a big jump or a cut: try matching descriptors instead
            orb0, orb1 = self._orb_matches(grey0, grey1)
            if len(orb0) < MIN_INLIERS and len(uv0) < MIN_INLIERS:
                raise TrackingError("too few features to track (textureless or black frame)")
            orb_points, orb_usable = self._points_with_depth(orb0, depth0)
            if orb_usable.sum() > usable.sum():
                uv0, uv1, points, usable = orb0, orb1, orb_points, orb_usable
        if usable.sum() < MIN_INLIERS:
            raise TrackingError(f"only {int(usable.sum())} matches with depth (need {MIN_INLIERS})")
        obj_a, img_a = points[usable], uv1[usable]
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj_a,
            img_a,
            self.K,
            None,
            reprojectionError=self.ransac_px,
            iterationsCount=500,
            confidence=0.999,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < MIN_INLIERS:
            raise TrackingError(f"PnP found {0 if inliers is None else len(inliers)} inliers of {len(obj_a)}")
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(obj_a[idx], img_a[idx], self.K, None, rvec, tvec)
        projected, _ = cv2.projectPoints(obj_a[idx], rvec, tvec, self.K, None)
        rms = float(np.sqrt(np.mean(np.sum((projected[:, 0] - img_a[idx]) ** 2, axis=1))))
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec[:, 0]
        return Step(T, len(obj_a), len(idx), rms)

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
