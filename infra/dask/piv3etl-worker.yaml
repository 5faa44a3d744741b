# Dask config for piv3etl worker nannies (DASK_CONFIG=infra/dask dask worker ...). Generated from
# flows/_env.py WORKER_ENV and WORKER_DASK_CONFIG; tests/core/test_infra.py keeps it in sync.
distributed:
  nanny:
    pre-spawn-environ:
      BLOSC_NTHREADS: '1'
      MALLOC_MMAP_THRESHOLD_: '33554432'
      MALLOC_TRIM_THRESHOLD_: '67108864'
      MKL_NUM_THREADS: '1'
      OMP_NUM_THREADS: '1'
      OPENBLAS_NUM_THREADS: '1'
      ZARR_THREADING__MAX_WORKERS: '1'
  worker:
    profile:
      enabled: false
