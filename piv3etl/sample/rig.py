"""A synthetic camera rig: one textured scene, one smooth hand-held trajectory (pans plus a few pixels of
~10 Hz shake), and per-camera views with their own framing, resolution, frame rate and start time."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from piv3etl.sample.render import encode_srgb, render_scene

SCENE_SIZE = (700, 1000)  # scene texture, pixels (H, W)
BASE_CROP = 480  # width of the reference camera's field of view in scene pixels


@dataclass(frozen=True)
class Rig:
    scene: np.ndarray  # (H, W, 3) uint8
    amps: np.ndarray
    freqs: np.ndarray
    phases: np.ndarray
    jitter: np.ndarray  # (N, 2) pixels at JITTER_RATE
    jitter_rate: float = 200.0

    @classmethod
    def make(cls, seed: int = 0, duration_s: float = 60.0) -> Rig:
        rng = np.random.default_rng(seed)
        scene = encode_srgb(render_scene(rng, *SCENE_SIZE))
        noise = rng.normal(0, 1, size=(int(duration_s * 200) + 400, 2))
        kernel = np.hanning(21) / np.hanning(21).sum()
        jitter = np.stack([np.convolve(noise[:, k], kernel, mode="same") for k in range(2)], axis=1)
        return cls(
            scene=scene,
            amps=rng.uniform(20, 60, size=(2, 4)),
            freqs=rng.uniform(0.3, 1.6, size=(2, 4)),
            phases=rng.uniform(0, 2 * np.pi, size=(2, 4)),
            jitter=jitter * (3.0 / jitter.std()),
        )

    def centre(self, t: float) -> tuple[float, float]:
        """Where the rig points at scene time ``t`` (s), in scene pixels."""
        x = 500 + float(np.sum(self.amps[0] * np.sin(2 * np.pi * self.freqs[0] * t + self.phases[0])))
        y = 350 + float(np.sum(self.amps[1] * np.sin(2 * np.pi * self.freqs[1] * t + self.phases[1])))
        i = min(len(self.jitter) - 2, max(0.0, t * self.jitter_rate + 200))
        frac = i - int(i)
        jx, jy = self.jitter[int(i)] * (1 - frac) + self.jitter[int(i) + 1] * frac
        return x + jx, y + jy

    def view(
        self, t: float, size: tuple[int, int], zoom: float = 1.0, shift: tuple[float, float] = (0.0, 0.0)
    ) -> np.ndarray:
        """(H, W, 3) uint8 image of a camera of ``size`` = (W, H) mounted ``shift`` scene pixels off the rig axis."""
        cx, cy = self.centre(t)
        crop = (int(BASE_CROP / zoom), int(BASE_CROP / zoom * size[1] / size[0]))
        patch = cv2.getRectSubPix(self.scene, crop, (cx + shift[0], cy + shift[1]))
        return cv2.resize(patch, size, interpolation=cv2.INTER_AREA)

    def record(
        self,
        *,
        start_s: float,
        fps: float,
        seconds: float,
        size: tuple[int, int] = (160, 90),
        zoom: float = 1.0,
        shift: tuple[float, float] = (0.0, 0.0),
    ) -> list[tuple[float, np.ndarray]]:
        """One camera's recording that starts at scene time ``start_s``: (own pts from 0, image) per frame."""
        return [(j / fps, self.view(start_s + j / fps, size, zoom, shift)) for j in range(int(seconds * fps))]


def rig_audio(seed: int, rate: int, duration_s: float) -> np.ndarray:
    """The sound field around the rig: noise with claps, shared by every camera's microphone."""
    rng = np.random.default_rng(seed + 7)
    sound = 0.05 * rng.normal(size=int(rate * duration_s))
    for at in rng.uniform(0, duration_s, size=int(duration_s)):
        i = int(at * rate)
        burst = rng.normal(size=min(800, len(sound) - i)) * np.exp(-np.arange(min(800, len(sound) - i)) / 150)
        sound[i : i + len(burst)] += 0.6 * burst
    return np.clip(sound, -1, 1).astype(np.float32)
