"""The command line's one door to the orchestration layer (``flows/``, Prefect on Dask).

The library never imports ``flows`` (an import contract in ``pyproject.toml``); the CLI, as the composition root,
starts flows through these functions alone. Each imports its flow module only when called, so ``piv3etl sql`` or
``piv3etl --help`` never pays for importing Prefect.
"""

from __future__ import annotations

from typing import Any


def ingest_on_dask(
    input_root: Any,
    store: Any,
    *,
    config: Any = None,
    run_id: str | None = None,
    wait_for_lock_s: float = 0.0,
    **kwargs: Any,
) -> Any:
    """The ingest flow on Dask, unless nothing is due: then the run is planned, recorded and committed in this
    process, before Prefect is even imported. An unchanged rerun of the demo store took 30–33 s through Prefect
    and Dask; this way it is planned once, with no server and no cluster (``bench/noop_rerun.py``)."""
    from piv3etl.ingest.run import ingest_unless_work_due
    from piv3etl.records import new_run_id

    run_id = run_id or new_run_id()
    summary = ingest_unless_work_due(input_root, store, config, run_id=run_id, wait_for_lock_s=wait_for_lock_s)
    if summary is not None:
        return summary
    from flows.ingest import ingest_on_dask as run

    return run(
        input_root, store, config=config, run_id=run_id, wait_for_lock_s=wait_for_lock_s, plan_first=False, **kwargs
    )


def stats_on_dask(*args: Any, **kwargs: Any) -> Any:
    from flows.stats import stats_on_dask as run

    return run(*args, **kwargs)


def register_on_dask(*args: Any, **kwargs: Any) -> Any:
    from flows.register import register_on_dask as run

    return run(*args, **kwargs)


def export_on_dask(*args: Any, **kwargs: Any) -> Any:
    from flows.export import export_on_dask as run

    return run(*args, **kwargs)


def serve_ingest(*args: Any, **kwargs: Any) -> Any:
    from flows.deploy import serve_ingest as run

    return run(*args, **kwargs)
