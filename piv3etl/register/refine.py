"""How far a homography can be trusted, and photometric (ECC) refinement that has to earn its place.

Both estimators report their error the same way, as the *split-half corner uncertainty*. The evidence is split in
two halves that share no data: the RANSAC inliers in two random halves, or the target image's tiles dealt at
random into two halves (``ecc_splits`` such deals, averaged). Each half gives its own estimate H₁, H₂. If the
halves are independent and alike, each has
twice the error covariance of the estimate from all the data, so half their difference has the same covariance as
the full estimate's error. The score is the largest of those half-differences over A's four corners and its centre,
in the target camera's full-resolution pixels. That is the same figure the accuracy tests compute against the
truth, so the score can be checked against it and not only ranked.

Coordinates: ``H`` maps A pixels to B pixels, pixel centres at integers. ``scaled`` returns the exact matrix of a
resize, so a homography found on smaller images moves to full resolution without bias.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from piv3etl.config import RegisterConfig

SPLIT_SEED = 20240611  # the halves are random but reproducible: one pair always gets one score
# ECC tiles (smaller on small images): far larger than JPEG blocks and ECC's blur, so halves are independent
TILE_PX = 64


def resized(grey: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """(image resized by ``factor`` ≤ 1, S with x_small = S · x_full).

    S is the resize's own mapping: each axis has its own factor (sizes are rounded to whole pixels) and pixel
    centres move by half a pixel. Dropping either gives a scale or shift bias that grows towards the corners."""
    h, w = grey.shape[:2]
    if factor >= 1.0:
        return grey, np.eye(3)
    size = (max(1, round(w * factor)), max(1, round(h * factor)))
    sx, sy = size[0] / w, size[1] / h
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return cv2.resize(grey, size, interpolation=cv2.INTER_AREA), S


def scaled(grey: np.ndarray, long_side: int) -> tuple[np.ndarray, np.ndarray]:
    """(image resized so its long side is at most ``long_side``, its S as in ``resized``)."""
    return resized(grey, long_side / max(grey.shape[:2]))


def local_scale(H: np.ndarray, x: float, y: float) -> float:
    """sqrt(|det J|) of the homography at (x, y): how many B pixels one A pixel covers (per axis, on average)."""
    p = H @ np.array([x, y, 1.0])
    w = p[2]
    J = (H[:2, :2] * w - np.outer(p[:2], H[2, :2])) / (w * w)
    return float(np.sqrt(abs(np.linalg.det(J))))


def probe_points(width: int, height: int) -> np.ndarray:
    """(5, 2) A's four corner pixels and its centre: where the accuracy of a homography is judged."""
    return np.array(
        [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1], [(width - 1) / 2, (height - 1) / 2]],
        np.float64,
    )


def map_points(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) points mapped by the homography H (3, 3)."""
    return cv2.perspectiveTransform(np.asarray(points, np.float64).reshape(-1, 1, 2), H)[:, 0]


def probe_distance(H1: np.ndarray, H2: np.ndarray, width: int, height: int) -> float:
    """Largest distance (B pixels) between A's corners and centre mapped by two homographies."""
    p = probe_points(width, height)
    return float(np.linalg.norm(map_points(H1, p) - map_points(H2, p), axis=1).max())


