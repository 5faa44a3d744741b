"""Rendered rectified stereo pairs with exact depth: textured fronto-parallel layers seen by two pinhole cameras
``baseline_mm`` apart (the right one at +x), as the ZED's rectified output would show them.

A scene is a small JSON-able ``spec`` (seed, size, focal length, baseline, layers), so ground truth can be kept in
``ground_truth.json`` and the exact depth map re-rendered from it by tests.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np


def make_spec(
    seed: int, size: tuple[int, int] = (672, 376), focal_px: float = 350.0, baseline_mm: float = 120.0
) -> dict[str, Any]:
    """A background wall at 2.5–5 m and two boxes at 0.8–2 m, placed from ``seed``."""
    rng = np.random.default_rng(seed)
    w, h = size
    layers: list[dict[str, Any]] = [
        {"depth_mm": float(rng.uniform(2500, 5000)), "x_mm": [-1e9, 1e9], "y_mm": [-1e9, 1e9]}
    ]
    for _ in range(2):
        z = float(rng.uniform(800, 2000))
        half_w, half_h = w / 2 / focal_px * z, h / 2 / focal_px * z  # the view's half extent at depth z
        cx, cy = rng.uniform(-0.5, 0.5) * half_w, rng.uniform(-0.4, 0.4) * half_h
        bw, bh = rng.uniform(0.2, 0.4) * half_w, rng.uniform(0.25, 0.45) * half_h
        layers.append({"depth_mm": z, "x_mm": [cx - bw, cx + bw], "y_mm": [cy - bh, cy + bh]})
    layers.sort(key=lambda layer: -layer["depth_mm"])  # far to near: nearer layers are drawn over
    return {"seed": seed, "size": [w, h], "focal_px": focal_px, "baseline_mm": baseline_mm, "layers": layers}


def render_pair(spec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left RGB, right RGB, left depth in mm as float64) for ``spec``; every pixel sees some layer."""
    w, h = spec["size"]
    f, b = spec["focal_px"], spec["baseline_mm"]
    rng = np.random.default_rng(spec["seed"] + 17)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (1024, 2048, 3)).astype(np.uint8), (3, 3), 0)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))

    def view(cam_x: float) -> tuple[np.ndarray, np.ndarray]:
        image = np.zeros((h, w, 3), np.uint8)
        depth = np.zeros((h, w))
        for k, layer in enumerate(spec["layers"]):
            z = layer["depth_mm"]
            x = (u - w / 2) / f * z + cam_x
            y = (v - h / 2) / f * z
            hit = (x >= layer["x_mm"][0]) & (x <= layer["x_mm"][1]) & (y >= layer["y_mm"][0]) & (y <= layer["y_mm"][1])
            # texture fixed to the layer's surface: about one texel per pixel at its depth
            mx = (x / z * f + 300 * k + 1024).astype(np.float32) % 2047
            my = (y / z * f + 150 * k + 512).astype(np.float32) % 1023
            sampled = cv2.remap(texture, mx, my, cv2.INTER_LINEAR)
            image[hit], depth[hit] = sampled[hit], z
        return image, depth

    origin = spec.get("camera_x_mm", 0.0)  # where the rig stands (a sequence moves it sideways)
    left, depth = view(origin)
    right, _ = view(origin + b)
    return left, right, depth
