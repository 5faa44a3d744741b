"""The local cluster's worker processes start with the environment that keeps each worker on its share of the
cores: one OpenMP/Blosc thread, and zarr and OpenCV pools of this host's cores divided among the workers; and with
Dask's settings for a batch run (no statistical profiler, slower health and memory checks) unless the user set them;
and with an allocator that keeps a unit's large buffers for the next unit."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.page_faults import (
    FRESH_FAULTS,
    IN_A_THREAD,
    REUSED_FAULTS,
    faults_of_a_second_large_buffer,
    glibc_defaults_env,
)

pytestmark = pytest.mark.slow  # starts real Dask clusters
REPO = Path(__file__).resolve().parents[2]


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


def test_a_worker_reuses_the_memory_of_its_last_unit():
    """On a worker's task thread (where units run), a second large buffer reuses the pages of the first. With
    glibc's defaults, or Dask's, every such buffer is mmapped afresh and each of its pages is faulted in, zeroed
    and mapped again: why a bare LibRaw loop costs ~10 % more CPU here than it needs."""
    from distributed import Client

    from flows.executor import local_cluster

    with local_cluster(1) as address, Client(address, set_as_default=False) as client:
        first, second = client.submit(faults_of_a_second_large_buffer, pure=False).result()
    assert first >= FRESH_FAULTS, first  # the measurement sees a fresh buffer's faults
    assert second <= REUSED_FAULTS, (first, second)


def test_without_our_allocator_settings_a_second_large_buffer_faults_again():
    """The same measurement in a plain thread of a process with glibc's defaults: the control for the test above."""
    code = IN_A_THREAD.format(setup="pass")
    env = glibc_defaults_env()
    res = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    first, second = map(int, res.stdout.split())
    assert first >= FRESH_FAULTS and second >= FRESH_FAULTS, (first, second)


def test_the_workers_variables_do_not_stay_in_this_process(monkeypatch):
    """A nanny writes the workers' variables into the environment of the process that starts it; once the cluster
    is closed, this process has its own back: one it had, and none it had not."""
    from flows.executor import local_cluster

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    with local_cluster(1):
        assert os.environ.get("MALLOC_ARENA_MAX") == "1"  # the nanny's, while the cluster runs
    assert os.environ.get("OMP_NUM_THREADS") == "3"
    assert "MALLOC_ARENA_MAX" not in os.environ


def _flow_modules_in_the_worker() -> list[str]:
    return [m for m in ("flows.executor", "flows.ingest", "piv3etl.ingest.run", "rawpy") if m in sys.modules]


def test_workers_import_what_the_flows_units_need_before_they_join():
    """A run's workers import the executor and the flow's module (and so its job's) as they start, while the rest
    of the run starts, instead of on their first unit; a worker started without them has none of them yet."""
    from distributed import Client

    from flows.executor import local_cluster, modules_a_worker_needs
    from flows.ingest import ingest_flow

    needed = modules_a_worker_needs(ingest_flow)
    assert needed == ("flows.executor", "flows.ingest")
    with local_cluster(1, preload=needed) as address, Client(address, set_as_default=False) as client:
        (preloaded,) = client.run(_flow_modules_in_the_worker).values()
    with local_cluster(1) as address, Client(address, set_as_default=False) as client:
        (bare,) = client.run(_flow_modules_in_the_worker).values()
    assert preloaded == ["flows.executor", "flows.ingest", "piv3etl.ingest.run", "rawpy"]
    assert bare == []


def test_a_flow_defined_in_a_script_preloads_only_the_executor():
    from flows.executor import modules_a_worker_needs

    def script_flow() -> None: ...

    script_flow.__module__ = "__main__"
    assert modules_a_worker_needs(script_flow) == ("flows.executor",)
