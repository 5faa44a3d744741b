"""Image metrics of the NVS evaluation: L1 and SSIM on [0, 1] images.

``ssim`` equals ``skimage.metrics.structural_similarity(a, b, channel_axis=-1, gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1)``: an 11-tap Gaussian window (σ = 1.5, truncated at 3.5 σ), C1 = 0.01²,
C2 = 0.03², the SSIM map averaged over pixels at least 5 px from the border and over channels.

Inputs: one H×W×3 image (numpy array or tensor) → a float; a batch B×3×H×W (tensor or array) → a (B,) tensor.
``l1_per_image`` / ``ssim_per_image`` take B×3×H×W tensors only and always return the (B,) tensor.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

ImageLike = np.ndarray | torch.Tensor

SIGMA, TRUNCATE = 1.5, 3.5
C1, C2 = 0.01**2, 0.03**2


def _as_batch(x: ImageLike) -> tuple[torch.Tensor, bool]:
    """(B, C, H, W) float64 tensor, and whether the input was a single H×W×C image."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    if t.ndim == 3:
        if t.shape[-1] not in (1, 3):
            raise ValueError(f"a single image must be H×W×3 (channels last), got {tuple(t.shape)}")
        return t.permute(2, 0, 1)[None].to(torch.float64), True
    if t.ndim == 4:
        return t.to(torch.float64), False
    raise ValueError(f"expected H×W×3 or B×3×H×W, got {tuple(t.shape)}")


def _pair(a: ImageLike, b: ImageLike) -> tuple[torch.Tensor, torch.Tensor, bool]:
    x, single = _as_batch(a)
    y, _ = _as_batch(b)
    if x.shape != y.shape:
        raise ValueError(f"images differ in shape: {tuple(x.shape)} vs {tuple(y.shape)}")
    return x, y, single


def l1(a: ImageLike, b: ImageLike) -> float | torch.Tensor:
    """Mean absolute difference."""
    x, y, single = _pair(a, b)
    per_image = l1_per_image(x, y)
    return float(per_image[0]) if single else per_image


def l1_per_image(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(B,) mean absolute differences of (B, C, H, W) images; float64 as ``l1`` computes it."""
    return (x.to(torch.float64) - y.to(torch.float64)).abs().mean(dim=(1, 2, 3))


def gaussian_window(sigma: float = SIGMA, truncate: float = TRUNCATE) -> torch.Tensor:
    radius = int(truncate * sigma + 0.5)
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def _filter(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable 'valid' Gaussian filtering of (B, C, H, W), per channel."""
    c = x.shape[1]
    k = g.numel()
    x = F.conv2d(x, g.reshape(1, 1, 1, k).expand(c, 1, 1, k), groups=c)
    return F.conv2d(x, g.reshape(1, 1, k, 1).expand(c, 1, k, 1), groups=c)


def ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(B, C, H−10, W−10) SSIM map of (B, C, H, W) images in [0, 1] (differentiable)."""
    g = gaussian_window().to(x.device, x.dtype)
    if min(x.shape[-2:]) < g.numel():
        raise ValueError(f"images must be at least {g.numel()}×{g.numel()} px for SSIM, got {tuple(x.shape[-2:])}")
    ux, uy = _filter(x, g), _filter(y, g)
    vx = _filter(x * x, g) - ux * ux
    vy = _filter(y * y, g) - uy * uy
    vxy = _filter(x * y, g) - ux * uy
    return ((2 * ux * uy + C1) * (2 * vxy + C2)) / ((ux * ux + uy * uy + C1) * (vx + vy + C2))


def ssim(a: ImageLike, b: ImageLike) -> float | torch.Tensor:
    """Structural similarity (see the module doc); 1 for identical images."""
    x, y, single = _pair(a, b)
    per_image = ssim_per_image(x, y)
    return float(per_image[0]) if single else per_image


def ssim_per_image(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(B,) structural similarities of (B, C, H, W) images; float64 as ``ssim`` computes it."""
    return ssim_map(x.to(torch.float64), y.to(torch.float64)).mean(dim=(1, 2, 3))


def psnr(a: ImageLike, b: ImageLike) -> float:
    """Peak signal-to-noise ratio in dB for [0, 1] images (mean over a batch)."""
    x, y, _ = _pair(a, b)
    mse = float(((x - y) ** 2).mean())
    return math.inf if mse == 0 else 10 * math.log10(1.0 / mse)
