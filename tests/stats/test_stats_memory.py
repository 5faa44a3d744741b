"""Statistics and verify stream by chunks: their peak memory stays a small fraction of the data they read."""

from __future__ import annotations

import multiprocessing
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime

import numpy as np
import pytest

from piv3etl.config import DetectConfig, StatsConfig
from piv3etl.stats.run import stats_in_process
from piv3etl.stats.summary import read_summary
from piv3etl.store.verify import verify_store
from tests.known_store import KnownImage, KnownVideo, build_store

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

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


def _measure(root: str) -> dict:
    """In a fresh interpreter (spawned): tracemalloc hooks every thread's allocations, and threads that earlier
    tests left running in the pytest process (Prefect's event loops) must not be measured, or race it."""
    from pathlib import Path

    root = Path(root)
    big = np.zeros((3000, 2000, 3), np.uint8)
    big[::2] = 255
    build_store(
        root,
        [KnownImage("000001", "canon", big, datetime(2019, 7, 12, 9))],
        [KnownVideo("set01", "zed", Frames(), datetime(2019, 7, 12, 11), depth=Depth())],
    )
    out = {"data_bytes": big.nbytes + T * H * W * 3 + T * H * W * 2}
    del big
    cfg = StatsConfig(video_every=5, plots=False, detect=DetectConfig(enabled=False))
    tracemalloc.start()
    try:
        stats_in_process(root, cfg)
        out["stats_peak"] = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    tracemalloc.start()  # verify decodes and hashes every array shard by shard, not whole arrays
    try:
        report = verify_store(root)
        out["verify_peak"] = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    out["verify_ok"], out["problems"], out["checksums"] = report.ok, report.problems, report.checked["checksums"]
    return out


def test_peak_memory_is_bounded_by_chunks_not_by_the_store(tmp_path):
    root = tmp_path / "store"
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        got = pool.submit(_measure, str(root)).result(timeout=600)
    data_bytes, peak = got["data_bytes"], got["stats_peak"]
    assert data_bytes > 400 * 2**20
    assert peak < 80 * 2**20 and peak < data_bytes / 5, f"peak {peak / 2**20:.0f} MiB for {data_bytes / 2**20:.0f} MiB"
    density = {r["scene"]: r for r in read_summary(root, "depth_density_scene").to_pylist()}
    assert density["set01"]["maps"] == T
    assert density["set01"]["valid_fraction"] == sum(8 * (k + 1) for k in range(T)) / (T * H)
    red = {
        r["bin"]: r["count"]
        for r in read_summary(root, "colour").to_pylist()
        if (r["camera"], r["media"], r["statistic"]) == ("canon", "image", "red")
    }
    assert red[255] == red[0] == 1500 * 2000
    assert got["verify_ok"] and got["checksums"] == 3, got["problems"]
    # a few shards of 8 frames (22 MiB each) in flight inside zarr, never the 237 MiB frames array at once
    peak = got["verify_peak"]
    assert peak < T * H * W * 3 / 2, f"verify peak {peak / 2**20:.0f} MiB for {data_bytes / 2**20:.0f} MiB"
