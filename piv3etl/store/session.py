"""The one door to a store for a job that writes it: lock, recovery, staging and the commit.

``with StoreSession(root, run_id) as session:`` takes the single-writer lease (``piv3etl.store.lock``), creates
the store (arrays root,
every manifest table) if it is new, and tidies what an interrupted run left: its staged rows are committed
(their arrays were committed before them) and abandoned staging data is removed. Inside, units stage their rows
with ``stage``; ``commit`` makes the run's rows visible, one Delta transaction per table. Ingest, statistics and
registration all go through here (``piv3etl.lifecycle``), so the storage backend is chosen in this one place:
``root`` is a local path or an ``s3://`` URL (``piv3etl.store.location``).
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any

from piv3etl.store.location import Location, as_location
from piv3etl.store.lock import StoreLease
from piv3etl.store.manifest import PENDING, Manifests
from piv3etl.store.preflight import check_writable
from piv3etl.store.zarr_store import ArrayStore

log = logging.getLogger(__name__)
PLAN_FILE = ".plan.json"
JOB_UNIT = "_job"  # the staging name of a job's own rows (units are named ingest-…, align-…, stats-…)


class StoreSession:
    """A job's exclusive, recovered view of one store (see module doc)."""

    def __init__(self, root: str | os.PathLike[str] | Location, run_id: str, *, wait_s: float = 0.0):
        self.root = as_location(root)
        self.run_id = run_id
        self._lock = StoreLease(self.root, run_id, wait_s=wait_s)
        self.recovered: list[str] = []
        self._units_staged = 0

    def __enter__(self) -> StoreSession:
        # Reachability, permissions and what is already at the prefix first; then the layout checks: an old or
        # foreign store is refused without touching it; then the lease.
        check_writable(self.root)
        self.arrays = ArrayStore.open(self.root)
        self.manifests = Manifests(self.root / "manifests")
        self._lock.acquire()
        try:
            self.manifests.create()
            self.recovered = self._recover()
        except BaseException:
            self._lock.release()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._lock.release()

    def _recover(self) -> list[str]:
        if any(run != self.run_id for run in self.manifests.pending_runs()):
            self.arrays.consolidate()  # the interrupted run's arrays are committed; make them visible first
        recovered = self.manifests.recover(self.run_id)
        if recovered:
            log.warning("committed rows left pending by interrupted runs %s", recovered)
        self.arrays.clean_staging()
        self.manifests.clean_temporaries()
        return recovered

    @property
    def store_root(self) -> Location:
        return self.root

    def record_plan(self, units: int) -> None:
        """Say how many units the run planned (``_pending/<run_id>/.plan.json``), for progress displays."""
        (self.manifests.dir / PENDING / self.run_id / PLAN_FILE).write_text(json.dumps({"units": units}))

    def check_lease(self) -> None:
        """Raise ``LeaseLostError`` if another run took this run's lease over."""
        self._lock.check()

    def stage(
        self, unit: str, rows: dict[str, list[dict[str, Any]]], *, supersedes: dict[str, list[str]] | None = None
    ) -> None:
        """Stage one finished unit's rows (invisible to readers until ``commit``; recovered after a crash)."""
        self.manifests.stage_unit(self.run_id, unit, rows, supersedes=supersedes)
        self._units_staged += 1

    def commit(
        self, run_row: dict[str, Any] | None = None, extra: dict[str, list[dict[str, Any]]] | None = None
    ) -> dict[str, int]:
        """Make the run's staged rows (plus ``extra``, then ``run_row``) visible. Returns rows per table."""
        # Arrays first (already committed), their consolidated metadata next, rows last: a crash between any two
        # steps leaves no row pointing at an array readers cannot see. The job's own rows are staged like a
        # unit's first, so a crash during the commit leaves them to the next run's recovery too (only the runs
        # row, which marks the run complete, is lost then).
        self._lock.check()
        # A run that staged no unit wrote no array, and the metadata is current: each commit and each recovery
        # consolidates after arrays were written. Skipping it keeps an unchanged rerun cheap (it reads the
        # metadata of every array: 2.5 s for a store of 1,000 photos).
        if self._units_staged:
            self.arrays.consolidate()
        if extra and any(extra.values()):
            self.stage(JOB_UNIT, extra)
        self._lock.check()
        return self.manifests.commit_pending(self.run_id, run_row=run_row, before_each=self._lock.check)
