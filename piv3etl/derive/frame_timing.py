"""Per-frame timing faults that recorders produce: dropped frames, duplicated frames, mis-stamped frames.

``timing_flags`` looks only at the container timestamps and the decoded-content checksums, so it can run on the
stream as it is decoded.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

FLAG_GAP = "gap_before"  # the interval to the previous frame exceeds GAP_FACTOR × the nominal one: frames lost
FLAG_DUPLICATE = "duplicate"  # decoded content identical to the previous frame
FLAG_NON_MONOTONIC = "non_monotonic"  # timestamp not after the previous frame's
GAP_FACTOR = 1.5


def nominal_interval(pts_s: Sequence[float], fps: float | None = None) -> float | None:
    """Median positive frame interval (robust to the faults themselves), else 1/fps."""
    d = np.diff(np.asarray(pts_s, dtype=np.float64))
    d = d[d > 0]
    if d.size:
        return float(np.median(d))
    return 1.0 / fps if fps else None


def _intervals(pts_s: Sequence[float], step: float | None) -> tuple[list[float], list[bool]]:
    """Interval of each frame to the previous frame's estimated time, and whether its own stamp is out of order.

    A mis-stamped frame (not after its predecessor) is assumed to sit one nominal step after it, so the frame
    that follows is not reported as a gap when nothing was lost.
    """
    deltas, bad = [0.0], [False]
    ref = pts_s[0] if len(pts_s) else 0.0
    for i in range(1, len(pts_s)):
        deltas.append(pts_s[i] - ref)
        bad.append(pts_s[i] <= pts_s[i - 1])
        ref = ref + (step or 0.0) if bad[-1] else pts_s[i]
    return deltas, bad


def timing_flags(pts_s: Sequence[float], checksums: Sequence[str], fps: float | None = None) -> list[list[str]]:
    """Flags per frame (lists in frame order); see the module constants for their meaning."""
    if len(pts_s) != len(checksums):
        raise ValueError(f"{len(pts_s)} timestamps for {len(checksums)} checksums")
    step = nominal_interval(pts_s, fps)
    deltas, bad = _intervals(pts_s, step)
    flags: list[list[str]] = [[] for _ in pts_s]
    for i in range(1, len(pts_s)):
        if bad[i]:
            flags[i].append(FLAG_NON_MONOTONIC)
        elif step and deltas[i] > GAP_FACTOR * step:
            flags[i].append(FLAG_GAP)
        if checksums[i] == checksums[i - 1]:
            flags[i].append(FLAG_DUPLICATE)
    return flags


def dropped_before(pts_s: Sequence[float], fps: float | None = None) -> list[int]:
    """Estimated number of frames missing before each frame (0 where there is no gap)."""
    step = nominal_interval(pts_s, fps)
    deltas, bad = _intervals(pts_s, step)
    return [max(0, round(d / step) - 1) if step and not b and d > GAP_FACTOR * step else 0 for d, b in zip(deltas, bad)]
