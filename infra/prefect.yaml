# Work-pool deployments (alternative to `piv3etl serve`, which needs no pool):
#   prefect work-pool create piv3etl --type process
#   INPUT_ROOT=/data/captures STORE=/data/store prefect deploy --prefect-file infra/prefect.yaml --all
#   prefect worker start --pool piv3etl
# Run from the repository root (entrypoints are relative to it). The statistics run two hours after the ingest
# and wait for the store lock if it is still held. NVS evaluation re-scores trained runs weekly on the store.
name: piv3etl
prefect-version: 3.9.4

deployments:
  - name: nightly-ingest
    description: Ingest new captures into the store every night; reruns redo only what is missing.
    entrypoint: flows/ingest.py:ingest_job
    tags: [piv3etl, ingest]
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    parameters:
      input_root: "{{ $INPUT_ROOT }}"
      store: "{{ $STORE }}"
      workers: 2
      dask_address: null
      config: {}
    work_pool:
      name: piv3etl

  - name: nightly-stats
    description: Dataset statistics of the store (reads the store only; only new scenes are computed).
    entrypoint: flows/stats.py:stats_job
    tags: [piv3etl, stats]
    schedules:
      - cron: "0 4 * * *"
        timezone: UTC
    parameters:
      store: "{{ $STORE }}"
      workers: 2
      dask_address: null
      config: {}
    work_pool:
      name: piv3etl

  - name: weekly-nvs-eval
    description: Re-evaluate trained NVS runs on the held-out pairs of the store (variant × dataset table).
    entrypoint: flows/nvs.py:nvs_eval_flow
    tags: [piv3etl, nvs]
    schedules:
      - cron: "0 6 * * 0"
        timezone: UTC
    parameters:
      runs: ["{{ $NVS_RUNS }}"]
      out_dir: "{{ $NVS_EVAL_OUT }}"
      source:
        store: "{{ $STORE }}"
    work_pool:
      name: piv3etl
