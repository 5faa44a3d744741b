"""The export flow: ``piv3etl.export``'s nerfstudio or LeRobot job with one Prefect task per set (a nerfstudio
folder, a LeRobot episode's encode) on Dask (``flows.executor``). Planning and the commit (the lineage, LeRobot's
metadata) run in the flow's process; the workers write the sets' files into the output folder, which they must
all reach (a local folder for a local cluster)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow

from flows.executor import PrefectDaskExecutor, run_on_dask
from piv3etl.export.job import run_export
from piv3etl.store.location import as_location


def _job(
    layout: str,
    store: str,
    out: str,
    sets: list[str] | None,
    scenes: list[str] | None,
    options: dict[str, Any],
    overwrite: bool,
) -> Any:
    if layout == "nerfstudio":
        from piv3etl.export.nerfstudio import NerfstudioExport, NerfstudioOptions

        return NerfstudioExport(
            store, out, sets=sets, scenes=scenes, options=NerfstudioOptions(**options), overwrite=overwrite
        )
    if layout == "lerobot":
        from piv3etl.export.lerobot import LeRobotExport, LeRobotOptions

        return LeRobotExport(store, out, sets=sets, options=LeRobotOptions(**options), overwrite=overwrite)
    raise ValueError(f"layout {layout!r} has no flow (piv3cams exports in one process)")


@flow(name="piv3etl-export", log_prints=False)
def export_flow(
    layout: str,
    store: str,
    out: str,
    sets: list[str] | None = None,
    scenes: list[str] | None = None,
    options: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Export ``store`` to ``out`` in ``layout``; returns the export's report."""
    job = _job(layout, store, out, sets, scenes, options or {}, overwrite)
    return run_export(job, PrefectDaskExecutor()).to_dict()


def export_on_dask(
    layout: str,
    store: str | Path,
    out: str | Path,
    *,
    workers: int = 2,
    dask_address: str | None = None,
    on_dashboard=None,
    **params: Any,
) -> dict[str, Any]:
    """Run the export flow on a Dask cluster (local by default). Blocking; returns the report as a dict."""
    return run_on_dask(
        export_flow,
        workers,
        dask_address,
        on_dashboard=on_dashboard,
        layout=layout,
        store=as_location(store).url,
        out=str(Path(out).resolve()),
        **params,
    )
