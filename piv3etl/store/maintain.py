"""``piv3etl maintain STORE``: keep a long-lived store fast and small.

Per manifest table: a checkpoint (opening a table replays the log from the newest one), compaction of small data
files (every run adds one per table it touches), vacuum of data files no version younger than ``vacuum_hours``
needs (time travel to older versions is given up, so the default keeps a week), and removal of expired log
files. Then array groups that no ``arrays`` row references — written by a run that died before its rows were
committed, complete or not — are removed once their newest object is older than the grace period (a running
job's groups are younger than that, and the store lease keeps other writers out meanwhile).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

from piv3etl.records import new_run_id
from piv3etl.store.schema import TABLES
from piv3etl.store.session import StoreSession


@dataclass
class MaintenanceReport:
    files_compacted: dict[str, int] = field(default_factory=dict)
    files_vacuumed: dict[str, int] = field(default_factory=dict)
    orphan_groups: list[str] = field(default_factory=list)


def maintain_store(
    root: str | os.PathLike[str], *, vacuum_hours: float = 168.0, grace_hours: float = 24.0, wait_s: float = 0.0
) -> MaintenanceReport:
    report = MaintenanceReport()
    with StoreSession(root, f"maintain-{new_run_id()}", wait_s=wait_s) as session:
        tables = session.manifests.tables
        for table in TABLES:
            metrics = tables.compact(table)
            report.files_compacted[table] = int(metrics.get("numFilesRemoved", 0))
            tables.checkpoint(table)
            report.files_vacuumed[table] = len(tables.vacuum(table, vacuum_hours))
            dt = tables.open(table)
            if dt is not None:
                dt.cleanup_metadata()
        referenced = {
            p.rsplit("/", 1)[0] for p in session.manifests.read("arrays", ["path"]).column("path").to_pylist()
        }
        cutoff_ns = (time.time() - grace_hours * 3600) * 1e9
        for group in session.arrays.groups():
            if group.path in referenced or group.newest_mtime_ns > cutoff_ns:
                continue
            session.arrays.remove_group(group.path)
            report.orphan_groups.append(group.path)
        if report.orphan_groups:
            session.arrays.consolidate()
    return report
