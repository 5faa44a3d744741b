"""Example: a SLURM cluster with dask-jobqueue (not installed by default: `pip install dask-jobqueue`).

Untested here (no SLURM on the development machines). Start it, then pass its scheduler address:
    python infra/dask/slurm_cluster.py   # prints tcp://...:8786 and keeps the cluster up
    piv3etl ingest /shared/captures --store /shared/store --dask-address tcp://...:8786
Input root and store must be on a file system every node mounts at the same path.
"""

import time
from pathlib import Path

from dask_jobqueue import SLURMCluster

WORKER_CONFIG = Path(__file__).resolve().parent  # piv3etl-worker.yaml: must reach the nanny before it spawns

if __name__ == "__main__":
    cluster = SLURMCluster(
        cores=1,
        processes=1,
        memory="4GB",  # one single-threaded worker per job; ~0.8 GiB peak per 30 MP raw
        walltime="04:00:00",
        job_script_prologue=[f"export DASK_CONFIG={WORKER_CONFIG}"],
    )
    cluster.scale(jobs=32)
    print(cluster.scheduler_address, flush=True)
    while True:
        time.sleep(60)
