"""Stereo depth without the vendor SDK: rectification, semi-global matching, depth in millimetres, confidence.

Shapes: images (H, W, 3) uint8 (or (H, W) grey), disparities (H, W) float32 in pixels with NaN where there is none,
depth (H, W) uint16 millimetres with 0 = invalid, validity (H, W) uint8 codes, confidence (H, W) uint8 1–100.

- ``disparities``: OpenCV SGBM on the left image and, with both images mirrored, on the right one (right as
  reference), sub-pixel (SGBM's 1/16 px).
- ``depth_mm``: ``Z = f · B / d`` with the rectified focal length (px) and baseline (mm), kept only in
  [min_depth_mm, max_depth_mm]; ``validity`` says why a pixel has none (``VALIDITY``).
- ``confidence``: 1 = most, 100 = least trustworthy (the ZED SDK's convention). It combines, with fixed weights,
  four per-pixel cues of a wrong match, each mapped to [0, 1]: left-right inconsistency (|d_L(x) − d_R(x − d_L)|
  / 2 px, 0.5 where the right view has no disparity; weight 0.4), local disparity spread (5×5 standard deviation
  / 3 px, 0.3), photometric matching cost
  (5×5 mean |I_L(x) − I_R(x − d)| / 20 grey levels, 0.2) and nearness to a pixel without disparity (occlusion
  and depth edges; 1 − distance / 8 px, 0.1). Pixels without depth get 100. On the eight Middlebury 2001/2003
  pairs and Middlebury 2014 Motorcycle it ranks |error| > 2 px with an AUC of 0.87–0.96 among the pixels given a
  disparity, where the left-right check alone reaches 0.72–0.84 (``tests/contract/test_stereo_middlebury.py``);
  without the right-view matching (``right_depth = "warp"``, the default) it stays at 0.87–0.95.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from piv3etl.config import StereoConfig
from piv3etl.decode.zed_calib import StereoCalibration
from piv3etl.errors import CalibrationError

VALID, NO_MATCH, OCCLUDED, TOO_NEAR, TOO_FAR = 0, 1, 2, 3, 4
VALIDITY = {VALID: "valid", NO_MATCH: "no_match", OCCLUDED: "occluded", TOO_NEAR: "too_near", TOO_FAR: "too_far"}
_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "sgbm3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


@dataclass(frozen=True)
class Rectification:
    """Maps that undistort and rectify both eyes, and the rectified geometry depth needs."""

    size: tuple[int, int]  # (width, height) per eye
    left_maps: tuple[np.ndarray, np.ndarray]
    right_maps: tuple[np.ndarray, np.ndarray]
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray  # (3, 4) rectified left projection: fx' 0 cx' 0 / 0 fy' cy' 0 / 0 0 1 0
    P2: np.ndarray  # (3, 4) rectified right projection, P2[0, 3] = −fx' · baseline
    Q: np.ndarray

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline_mm(self) -> float:
        return float(-self.P2[0, 3] / self.P2[0, 0])


def rectification(calib: StereoCalibration) -> Rectification:
    """OpenCV ``stereoRectify`` with zero disparity at infinity and no black border cropping policy (alpha 0:
    every rectified pixel is valid), the convention of the vendor's rectified images."""
    size = (calib.width, calib.height)
    K1, D1, K2, D2 = calib.left.matrix, calib.left.distortion, calib.right.matrix, calib.right.distortion
    # OpenCV 5 wants T as a (3, 1) column (a (3,) vector fails inside gemm).
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        K1, D1, K2, D2, size, calib.R, calib.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
    )
    left = cv2.initUndistortRectifyMap(K1, D1, R1, P1, size, cv2.CV_32FC1)
    right = cv2.initUndistortRectifyMap(K2, D2, R2, P2, size, cv2.CV_32FC1)
    return Rectification(size, left, right, R1, R2, P1, P2, Q)