def match_uncertainty(pa: np.ndarray, pb: np.ndarray, width: int, height: int) -> float | None:
    """Split-half corner uncertainty of a least-squares fit to inlier matches pa → pb (full-resolution (N, 2)
    arrays); None with too few matches for two fits."""
    if len(pa) < 16:
        return None
    order = np.random.default_rng(SPLIT_SEED).permutation(len(pa))
    halves = order[: len(pa) // 2], order[len(pa) // 2 :]
    fits = [cv2.findHomography(pa[i], pb[i], 0)[0] for i in halves]
    if any(H is None for H in fits):
        return None
    return probe_distance(fits[0], fits[1], width, height) / 2


def matched_grey(rgb_a: np.ndarray, rgb_b: np.ndarray, H: np.ndarray, long_side: int) -> np.ndarray:
    """B as one float32 channel weighted to look like A's grey (BT.601 luma), fitted over the overlap.

    Two cameras weigh colours differently (white balance, colour matrices), so fixed luma weights on both sides
    leave a residual that follows the colours of the scene. ECC would read it as motion (half a pixel on a colour
    chart at a gain of ±15 %), and it would read it the same way in both halves of the split."""
    if rgb_b.ndim == 2 or rgb_a.ndim == 2:
        return (rgb_b if rgb_b.ndim == 2 else cv2.cvtColor(rgb_b, cv2.COLOR_RGB2GRAY)).astype(np.float32)
    small_b, Sb = scaled(rgb_b, long_side)
    small_a, Sa = scaled(cv2.cvtColor(rgb_a, cv2.COLOR_RGB2GRAY), long_side)
    size = (small_b.shape[1], small_b.shape[0])
    warped = cv2.warpPerspective(
        small_a.astype(np.float32), Sb @ H @ np.linalg.inv(Sa), size, flags=cv2.INTER_LINEAR, borderValue=-1.0
    )
    inside = cv2.erode((warped >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    colours = small_b[inside].astype(np.float64)
    weights = np.array([0.299, 0.587, 0.114])
    if len(colours) >= 100:
        design = np.column_stack([colours, np.ones(len(colours))])
        fit, *_ = np.linalg.lstsq(design, warped[inside].astype(np.float64), rcond=None)
        if np.all(np.isfinite(fit)) and fit[:3].sum() > 0:
            weights = fit[:3]
    return rgb_b.astype(np.float32) @ weights.astype(np.float32)


@dataclass(frozen=True)
class Refined:
    H: np.ndarray  # (3, 3) A → B at full resolution
    uncertainty_px: float  # split-half corner uncertainty, B's full-resolution pixels
    level_px: int  # long side of the images the final ECC ran on


def _ecc(
    template: np.ndarray, image: np.ndarray, warp: np.ndarray, mask: np.ndarray | None, cfg: RegisterConfig
) -> np.ndarray | None:
    """One ECC run (MOTION_HOMOGRAPHY) from ``warp`` (template → image coordinates); None if it fails."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.ecc_iterations, 1e-7)
    ones = np.full(image.shape, 255, np.uint8)
    try:
        if mask is None:
            # No mask: OpenCV takes None where its stubs want an array.
            _, out = cv2.findTransformECC(  # type: ignore[call-overload]
                template, image, warp.astype(np.float32), cv2.MOTION_HOMOGRAPHY, criteria, None, 5
            )
        else:
            _, out = cv2.findTransformECCWithMask(
                template, image, mask, ones, warp.astype(np.float32), cv2.MOTION_HOMOGRAPHY, criteria, 5
            )
    except cv2.error:
        return None
    out = out.astype(np.float64)
    return out / out[2, 2] if np.all(np.isfinite(out)) else None


def _tile_halves(shape: tuple[int, ...], split: int) -> tuple[np.ndarray, np.ndarray]:
    """Two complementary masks over B: its tiles dealt at random (seeded by ``split``) into two equal halves."""
    tile = int(np.clip(min(shape[:2]) // 8, 16, TILE_PX))
    rows, cols = -(-shape[0] // tile), -(-shape[1] // tile)
    deal = np.random.default_rng(SPLIT_SEED + split).permutation(rows * cols) % 2 == 0
    grid = np.kron(deal.reshape(rows, cols), np.ones((tile, tile), bool))[: shape[0], : shape[1]]
    return np.where(grid, 255, 0).astype(np.uint8), np.where(grid, 0, 255).astype(np.uint8)


def _mean_of(estimates: list[np.ndarray], width: int, height: int) -> np.ndarray:
    """The homography through the mean positions of A's corners under several estimates."""
    corners = probe_points(width, height)[:4]
    mean = np.mean([map_points(H, corners) for H in estimates], axis=0)
    H = cv2.getPerspectiveTransform(corners.astype(np.float32), mean.astype(np.float32)).astype(np.float64)
    return H / H[2, 2]


def _level_factors(
    shape_a: tuple[int, ...], shape_b: tuple[int, ...], H: np.ndarray, long_side: int
) -> tuple[float, float]:
    """Resize factors for A and B at one ECC level: both at the pixel density of the coarser image (around A's
    centre), neither above ``long_side``. Warping the finer image down inside ECC would alias (a bias in the
    sweep at scale 0.5); warping it up only costs time, as the coarser image holds all the shared detail."""
    k = local_scale(H, shape_a[1] / 2, shape_a[0] / 2)  # B pixels per A pixel
    f_b = min(1.0, 1.0 / k, long_side / max(shape_b[:2]))
    f_a = min(1.0, k * f_b, long_side / max(shape_a[:2]))
    return f_a, f_b


def refine_ecc(grey_a: np.ndarray, grey_b: np.ndarray, H: np.ndarray, cfg: RegisterConfig) -> Refined | None:
    """ECC started from H, coarse to fine: all pixels at ``ecc_px``, then ``ecc_splits`` times two runs on
    complementary halves of B's tiles at ``ecc_fine_px``. The result is the mean of those runs, scored by how much
    the two halves of each split disagree. None if a run fails to converge."""
    h, w = grey_a.shape[:2]
    probes = probe_points(w, h)
    for level, fine in ((cfg.ecc_px, False), (cfg.ecc_fine_px, True)):
        f_a, f_b = _level_factors(grey_a.shape, grey_b.shape, H, level)
        a, Sa = resized(grey_a, f_a)
        b, Sb = resized(grey_b, f_b)
        a32, b32 = a.astype(np.float32), b.astype(np.float32)  # ECC needs one type on both sides
        # findTransformECC warps its input (A) onto the template (B): its warp maps B coordinates to A coordinates.
        start = np.linalg.inv(Sb @ H @ np.linalg.inv(Sa))
        masks = [m for k in range(cfg.ecc_splits) for m in _tile_halves(b.shape, k)] if fine else [None]
        runs = [_ecc(b32, a32, start, mask, cfg) for mask in masks]
        converged = [x for x in runs if x is not None]
        if len(converged) < len(runs):
            return None
        found = [np.linalg.inv(Sb) @ np.linalg.inv(x) @ Sa for x in converged]
        H = _mean_of(found, w, h) if fine else found[0] / found[0][2, 2]
    gaps = [map_points(found[k], probes) - map_points(found[k + 1], probes) for k in range(0, len(found), 2)]
    spread = np.sqrt(np.mean([np.sum(g**2, axis=1) for g in gaps], axis=0))  # per probe point, RMS over splits
    return Refined(H, float(spread.max()) / 2, max(b.shape))
