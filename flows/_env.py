"""Prefect settings that must be in the environment before ``import prefect`` (see STACK_NOTES)."""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from piv3etl.allocator import SETTINGS as ALLOCATOR_SETTINGS


def configure_prefect_env() -> None:
    """Offline-safe defaults; a value the user already set always wins."""
    state = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state"))
    os.environ.setdefault("PREFECT_HOME", str(state / "piv3etl" / "prefect"))
    # Without this Prefect tries to reach its vendor's telemetry host and logs errors.
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # The temporary local server takes 5–12 s to start on 2 cores; the default timeout is too tight under load.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    Path(os.environ["PREFECT_HOME"]).mkdir(parents=True, exist_ok=True)


# Environment for Dask worker processes: one core per worker, so that N workers use N cores (LibRaw's OpenMP
# and Blosc would otherwise each start a thread per core in every worker and oversubscribe the machine).
# It must be in place before the worker process starts (glibc reads MALLOC_* at start-up), so it goes through
# Dask's ``distributed.nanny.pre-spawn-environ``, not the Nanny's ``env`` (applied after start).
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "BLOSC_NTHREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    # zarr compresses chunks on its own thread pool, by default cores + 4 threads in every process: two workers on
    # two cores ran ~12 encoder threads against each other. bench/raw_ingest.py, 2026-12-20, two runs each: the sum
    # of the 2-worker task times was 40–52 % above one worker's with zarr's pool, 23–36 % with one pool thread per
    # worker (the single worker keeping both cores); the pool only helps a worker that has a spare core, so
    # ``local_cluster`` gives each worker its share of the host's cores (both cores to a single worker).
    "ZARR_THREADING__MAX_WORKERS": "1",
    # OpenCV (the quality scores) runs its own pthreads pool of one thread per core, whatever OMP_NUM_THREADS says:
    # the same share as zarr's pool.
    "OPENCV_FOR_THREADS_NUM": "1",
    # A worker allocates and frees the same few large buffers for every unit: with glibc's defaults (and Dask's own
    # MALLOC_TRIM_THRESHOLD_=65536, +33 % time per raw) it faulted them in afresh for each (piv3etl.allocator says
    # why). Measured here: the bare rawpy loop on a thread 1.35 -> 1.23 s of CPU per raw; a 1-worker ingest of the
    # 8 bench DNGs 17.5 and 19.5 -> 16.3 and 18.3 s of worker CPU (two alternating pairs). A worker's RSS stays near
    # its peak (600–700 MiB for raws) between units.
    **ALLOCATOR_SETTINGS,
}


# Dask settings for the scheduler, the nannies and the workers of a run, by Dask key. A local cluster's scheduler
# and nannies live in the flow's process, and a nanny hands its config to the worker it starts.
# - Dask's statistical profiler samples every thread's stack every 10 ms in each worker, for the dashboard's Profile
#   page: 2.7 % of a core in a worker busy in C code next to 8 idle threads, as ours are (0.40 s of CPU over 15 s,
#   in two runs each way on this machine). A batch pipeline has no use for it by default.
# - Every scheduler, nanny and worker checks its event loop's health every 20 ms, and each nanny and worker checks
#   its worker's memory every 100 ms. Every 500 ms instead (Dask's own test suite runs its health check so), a
#   blocked loop is still reported after 3 s (``distributed.admin.tick.limit``), and a worker far past its memory
#   limit is still stopped, 0.4 s later.
# ``bench/orchestration_overhead.py`` (2026-12-21, three runs each way): an idle local cluster with Dask's defaults
# took 3.9–5.0 % of a core in the flow's process and 3.5–4.2 % in its worker (2 workers: 3.8–6.9 %, 3.3–4.6 % each);
# with these settings 1.0–1.3 % and 0.5 % (1.5–2.1 %, 0.5–0.7 % each).
DASK_SETTINGS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.worker.memory.monitor-interval": "500ms",
}

