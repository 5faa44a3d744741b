"""Another camera's view of a real photo, with the exact homography: the ground truth for registration tests and
benchmarks (scikit-image's photos ship with it, so nothing is downloaded)."""

from __future__ import annotations

import cv2
import numpy as np
import skimage.data


def photo(name: str) -> np.ndarray:
    """One of scikit-image's photos by name ("motorcycle": the left view of its Middlebury stereo pair)."""
    if name == "motorcycle":
        return skimage.data.stereo_motorcycle()[0]
    return getattr(skimage.data, name)()


def second_view(
    image: np.ndarray,
    scale: float,
    rotation: float = 0.03,
    tilt: tuple[float, float] = (2e-5, 2e-5),
    quality: int = 80,
    noise: float = 2.0,
    gains: tuple[float, float, float] = (1.1, 1.0, 0.9),
    crop: float = 0.85,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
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
    mid = cv2.perspectiveTransform(np.array([[[w / 2, h / 2]]], np.float64), H0)[0, 0]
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
    decoded = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
    assert decoded is not None  # bytes OpenCV has just encoded
    return np.ascontiguousarray(decoded[..., ::-1]), H
