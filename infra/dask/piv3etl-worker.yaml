# Dask config for piv3etl's scheduler and worker nannies (DASK_CONFIG=infra/dask dask scheduler / dask worker ...).
# Written from flows/_env.py WORKER_ENV and DASK_SETTINGS; tests/core/test_infra.py keeps it in sync.
distributed:
  admin:
    tick:
      interval: 500ms
  nanny:
    pre-spawn-environ:
      BLOSC_NTHREADS: '1'
      MALLOC_ARENA_MAX: '1'
      MALLOC_MMAP_MAX_: '0'
      MALLOC_TRIM_THRESHOLD_: '1073741824'
      MKL_NUM_THREADS: '1'
      OMP_NUM_THREADS: '1'
      OPENCV_FOR_THREADS_NUM: '1'
      OPENBLAS_NUM_THREADS: '1'
      ZARR_THREADING__MAX_WORKERS: '1'
  worker:
    memory:
      monitor-interval: 500ms
    profile:
      enabled: false
