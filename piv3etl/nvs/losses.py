"""Losses of the NVS training: L1 on the final, warped and pixel outputs, LSGAN with a PatchGAN discriminator, and a
VGG16 perceptual loss whose weights come from a local file only (never downloaded).

VGG16 weights: a ``torch.save``d state dict in torchvision's layout (``features.0.weight`` …, or the same keys
without ``features.``); only the convolutional part is used (relu1_2, relu2_2, relu3_3, relu4_3).
"""

from __future__ import annotations

import functools
import logging
import operator
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

if TYPE_CHECKING:
    from piv3etl.nvs.models import Synthesis

log = logging.getLogger(__name__)

# torchvision's VGG16 "features" indices: conv layers and where the four relu taps sit.
VGG16_CONFIG = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512)
VGG_TAPS = (3, 8, 15, 22)  # relu1_2, relu2_2, relu3_3, relu4_3
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PatchDiscriminator(nn.Module):
    """PatchGAN (pix2pix): conv 4×4 stride 2 ×3, stride 1 ×2; one real/fake score per ~70×70 patch."""

    def __init__(self, base: int = 64, in_channels: int = 3):
        super().__init__()
        c = [base, base * 2, base * 4, base * 8]
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, c[0], 4, 2, 1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[0], c[1], 4, 2, 1),
            nn.BatchNorm2d(c[1]),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[1], c[2], 4, 2, 1),
            nn.BatchNorm2d(c[2]),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[2], c[3], 4, 1, 1),
            nn.BatchNorm2d(c[3]),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[3], 1, 4, 1, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x * 2 - 1)


def lsgan_d_loss(real_scores: torch.Tensor, fake_scores: torch.Tensor) -> torch.Tensor:
    return 0.5 * (((real_scores - 1) ** 2).mean() + (fake_scores**2).mean())


def lsgan_g_loss(fake_scores: torch.Tensor) -> torch.Tensor:
    return 0.5 * ((fake_scores - 1) ** 2).mean()


class VGG16Features(nn.Module):
    """VGG16's convolutional layers up to relu4_3, frozen; ``forward`` returns the four relu activations."""

    mean: torch.Tensor  # buffers, declared for the type checker
    std: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for item in VGG16_CONFIG:
            if isinstance(item, str):  # "M"
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c_in, item, 3, padding=1), nn.ReLU(inplace=False)]
                c_in = item
        self.features = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1))
        self.requires_grad_(False)

    @classmethod
    def from_file(cls, path: str | Path) -> VGG16Features:
        state = torch.load(path, map_location="cpu", weights_only=True)  # tensors only: no pickled code
        state = {k.removeprefix("features."): v for k, v in state.items() if not k.startswith("classifier.")}
        model = cls()
        missing, unexpected = model.features.load_state_dict(state, strict=False)
        if missing:
            raise ValueError(f"{path}: not a VGG16 state dict (missing {missing[:4]}…)")
        return model.eval()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - self.mean) / self.std
        taps = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in VGG_TAPS:
                taps.append(x)
                if i == VGG_TAPS[-1]:
                    break
        return taps


def load_vgg(path: str | None) -> VGG16Features | None:
    """The perceptual network, or None (with a warning: λ_VGG becomes 0) when no weights file is given/found."""
    if path is None or not Path(path).is_file():
        warnings.warn(
            f"no VGG16 weights ({'not set' if path is None else path + ' not found'}): the perceptual "
            "loss is off (λ_VGG = 0). Set nvs.vgg_weights to a local torchvision-layout VGG16 state dict.",
            stacklevel=2,
        )
        return None
    return VGG16Features.from_file(path)


def perceptual_loss(vgg: VGG16Features, output: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    terms = [F.l1_loss(a, b) for a, b in zip(vgg(output), vgg(target))]
    return functools.reduce(operator.add, terms)  # t1 + t2 + …: the order builtin sum() added them in


def generator_losses(
    out: Synthesis,
    target: torch.Tensor,
    fake_scores: torch.Tensor | None,
    *,
    l1_weight: float,
    gan_weight: float,
    vgg_weight: float,
    vgg: VGG16Features | None,
) -> dict[str, torch.Tensor]:
    """The weighted terms and their sum (``total``). The warped term counts only pixels the warp reached."""
    valid = out["warp_valid"]
    terms = {
        "l1_final": F.l1_loss(out["output"], target),
        "l1_warped": (valid * (out["warped"] - target).abs()).sum() / (valid.sum() * 3).clamp(min=1),
        "l1_pixels": F.l1_loss(out["pixels"], target),
    }
    total = l1_weight * (terms["l1_final"] + terms["l1_warped"] + terms["l1_pixels"])
    if fake_scores is not None and gan_weight:
        terms["gan"] = lsgan_g_loss(fake_scores)
        total = total + gan_weight * terms["gan"]
    if vgg is not None and vgg_weight:
        terms["vgg"] = perceptual_loss(vgg, out["output"], target)
        total = total + vgg_weight * terms["vgg"]
    terms["total"] = total
    return terms
