"""The NVS generator of Chen et al. (2019) and its depth variants, as one module with a registered variant.

Generator: an encoder of L = log2(S) − 1 conv layers (kernel 4, stride 2, padding 1, BatchNorm, LeakyReLU; 7 for
S = 256) and an FC to a latent point set z ∈ R^{n×3}; z is moved by the relative pose (z' = R z + t, t in metres
when ``use_translation``); three decoders (FC + L transposed convs, BN, LeakyReLU) give target depth, pixels and a
mask. The target depth inverse-warps the source (``warp.inverse_warp``); the output is
I = (1 − M)·warped + M·pixels.

Variants differ in the depth used for warping and in a visibility mask V (pixels of the target the source sees):

| variant | warping depth | V |
|---|---|---|
| baseline | predicted target depth | — |
| nd-tgt | ground-truth target depth (predicted where it has none) | — |
| nd-src | source depth splatted into the target (predicted where nothing landed) | — |
| ndnm-tgt | mean of predicted and ground-truth target depth (predicted where no ground truth) | — |
| ndvm-tgt-sparse / -dense | ground-truth target depth | target pixels that the source sees (z-buffer test) |
| ndvm-src-sparse / -dense | splatted source depth | where a source point landed |

With V, warped pixels are used only inside V: I = V·((1 − M)·warped + M·pixels) + (1 − V)·pixels. "dense"
closes V morphologically (3×3) and fills the depth inside it by normalised averaging of its visible neighbours.
"""

from __future__ import annotations

import math
from typing import TypedDict

import torch
import torch.nn as nn
import torch.nn.functional as F

from piv3etl.config import NVS_VARIANTS as VARIANTS  # noqa: F401  (re-exported: the registry)
from piv3etl.config import NVSVariant as Variant  # noqa: F401
from piv3etl.nvs.warp import forward_splat, inverse_warp

MIN_DEPTH_M, MAX_DEPTH_M = 0.5, 20.0


class Synthesis(TypedDict):
    """What ``NVSGenerator.forward`` returns: images (B, 3, S, S) in [0, 1], masks and depths (B, 1, S, S), depth
    in metres."""

    output: torch.Tensor  # the synthesised target view I
    warped: torch.Tensor  # the source inverse-warped by ``warp_depth``
    warp_valid: torch.Tensor  # 1 where the warp sampled inside the source
    pixels: torch.Tensor  # the pixel decoder's image
    mask: torch.Tensor  # M
    depth: torch.Tensor  # the depth decoder's target depth
    warp_depth: torch.Tensor  # the depth the variant warps with
    visible: torch.Tensor | None  # V, for the variants that have one


def variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise ValueError(f"unknown NVS variant {name!r}; variants: {', '.join(VARIANTS)}")
    return VARIANTS[name]


def _layers(size: int) -> int:
    n = int(round(math.log2(size))) - 1
    if 2 ** (n + 1) != size or n < 3:
        raise ValueError(f"image size must be a power of two ≥ 16, got {size}")
    return n


def _channels(n: int, base: int, cap: int = 512) -> list[int]:
    return [min(base * 2**i, cap) for i in range(n)]


