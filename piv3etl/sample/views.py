"""Another camera's view of a real photo, with the exact homography: the ground truth for registration tests and
benchmarks (scikit-image's photos ship with it, so nothing is downloaded)."""

from __future__ import annotations

import cv2
import numpy as np
import skimage.data

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "motorcycle")


def photo(name: str) -> np.ndarray:
    return skimage.data.stereo_motorcycle()[0] if name == "motorcycle" else getattr(skimage.data, name)()


def random_homography(w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    """Perspective (corners moved up to 8 % of the size) and a scale of 0.5–2×."""
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = (src + rng.uniform(-0.08, 0.08, (4, 2)) * [w, h]) * rng.uniform(0.5, 2.0)
    return cv2.getPerspectiveTransform(src, np.float32(dst)).astype(np.float64)


def other_camera(image: np.ndarray, H: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The photo as another camera would deliver it: warped, colour-processed, noisy, JPEG-compressed."""
    h, w = image.shape[:2]
    corners = cv2.perspectiveTransform(np.float64([[[0, 0]], [[w, 0]], [[w, h]], [[0, h]]]), H)[:, 0]
    out = cv2.warpPerspective(image, H, (int(corners[:, 0].max()) + 1, int(corners[:, 1].max()) + 1),
                              flags=cv2.INTER_LINEAR).astype(np.float64) / 255
    out = out ** rng.uniform(0.8, 1.25) * rng.uniform(0.85, 1.15, 3)  # tone curve and white balance
    grey = out.mean(axis=2, keepdims=True)
    out = grey + (out - grey) * rng.uniform(0.7, 1.3)  # saturation
    out = np.clip(out * 255 + rng.normal(0, rng.uniform(1, 4), out.shape), 0, 255).astype(np.uint8)
    _, jpeg = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(60, 96))])
    return cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED)
