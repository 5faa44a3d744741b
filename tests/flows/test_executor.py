"""The local cluster's worker processes start with the environment that keeps each worker on its share of the
cores: one OpenMP/Blosc thread, and zarr and OpenCV pools of this host's cores divided among the workers; and with
Dask's settings for a batch run (no statistical profiler, slower health and memory checks) unless the user set them."""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # starts real Dask clusters


def _threads_seen_by_the_worker() -> dict:
    import cv2
    import dask
    import zarr

    return {
        "omp": os.environ.get("OMP_NUM_THREADS"),
        "blosc": os.environ.get("BLOSC_NTHREADS"),
        "zarr_pool": zarr.config.get("threading.max_workers"),
        "opencv_pool": cv2.getNumThreads(),
        "profiler": dask.config.get("distributed.worker.profile.enabled"),
        "tick": dask.config.get("distributed.admin.tick.interval"),
        "memory_check": dask.config.get("distributed.worker.memory.monitor-interval"),
    }


@pytest.mark.parametrize("workers", [1, 2])
def test_each_worker_gets_its_share_of_the_cores(workers):
    from distributed import Client

    from flows.executor import local_cluster

    cores = len(os.sched_getaffinity(0))
    with local_cluster(workers) as address, Client(address, set_as_default=False) as client:
        seen = client.run(_threads_seen_by_the_worker)
    assert len(seen) == workers
    share = max(1, cores // workers)
    # (parametrised in this order, the 2-worker cluster also shows that the 1-worker one's share does not linger)
    expected = {"omp": "1", "blosc": "1", "zarr_pool": share, "opencv_pool": int(share)}
    expected |= {"profiler": False, "tick": "500ms", "memory_check": "500ms"}
    assert all(s == expected for s in seen.values()), seen


def test_dask_settings_the_user_made_win(tmp_path):
    """One setting in the environment, one in a Dask config file (even to Dask's default): both stay; the third is
    ours."""
    (tmp_path / "mine.yaml").write_text("distributed:\n  worker:\n    profile:\n      enabled: true\n")
    code = """
import json, dask
from flows._env import use_local_worker_env
use_local_worker_env(2)
print(json.dumps([dask.config.get(k) for k in (
    "distributed.admin.tick.interval", "distributed.worker.profile.enabled",
    "distributed.worker.memory.monitor-interval")]))
"""
    env = {**os.environ, "DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL": "50ms", "DASK_CONFIG": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.splitlines()[-1]) == ["50ms", True, "500ms"]