def rectified_cameras(calib: StereoCalibration, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K_left, K_right, right_centre_mm)`` of the rectified pair, for frames stored at ``width``×``height``
    (the calibration's resolution scaled, as a recording stored at a smaller size is): the (3, 3) intrinsics of
    each rectified eye and the right eye's centre in the left rectified camera's frame (x right, y down, z
    forward; mm). The rectified eyes share their orientation, so the right camera-to-world pose is the left's
    times a pure translation by ``right_centre_mm``. Scaling keeps pixel centres where ``cv2.resize`` puts them:
    ``c' = (c + 0.5) · s − 0.5``."""
    rect = rectification(calib)
    sx, sy = width / calib.width, height / calib.height
    out = []
    for P in (rect.P1, rect.P2):
        K = P[:, :3].astype(np.float64, copy=True)
        K[0, 0], K[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
        out.append(K)
    # P2 = K2 [I | t] with t = −centre: the centre is −K2⁻¹ P2[:, 3] (in the calibration's pixels, so unscaled K).
    centre = -np.linalg.solve(rect.P2[:, :3], rect.P2[:, 3])
    return out[0], out[1], centre


def rectify_pair(left: np.ndarray, right: np.ndarray, rect: Rectification) -> tuple[np.ndarray, np.ndarray]:
    """Rectified (left, right), same shapes as the inputs (which must be ``rect.size``)."""
    for name, image in (("left", left), ("right", right)):
        if image.shape[1::-1] != rect.size:
            raise CalibrationError(
                f"{name} image is {image.shape[1]}×{image.shape[0]}, the calibration is for "
                f"{rect.size[0]}×{rect.size[1]}"
            )
    return (cv2.remap(left, *rect.left_maps, cv2.INTER_LINEAR), cv2.remap(right, *rect.right_maps, cv2.INTER_LINEAR))


def num_disparities_for(focal_px: float, baseline_mm: float, cfg: StereoConfig) -> int:
    """Disparities needed to reach ``min_depth_mm`` (multiple of 16, capped at ``max_num_disparities``)."""
    if cfg.num_disparities:
        return cfg.num_disparities
    needed = focal_px * baseline_mm / cfg.min_depth_mm
    return int(min(cfg.max_num_disparities, max(16, math.ceil(needed / 16) * 16)))


def sgbm_matcher(num_disparities: int, cfg: StereoConfig, channels: int) -> cv2.StereoSGBM:
    """OpenCV SGBM with the parameters of ``cfg`` (P1/P2 scaled to block size and channels)."""
    b = cfg.block_size
    return cv2.StereoSGBM_create(  # type: ignore[attr-defined]  # present, missing from OpenCV's stubs
        minDisparity=0,
        numDisparities=num_disparities,
        blockSize=b,
        P1=cfg.p1_factor * channels * b * b,
        P2=cfg.p2_factor * channels * b * b,
        disp12MaxDiff=cfg.disp12_max_diff,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window_size,
        speckleRange=cfg.speckle_range,
        mode=_MODES[cfg.mode],
    )


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    if left.shape != right.shape:
        raise CalibrationError(f"left and right images differ in size: {left.shape} vs {right.shape}")
    if left.dtype != np.uint8 or left.ndim not in (2, 3):
        raise ValueError(f"stereo images must be (H, W[, 3]) uint8, got {left.dtype}{left.shape}")


def disparities(
    left: np.ndarray, right: np.ndarray, num_disparities: int, cfg: StereoConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(left-reference, right-reference) disparities of a rectified pair: (H, W) float32 px, NaN = none."""
    _check_pair(left, right)
    channels = 1 if left.ndim == 2 else left.shape[2]
    matcher = sgbm_matcher(num_disparities, cfg, channels)
    d_left = matcher.compute(left, right).astype(np.float32) / 16.0
    # The right view as reference: mirror both images, swap them, mirror the result back.
    mirrored = matcher.compute(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
    d_right = np.ascontiguousarray(mirrored[:, ::-1]).astype(np.float32) / 16.0
    for d in (d_left, d_right):
        d[d < 0] = np.nan  # SGBM marks "no disparity" with minDisparity − 1
    return d_left, d_right


def left_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int, cfg: StereoConfig) -> np.ndarray:
    """Left-reference disparity only: (H, W) float32 px, NaN = none."""
    _check_pair(left, right)
    channels = 1 if left.ndim == 2 else left.shape[2]
    d = sgbm_matcher(num_disparities, cfg, channels).compute(left, right).astype(np.float32) / 16.0
    d[d < 0] = np.nan
    return d


def warp_to_right(d_left: np.ndarray) -> np.ndarray:
    """Right-reference disparity by forward-warping the left one (x_r = x − d); where two left pixels land on
    one right pixel the nearer surface (larger disparity) wins; right pixels nothing lands on are NaN (seen
    only by the right camera: occluded in the left)."""
    h, w = d_left.shape
    ys, xs = np.nonzero(~np.isnan(d_left))
    d = d_left[ys, xs]
    xr = np.rint(xs - d).astype(np.int64)
    keep = (xr >= 0) & (xr < w)
    ys, xr, d = ys[keep], xr[keep], d[keep]
    order = np.argsort(d, kind="stable")  # ascending: the largest disparity is written last and wins
    out = np.full((h, w), np.nan, np.float32)
    out[ys[order], xr[order]] = d[order]
    return out


def _grey(image: np.ndarray) -> np.ndarray:
    return (cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image).astype(np.float32)


def lr_difference(d_ref: np.ndarray, d_other: np.ndarray, direction: int) -> np.ndarray:
    """|d_ref(x) − d_other(x + direction · d_ref(x))| (px); NaN where either view has no disparity (SGBM leaves
    a band of ``num_disparities`` columns unmatched at one edge of each view: no evidence either way there).
    ``direction`` −1 for the left view as reference, +1 for the right."""
    h, w = d_ref.shape
    xs = np.arange(w, dtype=np.float32)[None, :] + direction * np.nan_to_num(d_ref, nan=0.0)
    cols = np.clip(np.rint(xs).astype(np.int64), 0, w - 1)
    other = d_other[np.arange(h)[:, None], cols]
    return np.abs(d_ref - other)


def confidence(left: np.ndarray, right: np.ndarray, d_left: np.ndarray, d_right: np.ndarray | None) -> np.ndarray:
    """(H, W) uint8 confidence of the left disparity, 1 (best) … 100 (worst; also every pixel without one).
    Without an independently matched ``d_right`` the left-right cue is "unknown" (0.5) everywhere."""
    has = ~np.isnan(d_left)
    if d_right is None:
        lr = np.full(d_left.shape, 0.5, np.float32)
    else:
        lr = np.clip(np.nan_to_num(lr_difference(d_left, d_right, -1), nan=1.0) / 2.0, 0, 1)  # unknown: 0.5
    d0 = np.where(has, d_left, 0.0).astype(np.float32)
    mean, mean_sq = cv2.blur(d0, (5, 5)), cv2.blur(d0 * d0, (5, 5))
    spread = np.clip(np.sqrt(np.maximum(mean_sq - mean * mean, 0)) / 3.0, 0, 1)
    gl, gr = _grey(left), _grey(right)
    h, w = d0.shape
    map_x = (np.arange(w, dtype=np.float32)[None, :] - d0).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    warped = cv2.remap(gr, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    cost = np.clip(cv2.blur(np.abs(gl - warped), (5, 5)) / 20.0, 0, 1)
    distance = cv2.distanceTransform(has.astype(np.uint8), cv2.DIST_L2, 3)
    near = np.clip(1.0 - distance / 8.0, 0, 1)
    doubt = 0.4 * lr + 0.3 * spread + 0.2 * cost + 0.1 * near
    out = (1 + np.rint(99 * doubt)).astype(np.uint8)
    out[~has] = 100
    return out


def depth_mm(
    disparity: np.ndarray, focal_px: float, baseline_mm: float, cfg: StereoConfig, lr_diff: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(depth uint16 mm with 0 = invalid, validity uint8 codes) from a disparity in px."""
    validity = np.full(disparity.shape, VALID, np.uint8)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = focal_px * baseline_mm / disparity
    validity[np.isnan(disparity) | (disparity <= 0)] = NO_MATCH
    if lr_diff is not None:
        with np.errstate(invalid="ignore"):
            validity[(validity == VALID) & (lr_diff > cfg.lr_max_diff_px)] = OCCLUDED
    validity[(validity == VALID) & (z < cfg.min_depth_mm)] = TOO_NEAR
    validity[(validity == VALID) & (z > cfg.max_depth_mm)] = TOO_FAR
    depth = np.where(validity == VALID, np.rint(np.nan_to_num(z, nan=0.0, posinf=0.0)), 0).astype(np.uint16)
    return depth, validity


@dataclass(frozen=True)
class StereoResult:
    depth_left: np.ndarray  # (H, W) uint16 mm
    depth_right: np.ndarray
    validity_left: np.ndarray  # (H, W) uint8 VALIDITY codes
    validity_right: np.ndarray
    confidence: np.ndarray  # (H, W) uint8 1–100, left view
    disparity_left: np.ndarray  # (H, W) float32 px, NaN = none
    num_disparities: int


def compute_depth(
    left: np.ndarray, right: np.ndarray, focal_px: float, baseline_mm: float, cfg: StereoConfig
) -> StereoResult:
    """Everything for one *rectified* pair. ``cfg.right_depth``: "warp" forward-warps the left disparity (one
    SGBM per pair; SGBM's own left-right check already ran), "match" runs SGBM with the right view as reference
    too (twice the time; also fills surfaces only the right camera sees, and adds an external LR check)."""
    n = num_disparities_for(focal_px, baseline_mm, cfg)
    if cfg.right_depth == "match":
        d_left, d_right = disparities(left, right, n, cfg)
        lr_left, lr_right = lr_difference(d_left, d_right, -1), lr_difference(d_right, d_left, +1)
        conf = confidence(left, right, d_left, d_right)
    else:
        d_left = left_disparity(left, right, n, cfg)
        d_right, lr_left, lr_right = warp_to_right(d_left), None, None
        conf = confidence(left, right, d_left, None)
    depth_l, valid_l = depth_mm(d_left, focal_px, baseline_mm, cfg, lr_left)
    depth_r, valid_r = depth_mm(d_right, focal_px, baseline_mm, cfg, lr_right)
    return StereoResult(depth_l, depth_r, valid_l, valid_r, conf, d_left, n)
