"""Statistics throughput and memory on a store of 30 MP photos and a 1080p recording with depth, in one run:

    python bench/stats.py [--photos 4] [--frames 150] [--repeat 3]

- ours: ``stats_in_process`` (measure units only: no detector, no plots) — chunk-streamed reads, colour and HSV
  histograms, depth validity and histograms, staged rows, commit, summary tables;
- bare: the same numbers with plain zarr + numpy + OpenCV on whole arrays (``arr[...]``, ``np.bincount``,
  float HSV), as a user would write it in a notebook.

Prints both times (best of ``--repeat``, interleaved), the ratio, and the peak of traced allocations of each.
The detector is timed apart (per image), since a bare loop would run the same network.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
import tracemalloc
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piv3etl.config import DetectConfig, StatsConfig  # noqa: E402
from piv3etl.detect import load_detector, packaged_model  # noqa: E402
from piv3etl.stats.run import stats_in_process  # noqa: E402
from piv3etl.store.manifest import Manifests  # noqa: E402
from piv3etl.store.zarr_store import ArrayStore  # noqa: E402
from tests.known_store import KnownImage, KnownVideo, build_store  # noqa: E402


class Frames:
    def __init__(self, t: int, h: int = 1080, w: int = 1920):
        self.shape, self._rng = (t, h, w, 3), np.random.default_rng(1)
        self._base = cv2.GaussianBlur(self._rng.integers(0, 256, (h, w + t, 3)).astype(np.uint8), (9, 9), 0)

    def __getitem__(self, k: int) -> np.ndarray:
        return np.ascontiguousarray(self._base[:, k : k + self.shape[2]])


class Depth:
    def __init__(self, t: int, h: int = 1080, w: int = 1920):
        self.shape = (t, h, w)
        ramp = np.linspace(400, 21000, w).astype(np.uint16)
        self._base = np.broadcast_to(ramp, (h, w)).copy()
        self._base[::7] = 0

    def __getitem__(self, k: int) -> np.ndarray:
        return np.roll(self._base, k, axis=1)


def bare(root: Path, cfg: StatsConfig) -> None:
    """The same figures on whole arrays with the bare libraries."""
    store = ArrayStore(root)
    m = Manifests(root / "manifests")
    for table in ("images", "videos"):
        for r in m.read(table).to_pylist():
            arr = store.open_array(r["array"])
            data = arr[...] if table == "images" else arr[:: cfg.video_every]
            flat = np.asarray(data).reshape(-1, 3)
            for c in range(3):
                np.bincount(flat[:, c], minlength=256)
            hsv = cv2.cvtColor(flat.reshape(1, -1, 3).astype(np.float32) / 255, cv2.COLOR_RGB2HSV).reshape(-1, 3)
            np.histogram(hsv[:, 0], bins=cfg.hue_bins, range=(0, 360))
            np.histogram(hsv[:, 1], bins=cfg.saturation_bins, range=(0, 1))
            np.histogram(hsv[:, 2], bins=cfg.value_bins, range=(0, 1))
    for r in m.read("depth").to_pylist():
        d = np.asarray(store.open_array(r["array"])[...])
        (d > 0).sum(axis=(-2, -1))
        valid = d[(d >= cfg.depth_min_mm) & (d < cfg.depth_max_mm)]
        np.bincount((valid.astype(np.int64) - cfg.depth_min_mm) // cfg.depth_bin_mm)


def timed(fn) -> tuple[float, float]:
    tracemalloc.start()
    t0 = time.perf_counter()
    fn()
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return seconds, peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photos", type=int, default=4)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure")
    args = ap.parse_args()
    if args.small:
        args.photos, args.frames, args.repeat = 1, 10, 1
    work = Path(tempfile.mkdtemp(prefix="piv3etl-bench-stats-"))
    try:
        rng = np.random.default_rng(0)
        photo = cv2.GaussianBlur(rng.integers(0, 256, (4480, 6720, 3)).astype(np.uint8), (5, 5), 0)
        images = [
            KnownImage(f"{i:06d}", "canon", np.roll(photo, i * 7, axis=1), datetime(2019, 7, 12, 10 + i))
            for i in range(args.photos)
        ]
        source = work / "source"
        build_store(
            source,
            images,
            [KnownVideo("set01", "zed", Frames(args.frames), datetime(2019, 7, 12, 14), depth=Depth(args.frames))],
        )
        del photo, images
        data = sum(r["nbytes"] for r in Manifests(source / "manifests").read("arrays").to_pylist())
        cfg = StatsConfig(plots=False, detect=DetectConfig(enabled=False))
        ours_t, bare_t, ours_peak, bare_peak = [], [], 0.0, 0.0
        for k in range(args.repeat):
            run = work / f"run{k}"
            shutil.copytree(source, run)
            s, p = timed(lambda run=run: stats_in_process(run, cfg))
            ours_t.append(s)
            ours_peak = max(ours_peak, p)
            s, p = timed(lambda: bare(source, cfg))
            bare_t.append(s)
            bare_peak = max(bare_peak, p)
            shutil.rmtree(run)
        print(
            f"data read: {data / 2**20:.0f} MiB ({args.photos} × 6720×4480 photos, {args.frames} 1080p frames "
            f"+ depth, colour on every {cfg.video_every}th frame)"
        )
        print(f"ours: {min(ours_t):.2f} s, peak traced {ours_peak / 2**20:.0f} MiB")
        print(f"bare: {min(bare_t):.2f} s, peak traced {bare_peak / 2**20:.0f} MiB")
        print(f"speed ours/bare: {min(bare_t) / min(ours_t):.2f}×; memory ours/bare: {ours_peak / bare_peak:.3f}×")
        if packaged_model() is not None:
            detector = load_detector(DetectConfig())
            frame = Frames(1)[0]
            detector.detect(frame)
            t0 = time.perf_counter()
            for _ in range(5):
                detector.detect(frame)
            print(
                f"detector (SSD MobileNet v2, OpenCV DNN): {(time.perf_counter() - t0) / 5 * 1000:.0f} ms per "
                "1080p frame"
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
