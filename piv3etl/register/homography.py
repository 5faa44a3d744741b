"""Registration of two views of one scene by a homography: SIFT features, ratio-tested matches, MAGSAC++ RANSAC,
then ECC refinement on the overlapping content; scored by inliers, reprojection error, overlap and photometric
agreement. Pure functions over RGB uint8 arrays; ``H`` maps pixels of image A to pixels of image B.

Work happens at an analysis size (long side ≤ ``analysis_px``): the homography is moved to full resolution by the
scalings, H_full = S_b⁻¹ · H · S_a. ECC runs at ``ecc_px`` with its own scalings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from piv3etl.config import RegisterConfig


@dataclass(frozen=True)
class Registration:
    H: np.ndarray | None  # (3, 3) float64, A pixels → B pixels (full resolution); None when none was found
    status: str  # ok | weak | failed
    reason: str | None
    matches: int = 0
    inliers: int = 0
    reprojection_px: float | None = None  # RMS over RANSAC inliers after refinement, in B's full-res pixels
    overlap: float = 0.0  # fraction of B covered by the warped A
    photometric: float | None = None  # NCC of grey warped A and B over the overlap
    ecc_refined: bool = False
    parallax_fraction: float | None = None  # overlap pixels whose residual flow exceeds parallax_px
    scale: float | None = None  # sqrt(|det|) of H's linear part at A's centre: B pixels per A pixel
    notes: tuple[str, ...] = field(default_factory=tuple)


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb


def _scaled(grey: np.ndarray, long_side: int) -> tuple[np.ndarray, np.ndarray]:
    """(image scaled so its long side is at most ``long_side``, S with x_scaled = S · x_full)."""
    s = min(1.0, long_side / max(grey.shape[:2]))
    S = np.diag([s, s, 1.0])
    if s == 1.0:
        return grey, S
    size = (max(1, round(grey.shape[1] * s)), max(1, round(grey.shape[0] * s)))
    return cv2.resize(grey, size, interpolation=cv2.INTER_AREA), S


def local_scale(H: np.ndarray, x: float, y: float) -> float:
    """sqrt(|det J|) of the homography at (x, y): how many B pixels one A pixel covers (per axis, on average)."""
    p = H @ np.array([x, y, 1.0])
    w = p[2]
    J = (H[:2, :2] * w - np.outer(p[:2], H[2, :2])) / (w * w)
    return float(np.sqrt(abs(np.linalg.det(J))))


def corners_error(H_est: np.ndarray, H_true: np.ndarray, width: int, height: int) -> np.ndarray:
    """Distances (B pixels) between A's four corners mapped by the two homographies."""
    c = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64).reshape(-1, 1, 2)
    a = cv2.perspectiveTransform(c, H_est)[:, 0]
    b = cv2.perspectiveTransform(c, H_true)[:, 0]
    return np.linalg.norm(a - b, axis=1)


def _overlap_mask(H: np.ndarray, shape_a: tuple[int, int], shape_b: tuple[int, int]) -> np.ndarray:
    ones = np.full(shape_a[:2], 255, np.uint8)
    return cv2.warpPerspective(ones, H, (shape_b[1], shape_b[0]), flags=cv2.INTER_NEAREST) > 0


def _ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float | None:
    if mask.sum() < 100:
        return None
    x, y = a[mask].astype(np.float64), b[mask].astype(np.float64)
    x, y = x - x.mean(), y - y.mean()
    den = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / den) if den > 0 else None


def _refine_ecc(grey_a: np.ndarray, grey_b: np.ndarray, H: np.ndarray, cfg: RegisterConfig) -> np.ndarray | None:
    """ECC (MOTION_HOMOGRAPHY) started from H, at ``ecc_px``; None if it does not converge."""
    a, Sa = _scaled(grey_a, cfg.ecc_px)
    b, Sb = _scaled(grey_b, cfg.ecc_px)
    # findTransformECC warps its *input* (2nd argument) onto the template: input = A, so warp = H_scaled⁻¹ maps
    # template (B) coordinates to input (A) coordinates.
    H_s = Sb @ H @ np.linalg.inv(Sa)
    warp = np.linalg.inv(H_s).astype(np.float32)
    warp /= warp[2, 2]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.ecc_iterations, 1e-6)
    try:  # the mask argument is the *input's* valid area (all of A); template pixels mapping outside A are skipped
        _, warp = cv2.findTransformECC(b.astype(np.float32), a.astype(np.float32), warp, cv2.MOTION_HOMOGRAPHY,
                                       criteria, None, 5)
    except cv2.error:
        return None
    refined = np.linalg.inv(Sb) @ np.linalg.inv(warp.astype(np.float64)) @ Sa
    return refined / refined[2, 2]


def residual_flow_px(warped_a: np.ndarray, grey_b: np.ndarray) -> np.ndarray:
    """(H, W) magnitude of the dense flow from grey B to grey A already warped into B: the motion the homography
    leaves unexplained (both uint8, same shape)."""
    if warped_a.shape != grey_b.shape or warped_a.ndim != 2:
        raise ValueError(f"residual flow needs two grey images of one shape, got {warped_a.shape} and {grey_b.shape}")
    flow = cv2.calcOpticalFlowFarneback(grey_b, warped_a, None, 0.5, 3, 15, 3, 5, 1.2, 0)
    return np.linalg.norm(flow, axis=2)


