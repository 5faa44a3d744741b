"""Registration of two views of one scene by a homography: SIFT features, ratio-tested matches, MAGSAC++ RANSAC
and a least-squares fit to its inliers, then ECC refinement (``refine.py``) kept only when it is surer than the
features and agrees with them. Pure functions over RGB uint8 arrays; ``H`` maps pixels of image A to pixels of
image B (full resolution, pixel centres at integers).

Features are found at an analysis size (long side ≤ ``analysis_px``) and moved to full resolution by the exact
resize matrices, H_full = S_b⁻¹ · H · S_a.

The status follows ``uncertainty_px``, the split-half corner uncertainty of the homography that was kept. The other
figures (overlap, photometric agreement, scale, parallax) catch pairs that are consistent but wrong: other
scenes, or content off the plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from piv3etl.config import RegisterConfig
from piv3etl.register.refine import (
    local_scale,
    map_points,
    match_uncertainty,
    matched_grey,
    probe_distance,
    refine_ecc,
    scaled,
)


@dataclass(frozen=True)
class Registration:
    H: np.ndarray | None  # (3, 3) float64, A pixels → B pixels (full resolution); None when none was found
    status: str  # ok | weak | failed
    reason: str | None
    matches: int = 0
    inliers: int = 0
    reprojection_px: float | None = None  # RMS over the inliers under the final H, B's full-res pixels (match noise)
    overlap: float = 0.0  # fraction of B covered by the warped A
    photometric: float | None = None  # NCC of grey warped A and B over the overlap
    ecc_refined: bool = False
    uncertainty_px: float | None = None  # split-half corner uncertainty of H (see refine.py), B full-res pixels
    feature_uncertainty_px: float | None = None  # the same for the feature (RANSAC) estimate
    ecc_uncertainty_px: float | None = None  # the same for the ECC estimate, kept or not
    parallax_fraction: float | None = None  # overlap pixels whose residual flow exceeds parallax_px
    scale: float | None = None  # sqrt(|det|) of H's linear part at A's centre: B pixels per A pixel
    notes: tuple[str, ...] = field(default_factory=tuple)


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb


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


def residual_flow_px(warped_a: np.ndarray, grey_b: np.ndarray) -> np.ndarray:
    """(H, W) magnitude of the dense flow from grey B to grey A already warped into B: the motion the homography
    leaves unexplained (both uint8, same shape)."""
    if warped_a.shape != grey_b.shape or warped_a.ndim != 2:
        raise ValueError(f"residual flow needs two grey images of one shape, got {warped_a.shape} and {grey_b.shape}")
    # No initial flow: OpenCV takes None where its stubs want an array.
    flow = cv2.calcOpticalFlowFarneback(grey_b, warped_a, None, 0.5, 3, 15, 3, 5, 1.2, 0)  # type: ignore[call-overload]
    return np.linalg.norm(flow, axis=2)


def _residual_parallax(warped_a: np.ndarray, grey_b: np.ndarray, mask: np.ndarray, cfg: RegisterConfig) -> float:
    """Fraction of the overlap where dense flow between warped A and B still exceeds ``parallax_px``: content off
    the plane the homography explains (near objects seen from two positions)."""
    a, S = scaled(warped_a, cfg.analysis_px)
    b, _ = scaled(grey_b, cfg.analysis_px)
    m, _ = scaled(mask.astype(np.uint8) * 255, cfg.analysis_px)
    magnitude = residual_flow_px(a, b) / S[0, 0]  # back to full-resolution pixels
    inside = m > 127
    return float((magnitude[inside] > cfg.parallax_px).mean()) if inside.any() else 0.0


def _refined(
    rgb_a: np.ndarray,
    rgb_b: np.ndarray,
    grey_a: np.ndarray,
    H: np.ndarray,
    feature_u: float | None,
    cfg: RegisterConfig,
) -> tuple[np.ndarray, float | None, float | None, bool, list[str]]:
    """(H kept, its uncertainty, the ECC uncertainty, whether ECC was kept, notes): the ECC result when an
    independent check says it is better than the feature estimate ``H``, else ``H``."""
    if not cfg.ecc:
        return H, feature_u, None, False, []
    refined = refine_ecc(grey_a, matched_grey(rgb_a, rgb_b, H, cfg.analysis_px), H, cfg)
    if refined is None:
        return H, feature_u, None, False, ["ECC refinement did not converge; feature homography kept"]
    moved = probe_distance(refined.H, H, grey_a.shape[1], grey_a.shape[0])
    bound = cfg.ecc_agreement * np.hypot(feature_u or 0.0, refined.uncertainty_px) + cfg.ecc_agreement_px
    # Surer than the features (the split-half check, independent of the ECC objective) and within their reach: ECC
    # converging into a wrong basin is consistent with itself, not with the matches.
    if feature_u is not None and refined.uncertainty_px < feature_u and moved <= bound:
        return refined.H, refined.uncertainty_px, refined.uncertainty_px, True, []
    shown = "n/a" if feature_u is None else f"{feature_u:.3f} px"
    return (
        H,
        feature_u,
        refined.uncertainty_px,
        False,
        [
            f"ECC refinement not kept (uncertainty {refined.uncertainty_px:.3f} px vs features {shown}, "
            f"moved A's corners {moved:.2f} px)"
        ],
    )


def register_pair(rgb_a: np.ndarray, rgb_b: np.ndarray, cfg: RegisterConfig | None = None) -> Registration:
    """Homography A → B with quality scores; ``status`` failed (with the reason) when it cannot be trusted."""
    cfg = cfg or RegisterConfig()
    grey_a, grey_b = _grey(rgb_a), _grey(rgb_b)
    small_a, Sa = scaled(grey_a, cfg.analysis_px)
    small_b, Sb = scaled(grey_b, cfg.analysis_px)
    sift = cv2.SIFT_create(nfeatures=cfg.features)  # type: ignore[attr-defined]  # missing from OpenCV's stubs
    kp_a, des_a = sift.detectAndCompute(small_a, None)
    kp_b, des_b = sift.detectAndCompute(small_b, None)
    if des_a is None or des_b is None or len(kp_a) < cfg.min_inliers or len(kp_b) < cfg.min_inliers:
        return Registration(
            None,
            "failed",
            f"too few features ({0 if des_a is None else len(kp_a)} and "
            f"{0 if des_b is None else len(kp_b)}): textureless or blurred",
        )
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des_a, des_b, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < cfg.ratio * n.distance]
    if len(good) < cfg.min_inliers:
        return Registration(
            None,
            "failed",
            f"only {len(good)} distinctive matches (need {cfg.min_inliers}): "
            "different scenes, too little overlap or too blurred",
            matches=len(good),
        )
    pa = np.array([kp_a[m.queryIdx].pt for m in good], np.float64)
    pb = np.array([kp_b[m.trainIdx].pt for m in good], np.float64)
    H_s, inlier_mask = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, cfg.ransac_px, maxIters=10000, confidence=0.9999)
    if H_s is None:
        return Registration(None, "failed", "RANSAC found no homography", matches=len(good))
    inl = inlier_mask.ravel().astype(bool)
    if inl.sum() < cfg.min_inliers:
        return Registration(
            None,
            "failed",
            f"{int(inl.sum())} RANSAC inliers of {len(good)} matches (need {cfg.min_inliers})",
            matches=len(good),
            inliers=int(inl.sum()),
        )
    full_a, full_b = map_points(np.linalg.inv(Sa), pa[inl]), map_points(np.linalg.inv(Sb), pb[inl])
    # MAGSAC++ returns its best sample's model, not a fit to all its inliers: least squares over them was up to 3×
    # more accurate in the sweep (bench/register.py), and it is the estimator the split-half score describes.
    H = cv2.findHomography(full_a, full_b, 0)[0]
    if H is None:
        H = np.linalg.inv(Sb) @ H_s @ Sa
    H = H / H[2, 2]
    width, height = grey_a.shape[1], grey_a.shape[0]
    feature_u = match_uncertainty(full_a, full_b, width, height)
    H, uncertainty, ecc_u, ecc, notes = _refined(rgb_a, rgb_b, grey_a, H, feature_u, cfg)
    residual = np.linalg.norm(map_points(H, full_a) - full_b, axis=1)
    rms = float(np.sqrt(np.mean(residual**2)))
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
        status, reason = (
            "failed",
            f"photometric agreement {ncc if ncc is None else round(ncc, 3)} below "
            f"{cfg.min_photometric}: the warped views do not show the same content",
        )
    elif not 1 / cfg.max_scale <= scale <= cfg.max_scale:
        status, reason = "failed", f"implausible scale {scale:.2f}"
    elif uncertainty is not None and uncertainty > cfg.max_uncertainty_px:
        status, reason = "failed", f"corner uncertainty {uncertainty:.2f} px above {cfg.max_uncertainty_px} px"
    else:
        why = [
            "too few inliers to measure the corner uncertainty"
            if uncertainty is None
            else f"corner uncertainty {uncertainty:.2f} px above {cfg.weak_uncertainty_px} px"
            if uncertainty > cfg.weak_uncertainty_px
            else None,
            f"{int(inl.sum())} inliers" if inl.sum() < cfg.weak_inliers else None,
            f"photometric {ncc:.3f}" if ncc < cfg.weak_photometric else None,
            f"{parallax:.0%} of the overlap off the plane (parallax)"
            if (parallax or 0) > cfg.max_parallax_fraction
            else None,
        ]
        if any(why):
            status, reason = "weak", ", ".join(w for w in why if w)
    return Registration(
        H,
        status,
        reason,
        matches=len(good),
        inliers=int(inl.sum()),
        reprojection_px=rms,
        uncertainty_px=uncertainty,
        feature_uncertainty_px=feature_u,
        ecc_uncertainty_px=ecc_u,
        overlap=overlap,
        photometric=ncc,
        ecc_refined=ecc,
        parallax_fraction=parallax,
        scale=scale,
        notes=tuple(notes),
    )