# Thread pools sized by a worker's share of its host's cores (the variables above that say one thread).
_SHARED_POOLS = ("ZARR_THREADING__MAX_WORKERS", "OPENCV_FOR_THREADS_NUM")
# What the user set, seen before any nanny of this process wrote its environment into ours.
_SET_BY_THE_USER = frozenset(k for k in WORKER_ENV if k in os.environ)


@functools.cache
def _dask_settings_set_by_the_user() -> frozenset[str]:
    """Keys of ``DASK_SETTINGS`` the user set: in the environment or a Dask config file (even to Dask's default), or
    in this process (a value other than Dask's default). Read once, before this module's first change to Dask's
    config."""
    import dask
    import distributed  # noqa: F401  (registers distributed's defaults)

    from_files_and_env = dask.config.collect()

    def default(key: str):
        value = None
        for defaults in dask.config.defaults:
            value = dask.config.get(key, value, config=defaults)
        return value

    return frozenset(
        key
        for key in DASK_SETTINGS
        if dask.config.get(key, None, config=from_files_and_env) is not None
        or dask.config.get(key, None) != default(key)
    )


def _nested(flat: dict[str, object]) -> dict:
    out: dict = {}
    for key, value in flat.items():
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def dask_worker_config(workers_on_this_host: int | None = None) -> dict:
    """Dask config for a run's cluster: Dask's own pre-spawn defaults overlaid with ``WORKER_ENV`` for the nannies,
    and ``DASK_SETTINGS`` (those the user did not set) for the scheduler, the nannies and their workers.

    For a local cluster ``use_local_worker_env`` applies it with the cluster's number of workers, and each worker's
    zarr pool gets that share of this host's cores; for workers you start yourself, write it to a YAML file in a
    folder and start them with ``DASK_CONFIG=<folder> dask worker ...`` (see docs/operations.md): one pool thread
    per worker, for one worker per core.
    """
    env = _pre_spawn_environ()
    if workers_on_this_host:
        share = str(max(1, len(os.sched_getaffinity(0)) // workers_on_this_host))
        env |= {pool: share for pool in _SHARED_POOLS if pool not in _SET_BY_THE_USER}
    ours = {k: v for k, v in DASK_SETTINGS.items() if k not in _dask_settings_set_by_the_user()}
    config = _nested(ours)
    config.setdefault("distributed", {}).setdefault("nanny", {})["pre-spawn-environ"] = env
    return config


def _pre_spawn_environ() -> dict[str, str]:
    """Dask's own pre-spawn variables overlaid with ``WORKER_ENV``: what a nanny sets before it spawns a worker."""
    import dask

    current = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    return {**current, **WORKER_ENV}


@contextlib.contextmanager
def local_worker_env(workers: int) -> Iterator[None]:
    """``use_local_worker_env(workers)`` for the block; after it, this process's environment holds its own values
    of those variables again. A nanny writes the workers' variables into the environment of the process that
    starts it, at every spawn: without this, every process this one started later (a Prefect server, ffmpeg, a
    user's own) would get one OpenMP thread and the workers' allocator."""
    with environment_restored(_pre_spawn_environ()):
        use_local_worker_env(workers)
        yield


@contextlib.contextmanager
def environment_restored(names: Iterable[str]) -> Iterator[None]:
    """On leaving the block, each of ``names`` in this process's environment is as it was on entering it: set back
    to its value, or removed if it was not set."""
    before = {name: os.environ.get(name) for name in names}
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def use_local_worker_env(workers: int) -> None:
    """Make the nannies this process starts next spawn ``workers`` workers with ``dask_worker_config(workers)``."""
    import dask

    config = dask_worker_config(workers)
    dask.config.update(dask.config.config, config, priority="new")
    # A nanny prefers the process environment to its config, and writes its environment into this process's at
    # every spawn: the share an earlier cluster of this process left there would otherwise win.
    for pool in _SHARED_POOLS:
        if pool not in _SET_BY_THE_USER:
            os.environ[pool] = config["distributed"]["nanny"]["pre-spawn-environ"][pool]
