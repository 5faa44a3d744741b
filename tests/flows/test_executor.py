"""The local cluster's worker processes start with the environment that keeps each worker on its share of the
cores: one OpenMP/Blosc thread, and a zarr pool of this host's cores divided among the workers; and without Dask's
statistical profiler."""

import os

import pytest

pytestmark = pytest.mark.slow  # starts real Dask clusters


def _threads_seen_by_the_worker() -> dict:
    import dask
    import zarr

    return {
        "omp": os.environ.get("OMP_NUM_THREADS"),
        "blosc": os.environ.get("BLOSC_NTHREADS"),
        "zarr_pool": zarr.config.get("threading.max_workers"),
        "profiler": dask.config.get("distributed.worker.profile.enabled"),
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
    assert all(s == {"omp": "1", "blosc": "1", "zarr_pool": share, "profiler": False} for s in seen.values()), seen
