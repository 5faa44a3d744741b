"""Procedural scenes in linear RGB, deterministic for a seed, detailed enough for sharpness and matching tests."""

from __future__ import annotations

import cv2
import numpy as np


def render_scene(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float32 linear RGB in [0, 1]: a graded background, textured shapes and fine detail.

    Mean grey level sits near 0.2 (linear) with colours balanced around neutral, so a correctly developed render
    fires no quality flag.
    """
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    base = rng.uniform(0.12, 0.22)
    img: np.ndarray = np.empty((height, width, 3), np.float32)
    tilt = rng.uniform(-0.06, 0.06, size=3)
    for ch in range(3):
        img[..., ch] = base + tilt[ch] * (yy / height - 0.5) + 0.05 * (xx / width)
    scale = min(height, width)
    canvas = np.zeros_like(img)
    for _ in range(28):
        colour = tuple(float(v) for v in rng.uniform(0.05, 0.75, size=3))
        kind = rng.integers(0, 3)
        cx, cy = int(rng.uniform(0, width)), int(rng.uniform(0, height))
        size = int(rng.uniform(0.04, 0.18) * scale)
        if kind == 0:
            cv2.rectangle(canvas, (cx - size, cy - size // 2), (cx + size, cy + size // 2), colour, -1)
        elif kind == 1:
            cv2.circle(canvas, (cx, cy), size // 2 + 1, colour, -1, lineType=cv2.LINE_AA)
        else:
            pts = rng.uniform(-size, size, size=(5, 2)).astype(np.int32) + np.array([cx, cy], np.int32)
            cv2.fillPoly(canvas, [pts], colour, lineType=cv2.LINE_AA)
    mask = canvas.sum(axis=2, keepdims=True) > 0
    img = np.where(mask, canvas, img)
    # Fine texture (band-limited noise) so that a sharp image has real high frequencies at any resolution.
    grain: np.ndarray = rng.normal(0, 1, size=(max(8, height // 4), max(8, width // 4))).astype(np.float32)
    grain = cv2.resize(grain, (width, height), interpolation=cv2.INTER_CUBIC)
    img *= 1.0 + 0.12 * grain[..., None]
    step = max(8, scale // 24)
    checker = (((xx // step) + (yy // step)) % 2).astype(np.float32)
    x0, y0 = int(width * 0.62), int(height * 0.08)
    img[y0 : y0 + scale // 4, x0 : x0 + scale // 4] = (
        0.08 + 0.5 * checker[y0 : y0 + scale // 4, x0 : x0 + scale // 4]
    )[..., None]
    # Re-centre colours on neutral: the scene as a whole is grey-balanced.
    means = img.reshape(-1, 3).mean(axis=0)
    img *= (means.mean() / means)[None, None, :]
    return np.clip(img, 0.0, 1.0)


def view(
    scene: np.ndarray, height: int, width: int, *, zoom: float = 1.0, shift: tuple[float, float] = (0, 0)
) -> np.ndarray:
    """Another camera's view of ``scene``: centre crop of 1/zoom of it, shifted (fractions), resized to H×W."""
    sh, sw = scene.shape[:2]
    aspect = width / height
    ch = min(sh, sw / aspect) / zoom
    cw = ch * aspect
    cx, cy = sw / 2 + shift[0] * sw, sh / 2 + shift[1] * sh
    x0, y0 = int(max(0, cx - cw / 2)), int(max(0, cy - ch / 2))
    crop = scene[y0 : y0 + int(ch), x0 : x0 + int(cw)]
    return cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA)


def encode_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → 8-bit sRGB (IEC 61966-2-1 transfer curve)."""
    x = np.clip(linear, 0, 1)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def mosaic_rggb_like(
    linear: np.ndarray,
    pattern: str,
    neutral: tuple[float, float, float],
    black: int,
    white: int,
    exposure: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Sample a linear RGB image through a 2×2 CFA (``pattern`` like "RGGB") into uint16 sensor values."""
    if len(pattern) != 4 or set(pattern) - set("RGB"):
        raise ValueError(f"CFA pattern must be 4 letters of R, G, B, got {pattern!r}")
    h, w = linear.shape[:2]
    cam = linear * np.asarray(neutral, np.float32)[None, None, :] * exposure
    out = np.empty((h, w), np.float32)
    index = {"R": 0, "G": 1, "B": 2}
    for k, letter in enumerate(pattern):
        dy, dx = divmod(k, 2)
        out[dy::2, dx::2] = cam[dy::2, dx::2, index[letter]]
    out = black + out * (white - black)
    out += rng.normal(0, 0.002 * (white - black), size=out.shape).astype(np.float32)
    return np.clip(np.round(out), 0, white).astype(np.uint16)