def _residual_parallax(warped_a: np.ndarray, grey_b: np.ndarray, mask: np.ndarray, cfg: RegisterConfig) -> float:
    """Fraction of the overlap where dense flow between warped A and B still exceeds ``parallax_px``: content off
    the plane the homography explains (near objects seen from two positions)."""
    a, S = _scaled(warped_a, cfg.analysis_px)
    b, _ = _scaled(grey_b, cfg.analysis_px)
    m, _ = _scaled(mask.astype(np.uint8) * 255, cfg.analysis_px)
    magnitude = residual_flow_px(a, b) / S[0, 0]  # back to full-resolution pixels
    inside = m > 127
    return float((magnitude[inside] > cfg.parallax_px).mean()) if inside.any() else 0.0


def register_pair(rgb_a: np.ndarray, rgb_b: np.ndarray, cfg: RegisterConfig | None = None) -> Registration:
    """Homography A → B with quality scores; ``status`` failed (with the reason) when it cannot be trusted."""
    cfg = cfg or RegisterConfig()
    grey_a, grey_b = _grey(rgb_a), _grey(rgb_b)
    small_a, Sa = _scaled(grey_a, cfg.analysis_px)
    small_b, Sb = _scaled(grey_b, cfg.analysis_px)
    sift = cv2.SIFT_create(nfeatures=cfg.features)
    kp_a, des_a = sift.detectAndCompute(small_a, None)
    kp_b, des_b = sift.detectAndCompute(small_b, None)
    if des_a is None or des_b is None or len(kp_a) < cfg.min_inliers or len(kp_b) < cfg.min_inliers:
        return Registration(None, "failed", f"too few features ({0 if des_a is None else len(kp_a)} and "
                                            f"{0 if des_b is None else len(kp_b)}): textureless or blurred")
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des_a, des_b, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < cfg.ratio * n.distance]
    if len(good) < cfg.min_inliers:
        return Registration(None, "failed", f"only {len(good)} distinctive matches (need {cfg.min_inliers}): "
                                            "different scenes, too little overlap or too blurred",
                            matches=len(good))
    pa = np.float64([kp_a[m.queryIdx].pt for m in good])
    pb = np.float64([kp_b[m.trainIdx].pt for m in good])
    H_s, inlier_mask = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, cfg.ransac_px, maxIters=10000,
                                          confidence=0.9999)
    if H_s is None:
        return Registration(None, "failed", "RANSAC found no homography", matches=len(good))
    inl = inlier_mask.ravel().astype(bool)
    if inl.sum() < cfg.min_inliers:
        return Registration(None, "failed", f"{int(inl.sum())} RANSAC inliers of {len(good)} matches "
                                            f"(need {cfg.min_inliers})", matches=len(good), inliers=int(inl.sum()))
    H = np.linalg.inv(Sb) @ H_s @ Sa
    H /= H[2, 2]
    notes = []
    ecc = False
    if cfg.ecc:
        refined = _refine_ecc(grey_a, grey_b, H, cfg)
        if refined is not None and corners_error(refined, H, *grey_a.shape[::-1]).max() < cfg.ecc_max_shift_px:
            H, ecc = refined, True
        else:
            notes.append("ECC refinement did not converge; RANSAC homography kept")
    full_a = cv2.perspectiveTransform((pa / Sa[0, 0]).reshape(-1, 1, 2), H)[:, 0]
    residual = np.linalg.norm(full_a - pb / Sb[0, 0], axis=1)[inl]
    rms = float(np.sqrt(np.mean(residual ** 2)))
    mask = _overlap_mask(H, grey_a.shape, grey_b.shape)
    overlap = float(mask.mean())
    warped = cv2.warpPerspective(grey_a, H, (grey_b.shape[1], grey_b.shape[0]), flags=cv2.INTER_LINEAR)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    ncc = _ncc(warped, grey_b, inner)
    parallax = _residual_parallax(warped, grey_b, inner, cfg) if cfg.parallax and ncc is not None else None
    scale = local_scale(H, grey_a.shape[1] / 2, grey_a.shape[0] / 2)
    status, reason = "ok", None
    if overlap < cfg.min_overlap:
        status, reason = "failed", f"overlap {overlap:.1%} below {cfg.min_overlap:.0%}"
    elif ncc is None or ncc < cfg.min_photometric:
        status, reason = "failed", f"photometric agreement {ncc if ncc is None else round(ncc, 3)} below " \
                                   f"{cfg.min_photometric}: the warped views do not show the same content"
    elif not 1 / cfg.max_scale <= scale <= cfg.max_scale:
        status, reason = "failed", f"implausible scale {scale:.2f}"
    elif inl.sum() < cfg.weak_inliers or ncc < cfg.weak_photometric or (parallax or 0) > cfg.max_parallax_fraction:
        status = "weak"
        reason = (f"{int(inl.sum())} inliers, photometric {ncc:.3f}"
                  + (f", {parallax:.0%} of the overlap off the plane (parallax)" if parallax else ""))
    return Registration(H, status, reason, matches=len(good), inliers=int(inl.sum()),
                        reprojection_px=rms, overlap=overlap, photometric=ncc, ecc_refined=ecc,
                        parallax_fraction=parallax, scale=scale, notes=tuple(notes))
