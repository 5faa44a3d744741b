"""Differentiable view warping between two pinhole cameras (pure torch; shapes checked, as kornia.geometry does).

Conventions: images (B, C, H, W); depth (B, 1, H, W) in **metres** along the camera z axis (0 = unknown);
poses ``T_a_to_b`` (B, 4, 4) map points of camera a into camera b (X_b = T · X_a), the ZED/OpenCV camera frame
(x right, y down, z forward); intrinsics K (B, 3, 3) in pixels of these images.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _check(name: str, t: torch.Tensor, shape: tuple[int | None, ...]) -> None:
    if t.ndim != len(shape) or any(s is not None and t.shape[i] != s for i, s in enumerate(shape)):
        want = "×".join("*" if s is None else str(s) for s in shape)
        raise ValueError(f"{name}: expected shape {want}, got {tuple(t.shape)}")


def pixel_grid(
    h: int, w: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """(3, H·W) homogeneous pixel centres [u, v, 1] (u = column, v = row)."""
    v, u = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype), torch.arange(w, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, device=device, dtype=dtype)])


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(B, 3, H·W) camera points of every pixel: X = depth · K⁻¹ [u, v, 1]."""
    b, _, h, w = depth.shape
    rays = torch.linalg.inv(K) @ pixel_grid(h, w, depth.device, depth.dtype)  # (B, 3, HW)
    return rays * depth.reshape(b, 1, h * w)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2, N) pixel coordinates and (B, 1, N) depth of camera points (B, 3, N)."""
    uvw = K @ points
    z = uvw[:, 2:3]
    return uvw[:, :2] / z.clamp(min=eps), z


def transform(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Apply (B, 4, 4) rigid transforms to (B, 3, N) points."""
    return T[:, :3, :3] @ points + T[:, :3, 3:]


def inverse_warp(
    src: torch.Tensor, depth_tgt: torch.Tensor, T_tgt_to_src: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render the target view by sampling ``src`` where each target pixel lands in the source camera.

    src (B, C, H, W); depth_tgt (B, 1, H, W) metres; T_tgt_to_src (B, 4, 4); K (B, 3, 3).
    Returns (warped (B, C, H, W), valid (B, 1, H, W) float: the target pixel had depth and lands inside ``src``
    in front of the camera). Bilinear, differentiable in ``src``, ``depth_tgt`` and the pose.
    """
    b, c, h, w = src.shape
    _check("depth_tgt", depth_tgt, (b, 1, h, w))
    _check("T_tgt_to_src", T_tgt_to_src, (b, 4, 4))
    _check("K", K, (b, 3, 3))
    points = transform(backproject(depth_tgt, K), T_tgt_to_src)
    uv, z = project(points, K)
    gx = 2 * uv[:, 0] / max(w - 1, 1) - 1  # align_corners=True: pixel centre 0 → −1, W−1 → +1
    gy = 2 * uv[:, 1] / max(h - 1, 1) - 1
    grid = torch.stack([gx, gy], dim=-1).reshape(b, h, w, 2)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    edge = 1 + 1e-6  # the last pixel centre projects to 1 ± rounding
    inside = (gx.abs() <= edge) & (gy.abs() <= edge) & (z[:, 0] > 1e-6) & (depth_tgt.reshape(b, -1) > 0)
    return warped, inside.reshape(b, 1, h, w).to(src.dtype)


def forward_splat(
    depth_src: torch.Tensor, T_src_to_tgt: torch.Tensor, K: torch.Tensor, values: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Splat source pixels into the target view with a z-buffer (the nearest point wins each target pixel).

    depth_src (B, 1, H, W) metres (0 = no point); T_src_to_tgt (B, 4, 4); K (B, 3, 3); optional values
    (B, C, H, W) carried along (e.g. colours). Returns (depth_tgt (B, 1, H, W) metres, 0 where nothing landed;
    visible (B, 1, H, W) float; splatted values or None). Rounds to the nearest target pixel: sparse by nature
    (holes where the target sees what the source did not). Not differentiable in the depth (a z-buffer selects).
    """
    b, _, h, w = depth_src.shape
    _check("T_src_to_tgt", T_src_to_tgt, (b, 4, 4))
    _check("K", K, (b, 3, 3))
    uv, z = project(transform(backproject(depth_src, K), T_src_to_tgt), K)
    u, v, z = torch.round(uv[:, 0]).long(), torch.round(uv[:, 1]).long(), z[:, 0]
    ok = (depth_src.reshape(b, -1) > 0) & (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out_depth = torch.zeros(b, h * w, dtype=depth_src.dtype, device=depth_src.device)
    out_values = (
        None if values is None else torch.zeros(b, values.shape[1], h * w, dtype=values.dtype, device=values.device)
    )
    for i in range(b):  # per image: scatter_reduce "amin" is the z-buffer
        idx = (v[i] * w + u[i])[ok[i]]
        zi = z[i][ok[i]]
        nearest = torch.full((h * w,), float("inf"), dtype=zi.dtype, device=zi.device)
        nearest = nearest.scatter_reduce(0, idx, zi, reduce="amin")
        hit = torch.isfinite(nearest)
        out_depth[i, hit] = nearest[hit]
        if values is not None and out_values is not None:
            winner = zi == nearest[idx]  # the points that are the nearest of their target pixel
            src_values = values[i].reshape(values.shape[1], -1)[:, ok[i]]
            out_values[i][:, idx[winner]] = src_values[:, winner]
    visible = (out_depth > 0).to(depth_src.dtype).reshape(b, 1, h, w)
    splatted = None if out_values is None else out_values.reshape(b, -1, h, w)
    return out_depth.reshape(b, 1, h, w), visible, splatted
