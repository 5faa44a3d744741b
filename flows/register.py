"""The registration flow: ``piv3etl.register.run.RegisterJob`` with one Prefect task per scene × camera pair on
Dask (``flows.executor``). Each task's rows are staged as it finishes, so a crash loses at most the tasks in
flight; all work is in ``piv3etl.register``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger

from flows.executor import PrefectDaskExecutor, run_on_dask
from piv3etl.config import RegisterConfig
from piv3etl.lifecycle import Planned, execute
from piv3etl.records import new_run_id
from piv3etl.register.run import RegisterJob
from piv3etl.store.location import as_location
from piv3etl.store.session import StoreSession


@flow(name="piv3etl-register", log_prints=False)
def register_flow(
    store: str, config: dict[str, Any] | None = None, run_id: str | None = None, wait_for_lock_s: float = 0.0
) -> dict[str, Any]:
    """Register every pending camera pair of ``store`` into the ``registration`` table. Returns counts."""
    logger = get_run_logger()
    job = RegisterJob(store, RegisterConfig.from_dict(config), run_id or new_run_id())

    def planned(plan: Planned) -> None:
        pairs, done = plan.state
        logger.info("%d pairs to register in %d groups (%d already done)", len(pairs), len(plan.phases[0][1]), done)

    with StoreSession(store, job.run_id, wait_s=wait_for_lock_s) as session:
        return execute(job, session, PrefectDaskExecutor(), on_plan=planned)


def register_on_dask(
    store: str | Path,
    *,
    config: RegisterConfig | None = None,
    workers: int = 2,
    dask_address: str | None = None,
    run_id: str | None = None,
    wait_for_lock_s: float = 0.0,
    on_dashboard=None,
) -> dict[str, Any]:
    """Run the registration flow on a Dask cluster (local by default). Blocking; returns the counts."""
    return run_on_dask(
        register_flow,
        workers,
        dask_address,
        on_dashboard=on_dashboard,
        store=as_location(store).url,
        config=(config or RegisterConfig()).to_dict(),
        run_id=run_id or new_run_id(),
        wait_for_lock_s=wait_for_lock_s,
    )
