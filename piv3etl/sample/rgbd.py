"""A synthetic RGB-D sequence with exact depth and poses, written as an RGB-D folder (Open3D/Redwood style):
``color/NNNNN.png``, ``depth/NNNNN.png`` (uint16 mm), ``trajectory.log`` (camera-to-world, metres) and
``intrinsics.json``. The scene: a textured back wall at 4 m and two textured boards at 1.6 m and 2.4 m; the camera
slides sideways and turns slightly, so near boards show parallax and disocclusions (what NVS must handle)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

# (plane depth z in world metres, x range, y range) — boards are axis-aligned rectangles facing the camera
PLANES = ((4.0, (-9.0, 9.0), (-6.0, 6.0)), (2.4, (0.1, 0.9), (-0.5, 0.4)), (1.6, (-0.8, -0.2), (-0.2, 0.6)))


def texture(rng: np.random.Generator, size: int = 1024) -> np.ndarray:
    noise = cv2.GaussianBlur(rng.integers(0, 256, (size, size, 3)).astype(np.uint8), (0, 0), 3)
    yy, xx = np.mgrid[0:size, 0:size]
    stripes = (127 + 100 * np.sin(xx / 9.0) * np.cos(yy / 13.0)).astype(np.uint8)
    return cv2.addWeighted(noise, 0.6, np.dstack([stripes, stripes[::-1], stripes.T]), 0.4, 0)


def camera_pose(k: int) -> np.ndarray:
    """Camera-to-world pose of frame k (metres): sliding right 2 cm per frame, yawing 0.3° per frame."""
    yaw = np.radians(0.3 * k - 3.0)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
    T[:3, 3] = (0.02 * k - 0.3, 0.005 * np.sin(k / 3), 0.0)
    return T


def render(
    pose: np.ndarray, K: np.ndarray, size: tuple[int, int], textures: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8, depth uint16 mm) of the scene from camera-to-world ``pose``."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ pose[:3, :3].T
    origin = pose[:3, 3]
    best = np.full((h, w), np.inf)
    rgb = np.zeros((h, w, 3), np.uint8)
    for (z, (x0, x1), (y0, y1)), tex in zip(PLANES, textures):
        s = (z - origin[2]) / rays[..., 2]
        P = origin + rays * s[..., None]
        hit = (s > 0) & (P[..., 0] >= x0) & (P[..., 0] <= x1) & (P[..., 1] >= y0) & (P[..., 1] <= y1) & (s < best)
        n = tex.shape[0]
        mx = ((P[..., 0] - x0) / (x1 - x0) * (n - 1)).astype(np.float32)
        my = ((P[..., 1] - y0) / (y1 - y0) * (n - 1)).astype(np.float32)
        sample = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        rgb[hit], best[hit] = sample[hit], s[hit]
    # s is the ray parameter; rays have camera z = 1, so s is the depth along the camera axis
    depth = np.where(np.isfinite(best), np.rint(best * 1000), 0).astype(np.uint16)
    return rgb, depth


def write_rgbd_sequence(
    out: str | Path, *, frames: int = 24, size: tuple[int, int] = (160, 120), seed: int = 0
) -> Path:
    out = Path(out)
    (out / "color").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    textures = [texture(rng) for _ in PLANES]
    w, h = size
    f = 0.9 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    log = []
    for k in range(frames):
        pose = camera_pose(k)
        rgb, depth = render(pose, K, size, textures)
        cv2.imwrite(str(out / "color" / f"{k:05d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "depth" / f"{k:05d}.png"), depth)
        log.append(f"{k} {k} {k + 1}")
        log += [" ".join(f"{x:.9f}" for x in row) for row in pose]
    (out / "trajectory.log").write_text("\n".join(log) + "\n")
    (out / "intrinsics.json").write_text(json.dumps({"fx": f, "fy": f, "cx": K[0, 2], "cy": K[1, 2]}))
    return out
