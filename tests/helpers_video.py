"""Tiny synthetic videos with known content and timing, encoded by the bundled ffmpeg."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from piv3etl.sample.video import encode_video


def distinct_frames(n: int, h: int = 64, w: int = 96, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return np.stack([np.roll(base, 3 * i, axis=1) for i in range(n)])


def encode(
    frames: np.ndarray,
    path: Path,
    *,
    fps: str = "30",
    codec: str = "libx264",
    vf: str | None = None,
    extra: list[str] | None = None,
    audio: bool = False,
) -> Path:
    """Lossless encode of ``frames`` (T, H, W, 3); ``audio`` adds a 440 Hz tone."""
    n, h, w, _ = frames.shape
    tone = None
    if audio:
        rate = 16000
        t = np.arange(int(rate * (n / float(Fraction(fps)) + 1))) / rate
        tone = (0.3 * np.sin(2 * np.pi * 440 * t), rate)
    return encode_video(
        frames, path, size=(w, h), fps=fps, codec=codec, lossless=True, vf=vf, audio=tone, extra=extra or ()
    )


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio of two 8-bit images, in dB (inf when equal)."""
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def decoded_frames(path: Path) -> list[np.ndarray]:
    """Every frame of a video file as RGB (PyAV)."""
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
