"""Start alignment of recordings from rigidly mounted cameras, without timecode.

Convention: a camera's ``offset_s`` maps its own timestamps onto the reference camera's timeline,
``t_reference = t_camera + offset_s`` (the reference has offset 0).

- **Ego-motion** (``motion_signal``): the global image shift between consecutive frames (phase correlation on
  small grey frames), divided by the frame size. The cameras share the rig's motion, so their signals are the same
  curve up to a scale (focal length, framing), which normalised cross-correlation ignores. Much stronger than
  whole-frame brightness when the cameras frame the scene differently. The signals are pre-whitened (their
  change per sample is correlated), so the confidence of unrelated recordings stays low.
- **Audio** (``gcc_phat``): generalised cross-correlation with phase transform; exact when both files have sound.

Both return a sub-sample estimate (parabolic peak interpolation) and a confidence in [0, 1].
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from piv3etl.errors import AlignmentError

SIGNAL_RATE_HZ = 240.0  # common time base: 8 samples per frame at 30 fps
# Below this an offset must be flagged, not trusted: on synthetic rigs with hand-held shake, related recordings
# scored 0.75–0.87 and unrelated ones 0.09–0.30 (tests/derive/test_align.py).
LOW_CONFIDENCE = 0.5


@dataclass(frozen=True)
class MotionSignal:
    """Per-interval global motion of one recording: times (s, interval midpoints) and (dx, dy) per second,
    in frame widths/heights."""

    t_s: np.ndarray  # (N,) float64
    velocity: np.ndarray  # (N, 2) float64


@dataclass(frozen=True)
class Offset:
    offset_s: float
    confidence: float  # peak normalised correlation (motion) or peak sharpness (audio), 0–1
    method: str


class MotionTracker:
    """Global shift between consecutive frames, one frame at a time (so ingest can compute it while it stores).

    ``update`` returns (dx, dy) in frame widths/heights from the previous frame to this one, or None for the
    first frame and for frames whose stamp does not advance.
    """

    def __init__(self, analysis_width: int = 160):
        self.analysis_width = analysis_width
        self._window: np.ndarray | None = None
        self._prev: np.ndarray | None = None
        self._prev_t: float | None = None

    def update(self, t: float, image: np.ndarray) -> tuple[float, float] | None:
        h, w = image.shape[:2]
        size = (self.analysis_width, max(8, round(h * self.analysis_width / w)))
        step = max(1, w // (4 * self.analysis_width))  # cheap pre-decimation; the area filter still averages 4×4
        grey = cv2.cvtColor(cv2.resize(image[::step, ::step], size, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
        grey = grey.astype(np.float32)
        if self._window is None or self._window.shape[::-1] != size:
            self._window = cv2.createHanningWindow(size, cv2.CV_32F)
        shift = None
        if self._prev is not None and self._prev_t is not None and self._prev.shape == grey.shape and t > self._prev_t:
            (dx, dy), _ = cv2.phaseCorrelate(self._prev, grey, self._window)
            shift = (dx / size[0], dy / size[1])
        self._prev, self._prev_t = grey, t
        return shift


def signal_from_shifts(pts_s: Sequence[float], shifts: Sequence[tuple[float, float] | None]) -> MotionSignal:
    """A ``MotionSignal`` from per-frame stamps and shifts (as stored in the ``frames`` table)."""
    times, vel = [], []
    prev_t = None
    for t, shift in zip(pts_s, shifts):
        if shift is not None and prev_t is not None and t > prev_t and None not in shift:
            times.append((t + prev_t) / 2)
            vel.append((shift[0] / (t - prev_t), shift[1] / (t - prev_t)))
        prev_t = t
    if len(times) < 8:
        raise AlignmentError(f"too few frames with motion for motion alignment ({len(times)})")
    return MotionSignal(np.asarray(times), np.asarray(vel))


def motion_signal(frames: Iterable[tuple[float, np.ndarray]], *, analysis_width: int = 160) -> MotionSignal:
    """``frames``: (pts_s, (H, W, 3) uint8) in order. Frames are reduced to ``analysis_width`` wide grey images."""
    tracker = MotionTracker(analysis_width)
    pts, shifts = [], []
    for t, image in frames:
        shifts.append(tracker.update(t, image))
        pts.append(t)
    return signal_from_shifts(pts, shifts)


def _resample(signal: MotionSignal, t0: float, t1: float) -> np.ndarray:
    """Velocity on the common grid, pre-whitened: its change per sample (the rig's shared jitter and turns stand
    out; slow, smooth motion — which unrelated recordings share by chance — is damped)."""
    grid = np.arange(t0, t1, 1.0 / SIGNAL_RATE_HZ)
    v = np.stack([np.interp(grid, signal.t_s, signal.velocity[:, k]) for k in range(2)], axis=1)
    return np.gradient(v, axis=0)


def _parabolic(values: np.ndarray, i: int) -> float:
    if 0 < i < len(values) - 1:
        a, b, c = values[i - 1], values[i], values[i + 1]
        denom = a - 2 * b + c
        if denom < 0:
            return float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5))
    return 0.0


def align_motion(reference: MotionSignal, other: MotionSignal, *, max_offset_s: float = 0.75) -> Offset:
    """Offset of ``other`` onto ``reference`` (see module doc) by normalised cross-correlation of motion."""
    t0 = min(reference.t_s[0], other.t_s[0]) - max_offset_s
    t1 = max(reference.t_s[-1], other.t_s[-1]) + max_offset_s
    ref, oth = _resample(reference, t0, t1), _resample(other, t0, t1)
    # Outside a recording's own span its signal is undefined: mask it, do not extrapolate it.
    grid = np.arange(t0, t1, 1.0 / SIGNAL_RATE_HZ)[: len(ref)]
    ref_ok = (grid >= reference.t_s[0]) & (grid <= reference.t_s[-1])
    oth_ok = (grid >= other.t_s[0]) & (grid <= other.t_s[-1])
    max_lag = int(round(max_offset_s * SIGNAL_RATE_HZ))
    scores = np.full(2 * max_lag + 1, -1.0)
    for j, lag in enumerate(range(-max_lag, max_lag + 1)):
        # other(t) ≈ k · reference(t + offset): compare reference shifted by `lag` samples with other
        if lag >= 0:
            a, b, ok = ref[lag:], oth[: len(oth) - lag], ref_ok[lag:] & oth_ok[: len(oth) - lag]
        else:
            a, b, ok = ref[:lag], oth[-lag:], ref_ok[:lag] & oth_ok[-lag:]
        if ok.sum() < SIGNAL_RATE_HZ:  # at least one second of common motion
            continue
        a, b = a[ok] - a[ok].mean(axis=0), b[ok] - b[ok].mean(axis=0)
        denom = np.sqrt((a * a).sum() * (b * b).sum())
        if denom > 0:
            scores[j] = float((a * b).sum() / denom)
    best = int(np.argmax(scores))
    if scores[best] <= -1.0:
        raise AlignmentError("recordings overlap by less than one second; no offset can be estimated")
    offset = (best - max_lag + _parabolic(scores, best)) / SIGNAL_RATE_HZ
    return Offset(offset_s=float(offset), confidence=float(max(0.0, scores[best])), method="motion")


def gcc_phat(reference: np.ndarray, other: np.ndarray, rate_hz: float, *, max_offset_s: float = 0.75) -> Offset:
    """Offset of ``other`` onto ``reference`` from two mono audio tracks (float arrays at ``rate_hz``)."""
    if reference.ndim != 1 or other.ndim != 1 or min(len(reference), len(other)) < rate_hz * 0.5:
        raise AlignmentError("GCC-PHAT needs two mono tracks of at least 0.5 s")
    n = 1 << int(np.ceil(np.log2(len(reference) + len(other))))
    spec = np.fft.rfft(reference, n) * np.conj(np.fft.rfft(other, n))
    spec /= np.maximum(np.abs(spec), 1e-12)
    corr = np.fft.irfft(spec, n)
    max_lag = int(max_offset_s * rate_hz)
    window = np.concatenate([corr[-max_lag:], corr[: max_lag + 1]])  # lags -max_lag .. +max_lag
    best = int(np.argmax(window))
    lag = best - max_lag + _parabolic(window, best)
    # corr peaks at lag L where reference[t] ≈ other[t - L]: t_reference = t_other + L / rate
    sharpness = float(window[best] / (np.abs(window).sum() + 1e-12) * len(window) ** 0.5)
    return Offset(offset_s=float(lag / rate_hz), confidence=float(min(1.0, sharpness)), method="audio")
