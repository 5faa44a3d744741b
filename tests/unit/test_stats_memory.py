"""Statistics and verify stream by chunks: their peak memory stays a small fraction of the data they read."""

from __future__ import annotations

import tracemalloc
from datetime import datetime

import numpy as np

from piv3etl.config import DetectConfig, StatsConfig
from piv3etl.stats.run import stats_in_process
from piv3etl.stats.summary import read_summary
from piv3etl.store.verify import verify_store
from tests.known_store import KnownImage, KnownVideo, build_store

T, H, W = 90, 720, 1280


class Frames:
    """(T, H, W, 3) frames made on demand, so the fixture itself never holds the recording."""

    shape = (T, H, W, 3)

    def __getitem__(self, k: int) -> np.ndarray:
        frame = np.empty((H, W, 3), np.uint8)
        frame[..., 0] = (np.arange(W) + k) % 256
        frame[..., 1] = k
        frame[..., 2] = (np.arange(H) % 256)[:, None]
        return frame


class Depth:
    shape = (T, H, W)

    def __getitem__(self, k: int) -> np.ndarray:
        depth = np.zeros((H, W), np.uint16)
        depth[: 8 * (k + 1)] = 1500  # frame k: 8·(k+1) valid rows
        return depth


def test_peak_memory_is_bounded_by_chunks_not_by_the_store(tmp_path):
    root = tmp_path / "store"
    big = np.zeros((3000, 2000, 3), np.uint8)
    big[::2] = 255
    build_store(root, [KnownImage("000001", "canon", big, datetime(2019, 7, 12, 9))],
                [KnownVideo("set01", "zed", Frames(), datetime(2019, 7, 12, 11), depth=Depth())])
    data_bytes = big.nbytes + T * H * W * 3 + T * H * W * 2
    del big
    cfg = StatsConfig(video_every=5, plots=False, detect=DetectConfig(enabled=False))
    tracemalloc.start()
    try:
        stats_in_process(root, cfg)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert data_bytes > 400 * 2**20
    assert peak < 80 * 2**20 and peak < data_bytes / 5, f"peak {peak / 2**20:.0f} MiB for {data_bytes / 2**20:.0f} MiB"
    density = {r["scene"]: r for r in read_summary(root, "depth_density_scene").to_pylist()}
    assert density["set01"]["maps"] == T
    assert density["set01"]["valid_fraction"] == sum(8 * (k + 1) for k in range(T)) / (T * H)
    red = {r["bin"]: r["count"] for r in read_summary(root, "colour").to_pylist()
           if (r["camera"], r["media"], r["statistic"]) == ("canon", "image", "red")}
    assert red[255] == red[0] == 1500 * 2000

    tracemalloc.start()  # verify decodes and hashes every array shard by shard, not whole arrays
    try:
        report = verify_store(root)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert report.ok and report.checked["checksums"] == 3, report.problems
    # a few shards of 8 frames (22 MiB each) in flight inside zarr, never the 237 MiB frames array at once
    assert peak < T * H * W * 3 / 2, f"verify peak {peak / 2**20:.0f} MiB for {data_bytes / 2**20:.0f} MiB"
