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


def second_view(image: np.ndarray, scale: float, rotation: float = 0.03, tilt: tuple[float, float] = (2e-5, 2e-5),
                quality: int = 80, noise: float = 2.0, gains: tuple[float, float, float] = (1.1, 1.0, 0.9),
                crop: float = 0.85, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(second camera's RGB view, H mapping ``image`` pixels to it): rotated by ``rotation`` rad about the centre,
    tilted in perspective by ``tilt`` (x, y per pixel), scaled by ``scale``, cropped to ``crop`` of the scaled
    size around the centre (so no border is black), a gain per channel, Gaussian noise of σ = ``noise`` (drawn
    from ``seed``) and JPEG at ``quality``."""
    h, w = image.shape[:2]
    centre = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    c, s = np.cos(rotation), np.sin(rotation)
    turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    persp = np.array([[1, 0, 0], [0, 1, 0], [tilt[0], tilt[1], 1]])
    H0 = np.diag([scale, scale, 1.0]) @ persp @ turn @ centre
    width, height = max(16, int(scale * w * crop)), max(16, int(scale * h * crop))
    mid = cv2.perspectiveTransform(np.float64([[[w / 2, h / 2]]]), H0)[0, 0]
    H = np.array([[1, 0, width / 2 - mid[0]], [0, 1, height / 2 - mid[1]], [0, 0, 1.0]]) @ H0
    H /= H[2, 2]
    # A sensor integrates light over each pixel: render m× finer and average m × m blocks, so a reduced view is
    # not aliased (point-sampling it would be, and would bias any estimator towards the aliases).
    m = max(1, int(np.ceil(2 / scale)))
    fine = np.array([[m, 0, (m - 1) / 2], [0, m, (m - 1) / 2], [0, 0, 1.0]])  # output pixel centres at m× size
    out = cv2.warpPerspective(image, fine @ H, (width * m, height * m), flags=cv2.INTER_LINEAR)
    out = cv2.resize(out, (width, height), interpolation=cv2.INTER_AREA).astype(np.float64)
    grain = np.random.default_rng(seed).normal(0, noise, out.shape)
    out = np.clip(out * np.asarray(gains) + grain, 0, 255).astype(np.uint8)
    _, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(out[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return np.ascontiguousarray(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)[..., ::-1]), H
