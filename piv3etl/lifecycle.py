"""One run lifecycle for every job that writes a store: plan → run each unit → stage its rows → commit.

A ``Job`` (ingest, statistics, registration) knows *what* to do: it plans its units from the store's manifests,
runs one unit (reading inputs or arrays, writing arrays, returning rows), turns a unit that raised into rows or
re-raises it, and finally names the rows and the ``runs`` row to commit. ``execute`` does the rest the same way
for every job, inside one ``StoreSession`` (lock, recovery, staging, commit). *Where* units run is an
``Executor``: ``SerialExecutor`` here, in this process; ``flows.executor.PrefectDaskExecutor`` as Prefect tasks
on a Dask cluster. Nothing here imports an orchestrator.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Protocol

from piv3etl import PIPELINE_VERSION, __version__
from piv3etl.hashing import stable_json
from piv3etl.records import utcnow
from piv3etl.store.location import Location
from piv3etl.store.session import StoreSession

Rows = dict[str, list[dict[str, Any]]]


@dataclass(frozen=True)
class WorkUnit:
    """One unit of a job: ``name`` is unique in the run (its staging name and its task's name); ``payload`` is
    the picklable description a worker needs (a group, a set, a list of pairs)."""

    name: str
    payload: Any


@dataclass
class UnitResult:
    """What one unit produced: its rows (staged as soon as it ends), the rows of other units of the run it
    replaces (``{unit: [table, ...]}``), and counts for the run summary."""

    rows: Rows = field(default_factory=dict)
    counts: dict[str, Any] = field(default_factory=dict)
    supersedes: dict[str, list[str]] | None = None


@dataclass
class Planned:
    """A job's plan: its phases in order, each a name and its units (units of one phase may run in parallel;
    a phase starts when the one before has been staged), and the job's own plan ``state`` for ``finish``."""

    phases: list[tuple[str, list[WorkUnit]]]
    state: Any = None


@dataclass
class Commit:
    """What a job commits after its units: rows of its own (``extra``) and the fields of its ``runs`` row."""

    counts: dict[str, Any]
    status: str = "completed"
    extra: Rows = field(default_factory=dict)
    run_fields: dict[str, Any] = field(default_factory=dict)


class Job(Protocol):
    kind: str  # runs.kind: ingest | stats | register
    run_id: str

    def plan(self, store_root: Location) -> Planned:
        """Read the store's manifests and decide what is still to do."""

    def run_unit(self, phase: str, unit: WorkUnit) -> UnitResult:
        """Do one unit on a worker: read, compute, write arrays, return rows. Never writes the manifests."""

    def unit_failed(self, phase: str, unit: WorkUnit, exc: BaseException) -> UnitResult | None:
        """Rows recording a unit that raised (e.g. its worker died), None to skip it; re-raise a bug."""

    def finish(self, planned: Planned, results: dict[str, list[UnitResult]]) -> Commit:
        """The rows and the ``runs`` row to commit, from every unit's result."""

    def params(self) -> str:
        """The fully resolved configuration as JSON (``runs.params``)."""

    def summary(
        self, session: StoreSession, planned: Planned, commit: Commit, committed: dict[str, int]
    ) -> dict[str, Any]:
        """After the commit: derived outputs (e.g. statistics summaries) and the summary returned to the caller."""


class Executor(Protocol):
    def step(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        """Run a single step of the job (plan, finish) where this executor runs them."""

    def map(self, job: Job, phase: str, units: list[WorkUnit]) -> Iterator[tuple[WorkUnit, UnitResult | BaseException]]:
        """Run ``units`` and yield each with its result, or with the exception it raised, as they finish."""


class SerialExecutor:
    """Every unit in this process, one after another (``progress(unit)`` after each)."""

    def __init__(self, progress: Callable[[WorkUnit], None] | None = None):
        self.progress = progress

    def step(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        return fn(*args)

    def map(self, job: Job, phase: str, units: list[WorkUnit]) -> Iterator[tuple[WorkUnit, UnitResult | BaseException]]:
        for unit in units:
            try:
                outcome: UnitResult | BaseException = job.run_unit(phase, unit)
            except Exception as exc:  # the job decides: rows for a bad unit, or re-raise
                outcome = exc
            yield unit, outcome
            if self.progress:
                self.progress(unit)


def run_row(kind: str, run_id: str, started_at: datetime, params: str, commit: Commit) -> dict[str, Any]:
    """The ``runs`` row of a job (``table_versions`` is filled in by the commit)."""
    finished = utcnow()
    return {
        "run_id": run_id,
        "kind": kind,
        "started_at": started_at,
        "finished_at": finished,
        "code_version": __version__,
        "pipeline_version": PIPELINE_VERSION,
        "params": params,
        "counts": stable_json(commit.counts),
        "status": commit.status,
        "duration_s": (finished - started_at).total_seconds(),
        **commit.run_fields,
    }


def execute(
    job: Job,
    session: StoreSession,
    executor: Executor,
    on_plan: Callable[[Planned], None] | None = None,
    *,
    planned: Planned | None = None,
) -> dict[str, Any]:
    """Plan, run every unit through ``executor``, stage each result as it arrives, commit, summarise.
    ``planned``: the job's plan, already made under this ``session`` (so under its lease)."""
    started = utcnow()
    if planned is None:
        planned = executor.step("plan", job.plan, session.store_root)
    session.record_plan(sum(len(units) for _, units in planned.phases))
    if on_plan:
        on_plan(planned)
    results: dict[str, list[UnitResult]] = {}
    for phase, units in planned.phases:
        got = results.setdefault(phase, [])
        for unit, outcome in executor.map(job, phase, units):
            result = job.unit_failed(phase, unit, outcome) if isinstance(outcome, BaseException) else outcome
            if result is None:
                continue
            if any(result.rows.values()):
                session.stage(unit.name, result.rows, supersedes=result.supersedes)
            got.append(result)
    commit = executor.step("finish", job.finish, planned, results)
    committed = session.commit(run_row(job.kind, job.run_id, started, job.params(), commit), commit.extra)
    return job.summary(session, planned, commit, committed)
