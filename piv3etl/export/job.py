"""An export is a job like the others — plan its units, run each where the executor runs them, finish — but it
commits to its output folder, not to the store: it only reads the store, so a user with read access can export
(no lock, no ``runs`` row). Units are sets (a nerfstudio folder, a LeRobot episode's encode); on Dask
(``flows/export.py``) each is a task, here (``SerialExecutor``) they run one after another.

A unit that fails stops the export: what it wrote is staged under a hidden name and removed, the previous export
stays whole (folders.py, lerobot.py), and the error names the set.
"""

from __future__ import annotations

from typing import Any, Protocol

from piv3etl.export.folders import ExportReport
from piv3etl.lifecycle import Executor, Planned, SerialExecutor, UnitResult, WorkUnit


class ExportJob(Protocol):
    kind: str
    run_id: str

    def plan_export(self) -> Planned:
        """Read the store, claim the output folder, decide which sets are due (the rest are kept)."""

    def run_unit(self, phase: str, unit: WorkUnit) -> UnitResult:
        """Write one set's files (on a worker: it opens the store's arrays itself)."""

    def finish_export(self, planned: Planned, results: list[UnitResult]) -> ExportReport:
        """Make the output consistent (metadata, lineage) and report what was written and kept."""

    def abort(self) -> None:
        """Remove what the unfinished export staged."""


def run_export(job: ExportJob, executor: Executor | None = None) -> ExportReport:
    executor = executor or SerialExecutor()
    planned = job.plan_export()
    results: list[UnitResult] = []
    try:
        for phase, units in planned.phases:
            for unit, outcome in executor.map(job, phase, units):  # type: ignore[arg-type]  # an export job is run like a Job
                if isinstance(outcome, BaseException):
                    outcome.add_note(f"while exporting {unit.name}")
                    raise outcome
                results.append(outcome)
        return job.finish_export(planned, results)
    except BaseException:
        job.abort()
        raise


def unit_counts(results: list[UnitResult], key: str) -> list[Any]:
    return [r.counts[key] for r in results if key in r.counts]