class Encoder(nn.Module):
    def __init__(self, size: int, base: int, points: int):
        super().__init__()
        chans, layers, c_in = _channels(_layers(size), base), [], 3
        for c in chans:
            layers += [nn.Conv2d(c_in, c, 4, 2, 1), nn.BatchNorm2d(c), nn.LeakyReLU(0.2, inplace=True)]
            c_in = c
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Linear(c_in * 4, points * 3)
        self.points = points

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) in [0, 1] → (B, n, 3)."""
        return self.fc(self.conv(x * 2 - 1).flatten(1)).reshape(x.shape[0], self.points, 3)


class Decoder(nn.Module):
    def __init__(self, size: int, base: int, points: int, out: int):
        super().__init__()
        chans = _channels(_layers(size), base)[::-1]
        self.start = chans[0]
        self.fc = nn.Linear(points * 3, chans[0] * 4)
        layers: list[nn.Module] = []
        for i, c in enumerate(chans):
            last = i == len(chans) - 1
            c_out = out if last else chans[i + 1]
            layers.append(nn.ConvTranspose2d(c, c_out, 4, 2, 1))
            if not last:
                layers += [nn.BatchNorm2d(c_out), nn.LeakyReLU(0.2, inplace=True)]
        self.deconv = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(self.fc(z.flatten(1)), 0.2).reshape(z.shape[0], self.start, 2, 2)
        return self.deconv(x)


def close_mask(mask: torch.Tensor, k: int = 3) -> torch.Tensor:
    """Morphological closing (dilate, then erode) of a (B, 1, H, W) 0/1 mask."""
    pad = k // 2
    dilated = F.max_pool2d(mask, k, 1, pad)
    return -F.max_pool2d(-dilated, k, 1, pad)


def densify(depth: torch.Tensor, visible: torch.Tensor, k: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed visibility and depth filled inside it from visible neighbours (normalised box averaging)."""
    closed = close_mask(visible, k)
    num = F.avg_pool2d(depth * visible, k, 1, k // 2)
    den = F.avg_pool2d(visible, k, 1, k // 2)
    filled = torch.where(visible > 0, depth, num / den.clamp(min=1e-6))
    return torch.where(closed > 0, filled, torch.zeros_like(depth)), closed


def target_visibility(
    depth_tgt: torch.Tensor,
    depth_src: torch.Tensor,
    T_src_to_tgt: torch.Tensor,
    K: torch.Tensor,
    tolerance: float = 0.05,
) -> torch.Tensor:
    """Target pixels whose ground-truth depth agrees (within ``tolerance``, relative) with the nearest source point
    splatted there: what the source camera sees of the target view."""
    splat, landed, _ = forward_splat(depth_src, T_src_to_tgt, K)
    agree = (depth_tgt - splat).abs() <= tolerance * depth_tgt
    return (landed > 0) & (depth_tgt > 0) & agree


class NVSGenerator(nn.Module):
    """``forward(src, T_src_to_tgt, K, depth_src=None, depth_tgt=None)`` → dict of outputs (see module doc)."""

    def __init__(
        self,
        variant_name: str = "baseline",
        *,
        size: int = 256,
        base_channels: int = 32,
        points: int = 200,
        use_translation: bool = True,
    ):
        super().__init__()
        self.variant = variant(variant_name)
        self.size, self.use_translation = size, use_translation
        self.encoder = Encoder(size, base_channels, points)
        self.depth_decoder = Decoder(size, base_channels, points, 1)
        self.pixel_decoder = Decoder(size, base_channels, points, 3)
        self.mask_decoder = Decoder(size, base_channels, points, 1)

    def _predicted_depth(self, logits: torch.Tensor) -> torch.Tensor:
        """Sigmoid over inverse depth: always within [MIN_DEPTH_M, MAX_DEPTH_M]."""
        inv = torch.sigmoid(logits) * (1 / MIN_DEPTH_M - 1 / MAX_DEPTH_M) + 1 / MAX_DEPTH_M
        return 1 / inv

    def forward(
        self,
        src: torch.Tensor,
        T_src_to_tgt: torch.Tensor,
        K: torch.Tensor,
        depth_src: torch.Tensor | None = None,
        depth_tgt: torch.Tensor | None = None,
    ) -> Synthesis:
        b, _, h, w = src.shape
        if (h, w) != (self.size, self.size):
            raise ValueError(f"images must be {self.size}×{self.size}, got {h}×{w}")
        z = self.encoder(src)
        R, t = T_src_to_tgt[:, :3, :3], T_src_to_tgt[:, :3, 3]
        z = z @ R.transpose(1, 2) + (t[:, None, :] if self.use_translation else 0)
        predicted = self._predicted_depth(self.depth_decoder(z))
        pixels = torch.sigmoid(self.pixel_decoder(z))
        mask = torch.sigmoid(self.mask_decoder(z))
        v = self.variant
        need = {"tgt": depth_tgt, "mean": depth_tgt, "src": depth_src}.get(v.depth, 0)
        if need is None or (v.visibility_from == "tgt" and depth_src is None):
            raise ValueError(
                f"variant {v.name} needs {'depth_src and ' if v.visibility_from else ''}"
                f"{'depth_tgt' if v.depth in ('tgt', 'mean') else 'depth_src'}"
            )
        visible = None
        if v.depth == "pred":
            depth = predicted
        elif v.depth in ("tgt", "mean"):
            gt = depth_tgt
            assert gt is not None  # checked above, with the message users see
            known = gt > 0
            depth = torch.where(known, gt if v.depth == "tgt" else (gt + predicted) / 2, predicted)
            if v.visibility:
                assert depth_src is not None
                visible = target_visibility(gt, depth_src, T_src_to_tgt, K).to(src.dtype)
        else:
            assert depth_src is not None
            splat, landed, _ = forward_splat(depth_src, T_src_to_tgt, K)
            depth = splat
            visible = landed
            if v.visibility == "dense":
                depth, visible = densify(depth, visible)
            depth = torch.where(visible > 0, depth, predicted)
            if not v.visibility:
                visible = None
        if v.visibility == "dense" and v.visibility_from == "tgt":
            assert visible is not None  # the "tgt" branch set it
            _, visible = densify(depth, visible)
        T_tgt_to_src = torch.linalg.inv(T_src_to_tgt)
        warped, valid = inverse_warp(src, depth, T_tgt_to_src, K)
        fused = (1 - mask) * warped + mask * pixels
        if visible is not None:
            fused = visible * fused + (1 - visible) * pixels
        return {
            "output": fused,
            "warped": warped,
            "warp_valid": valid,
            "pixels": pixels,
            "mask": mask,
            "depth": predicted,
            "warp_depth": depth,
            "visible": visible,
        }
