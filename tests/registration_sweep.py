"""The registration accuracy sweep shared by ``tests/register/test_register.py`` and ``bench/register.py``.

Real photos (from the shared corpus when it is there: developed DNGs, a TUM RGB-D frame, a Middlebury view; and
scikit-image's photos) are each re-rendered as a second camera through a known homography
(``piv3etl.sample.views.second_view``). The sweep covers scale 0.5–2× both ways, with random rotation, perspective,
JPEG quality 60–95, noise σ 1–8 and a gain per channel. Each pair is registered three ways: by ``register_pair``,
by ``register_pair`` without ECC (the feature estimate alone), and by the bare OpenCV recipe
(SIFT + ratio test + ``findHomography(USAC_MAGSAC, 1.0)`` at full resolution). All three are compared with the
truth at A's four corners and its centre.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.stats import spearmanr

from piv3etl.config import RegisterConfig
from piv3etl.register.homography import Registration, register_pair
from piv3etl.register.refine import probe_distance
from piv3etl.sample.views import photo, second_view
from tests.conftest import CORPUS

SCALES = (0.5, 0.7, 0.85, 1.2, 1.5, 2.0)
SKIMAGE_PHOTOS = ("astronaut", "coffee", "rocket")


def _developed(path: Path) -> np.ndarray:
    import rawpy

    with rawpy.imread(str(path)) as raw:
        return raw.postprocess(output_bps=8)


def _png(path: Path) -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1])


def photos() -> dict[str, np.ndarray]:
    """Name → RGB uint8: the corpus photos that exist here, then scikit-image's."""
    found: dict[str, np.ndarray] = {}
    corpus = {
        "colorchart": (CORPUS / "dng" / "colorchart.dng", _developed),
        "canon_eos_6d": (CORPUS / "dng" / "canon_eos_6d.dng", _developed),
        "tum": (CORPUS / "rgbd" / "open3d_rgbd" / "other_formats" / "TUM_color.png", _png),
        "teddy": (CORPUS / "stereo" / "middlebury" / "teddy" / "im2.png", _png),
    }
    for name, (path, load) in corpus.items():
        if path.is_file():
            found[name] = load(path)
    for name in SKIMAGE_PHOTOS:
        found[name] = photo(name)
    return found


def corner_error(H_est: np.ndarray | None, H_true: np.ndarray, width: int, height: int) -> float:
    """Largest distance (B pixels) between A's four corners and centre under the estimate and the truth."""
    return float("inf") if H_est is None else probe_distance(H_est, H_true, width, height)


def bare_homography(rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray | None:
    """The recipe a notebook would use: SIFT on both full-resolution images, ratio test 0.75, MAGSAC at 1 px."""
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(cv2.cvtColor(rgb_a, cv2.COLOR_RGB2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(rgb_b, cv2.COLOR_RGB2GRAY), None)
    if da is None or db is None or len(ka) < 4 or len(kb) < 4:
        return None
    good = [
        p[0]
        for p in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
        if len(p) == 2 and p[0].distance < 0.75 * p[1].distance
    ]
    if len(good) < 4:
        return None
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    return cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, 1.0)[0]


@dataclass(frozen=True)
class SweepResult:
    photo: str
    scale: float
    quality: int
    noise: float
    ours: Registration
    features: Registration  # register_pair without ECC
    error: float  # ours, B pixels
    features_error: float
    bare_error: float
    seconds: tuple[float, float]  # ours: (wall, CPU of this process's threads)
    bare_seconds: tuple[float, float]


def _timed(fn, *args):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, (time.perf_counter() - wall, time.process_time() - cpu)


def run_sweep(
    seed: int = 0, scales: tuple[float, ...] = SCALES, images: dict[str, np.ndarray] | None = None
) -> list[SweepResult]:
    rng = np.random.default_rng(seed)
    results = []
    for name, a in (images or photos()).items():
        h, w = a.shape[:2]
        for scale in scales:
            quality, noise = int(rng.integers(60, 96)), float(rng.uniform(1, 8))
            b, H = second_view(
                a,
                scale,
                rotation=rng.uniform(-0.05, 0.05),
                tilt=tuple(rng.uniform(-4e-5, 4e-5, 2)),
                quality=quality,
                noise=noise,
                gains=tuple(rng.uniform(0.85, 1.15, 3)),
                seed=seed,
            )
            ours, seconds = _timed(register_pair, a, b)
            features = register_pair(a, b, RegisterConfig(ecc=False))
            bare, bare_seconds = _timed(bare_homography, a, b)
            results.append(
                SweepResult(
                    name,
                    scale,
                    quality,
                    noise,
                    ours,
                    features,
                    corner_error(ours.H, H, w, h),
                    corner_error(features.H, H, w, h),
                    corner_error(bare, H, w, h),
                    seconds,
                    bare_seconds,
                )
            )
    return results


def score_agreement(results: list[SweepResult]) -> dict[str, float]:
    """Spearman rank correlation of ``uncertainty_px`` with the true corner error: over the kept estimates, over
    the feature-only estimates, and pooled (one score has to rank both); and the median error ÷ uncertainty."""

    def pairs(which: str) -> list[tuple[float, float]]:
        out = []
        for r in results:
            reg, err = (r.ours, r.error) if which == "ours" else (r.features, r.features_error)
            if reg.status != "failed" and reg.uncertainty_px:
                out.append((err, reg.uncertainty_px))
        return out

    ours, feats = np.array(pairs("ours")), np.array(pairs("features"))
    both = np.vstack([ours, feats])
    return {
        "spearman_kept": float(spearmanr(ours[:, 0], ours[:, 1]).statistic),
        "spearman_features": float(spearmanr(feats[:, 0], feats[:, 1]).statistic),
        "spearman_pooled": float(spearmanr(both[:, 0], both[:, 1]).statistic),
        "error_per_uncertainty_kept": float(np.median(ours[:, 0] / ours[:, 1])),
        "error_per_uncertainty_features": float(np.median(feats[:, 0] / feats[:, 1])),
    }


def table_by_scale(results: list[SweepResult]) -> str:
    """Markdown: per scale, median and max corner error of ours, the feature estimate and bare OpenCV."""
    lines = [
        "| scale | pairs | ours median | ours max | features median | features max | bare median | bare max |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for scale in sorted({r.scale for r in results}):
        rows = [r for r in results if r.scale == scale]
        cols = [np.array([getattr(r, k) for r in rows]) for k in ("error", "features_error", "bare_error")]
        cells = " | ".join(f"{np.median(c):.3f} | {np.max(c):.3f}" for c in cols)
        lines.append(f"| {scale:g}× | {len(rows)} | {cells} |")
    return "\n".join(lines)
