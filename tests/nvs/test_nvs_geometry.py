"""NVS warping and metrics: identity, a known scene and pose, z-buffer splatting, SSIM equal to scikit-image."""

from __future__ import annotations

import numpy as np
import pytest
import skimage.data
import torch
from skimage.metrics import structural_similarity

from piv3etl.nvs.metrics import l1, ssim
from piv3etl.nvs.warp import forward_splat, inverse_warp
from piv3etl.sample.rgbd import PLANES, camera_pose, render, texture

K = np.array([[100.0, 0, 47.5], [0, 100.0, 35.5], [0, 0, 1.0]])
SIZE = (96, 72)


def tensors(rgb, depth_mm):
    return (
        torch.from_numpy(rgb).permute(2, 0, 1)[None].double() / 255,
        torch.from_numpy(depth_mm.astype(np.float64) / 1000)[None, None],
    )


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    textures = [texture(rng, 512) for _ in PLANES]
    return [render(camera_pose(k), K, SIZE, textures) for k in (0, 2)]


def test_identity_pose_reproduces_the_source_exactly(scene):
    src, depth = tensors(*scene[0])
    Kt = torch.from_numpy(K)[None]
    warped, valid = inverse_warp(src, depth, torch.eye(4, dtype=torch.float64)[None], Kt)
    assert valid.all()
    assert torch.allclose(warped, src, atol=1e-9)


def test_known_depth_and_pose_reproduce_the_target_on_visible_pixels(scene):
    (src_rgb, src_d), (tgt_rgb, tgt_d) = scene
    src, depth_src = tensors(src_rgb, src_d)
    tgt, depth_tgt = tensors(tgt_rgb, tgt_d)
    T_tgt_to_src = torch.from_numpy(np.linalg.inv(camera_pose(0)) @ camera_pose(2))[None]  # metres
    Kt = torch.from_numpy(K)[None]
    warped, valid = inverse_warp(src, depth_tgt, T_tgt_to_src, Kt)
    # visible = lands inside the source and is not hidden there (the target point is the source's nearest)
    splat, landed, _ = forward_splat(depth_src, torch.linalg.inv(T_tgt_to_src), Kt)
    seen = valid.bool() & landed.bool() & ((splat - depth_tgt).abs() < 0.02 * depth_tgt)
    err = (warped - tgt).abs().mean(dim=1, keepdim=True)[seen]
    assert seen.float().mean() > 0.8
    # bilinear resampling of a textured, mm-rounded scene: stated tolerance 0.02 median, 0.08 at the 95th pct
    assert float(err.median()) < 0.02 and float(err.quantile(0.95)) < 0.08


def test_splatting_keeps_the_nearest_point():
    depth = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    depth[0, 0, 1, 1] = 2.0
    depth[0, 0, 1, 2] = 4.0  # lands on the same target pixel as (1, 1) after the shift below
    values = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    values[0, 0, 1, 1], values[0, 0, 1, 2] = 10.0, 20.0
    K2 = torch.tensor([[[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 0, 3] = 0.16  # Δu = f·t/z: +0.8 px at 2 m (1 → 1.8), +0.4 px at 4 m (2 → 2.4): both land on column 2
    out, visible, carried = forward_splat(depth, T, K2, values)
    assert float(out[0, 0, 1, 2]) == 2.0 and float(carried[0, 0, 1, 2]) == 10.0
    assert int(visible.sum()) == 1


def test_warp_checks_shapes():
    with pytest.raises(ValueError, match="depth_tgt"):
        inverse_warp(torch.zeros(1, 3, 8, 8), torch.zeros(1, 1, 4, 4), torch.eye(4)[None], torch.eye(3)[None])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ssim_equals_scikit_image_on_random_images(seed):
    rng = np.random.default_rng(seed)
    a = rng.random((48, 64, 3))
    b = np.clip(a + rng.normal(0, 0.1 * (seed + 1), a.shape), 0, 1)
    ref = structural_similarity(
        a, b, channel_axis=-1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1
    )
    assert abs(ssim(a, b) - ref) < 1e-4
    assert l1(a, b) == pytest.approx(float(np.abs(a - b).mean()))


def test_ssim_equals_scikit_image_on_real_images_and_batches():
    a = skimage.data.astronaut()[::2, ::2] / 255.0
    b = skimage.data.chelsea()[:256, :256] / 255.0
    b = np.pad(b, ((0, 0), (0, 0), (0, 0)))[: a.shape[0], : a.shape[1]]
    ref = structural_similarity(
        a, b, channel_axis=-1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1
    )
    assert abs(ssim(a, b) - ref) < 1e-4
    batch_a = torch.from_numpy(np.stack([a, b])).permute(0, 3, 1, 2)
    batch_b = torch.from_numpy(np.stack([b, b])).permute(0, 3, 1, 2)
    per_image = ssim(batch_a, batch_b)
    assert per_image.shape == (2,) and abs(float(per_image[0]) - ref) < 1e-4 and float(per_image[1]) == 1.0
    with pytest.raises(ValueError, match="differ in shape"):
        ssim(a, b[:-1])
