"""``piv3etl migrate STORE``: convert a layout-1 store (Parquet part files) into Delta tables in place.

Crash-safe and idempotent, so it may be killed at any point and run again:

1. a journal (``manifests/_migrate.json``) lists the old part files once, before anything is written;
2. each table's live rows (the newest run's row per replace key, as the old readers saw them) are committed to
   its Delta table in one transaction tagged ``piv3etl-migrate``: a table that holds it is done;
3. ``_layout.json`` records layout 2, and only then are the journal's part files deleted, then the journal.

Rows staged by an interrupted old run (``manifests/_pending``) are left where they are: their format did not
change, and the next job's store session commits them. The arrays are not touched.
"""

from __future__ import annotations

import json
import logging
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from piv3etl import PIPELINE_VERSION, __version__
from piv3etl.errors import StoreError
from piv3etl.hashing import stable_json
from piv3etl.records import new_run_id, utcnow
from piv3etl.store.delta import txn_id
from piv3etl.store.durable import fsync_dir
from piv3etl.store.location import as_location, is_url
from piv3etl.store.lock import StoreLock
from piv3etl.store.manifest import COMMIT_ORDER, Manifests, newest_rows, old_layout_parts
from piv3etl.store.schema import MANIFEST_LAYOUT, arrow_schema, replace_key, schema_version, to_table

log = logging.getLogger(__name__)

JOURNAL = "_migrate.json"
MIGRATE_RUN = "migrate"  # the transaction id of every migration commit: one per table, ever


@dataclass
class MigrationReport:
    store: str
    already: bool = False
    rows: dict[str, int] = field(default_factory=dict)
    removed_parts: int = 0
    run_id: str | None = None


def _write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as fh:
        json.dump(payload, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _old_rows(table: str, parts: list[Path]) -> pa.Table:
    """The table's rows as layout 1 presented them: all parts in run order, the newest row per replace key,
    converted to the newest schema (columns added since are null, except ``runs.kind``)."""
    target = arrow_schema(table)
    pieces = []
    for part in parts:
        version = int((pq.read_schema(part).metadata or {}).get(b"piv3etl_schema_version", b"1"))
        data = pq.read_table(part, schema=arrow_schema(table, version))
        pieces.append(data)
    if not pieces:
        return target.empty_table()
    combined = pa.concat_tables(pieces, promote_options="default")
    key = replace_key(table)
    if key and len(pieces) > 1:
        combined = newest_rows(combined, key)
    columns = []
    for f in target:
        if f.name in combined.column_names:
            columns.append(combined.column(f.name).cast(f.type))
        elif table == "runs" and f.name == "kind":  # layout 1 recorded ingest runs only
            columns.append(pa.array(["ingest"] * combined.num_rows, f.type))
        else:
            columns.append(pa.nulls(combined.num_rows, f.type))
    return pa.Table.from_arrays(columns, schema=target)


def migrate_store(root: str | os.PathLike[str]) -> MigrationReport:
    """Convert the store's manifests to Delta tables (see module doc). Safe to rerun after any interruption."""
    if is_url(root) and not str(root).startswith("file://"):
        raise StoreError(f"{root}: only local stores can have the part-file layout; nothing to migrate here")
    local = as_location(root).path
    assert local is not None  # a file:// URL or a path
    root = local
    if not (root / "data.zarr" / "zarr.json").exists():
        raise StoreError(f"{root}: not a piv3etl store (no data.zarr/zarr.json)")
    manifests = Manifests(root / "manifests", check_layout=False)
    mdir = root / "manifests"
    journal = mdir / JOURNAL
    report = MigrationReport(store=str(root.resolve()))
    if manifests.layout() in (None, MANIFEST_LAYOUT) and not journal.exists():
        report.already = True
        return report
    with StoreLock(root, f"migrate-{uuid.uuid4().hex[:8]}"):
        if not journal.exists():
            if manifests.layout() == MANIFEST_LAYOUT:  # finished while we waited for the lock
                report.already = True
                return report
            names = [p.relative_to(mdir).as_posix() for p in old_layout_parts(mdir)]
            _write_json_atomic(journal, {"parts": names, "from_layout": 1, "to_layout": MANIFEST_LAYOUT})
        parts = [mdir / p for p in json.loads(journal.read_text())["parts"]]
        if manifests.layout() != MANIFEST_LAYOUT:
            report.run_id = _convert(manifests, parts, report)
            manifests.write_layout()
        for part in parts:
            if part.exists():
                part.unlink()
                report.removed_parts += 1
        journal.unlink()
        fsync_dir(mdir)
    return report


def _convert(manifests: Manifests, parts: list[Path], report: MigrationReport) -> str:
    by_table: dict[str, list[Path]] = {}
    for part in parts:
        by_table.setdefault(part.parent.name, []).append(part)
    run_id = new_run_id()
    started = utcnow()
    for table in COMMIT_ORDER:
        manifests.tables.create(table)
        dt = manifests.tables.created(table)
        if dt.transaction_version(txn_id(MIGRATE_RUN)) is not None:
            continue  # converted before an interruption
        data = _old_rows(table, sorted(by_table.get(table, [])))
        if table == "runs":
            versions = manifests.versions()
            versions["runs"] = versions.get("runs", -1) + 1
            finished = utcnow()
            row = {
                "run_id": run_id,
                "kind": "migrate",
                "started_at": started,
                "finished_at": finished,
                "code_version": __version__,
                "pipeline_version": PIPELINE_VERSION,
                "params": stable_json(
                    {
                        "from_layout": 1,
                        "to_layout": MANIFEST_LAYOUT,
                        "schema_versions": {t: schema_version(t) for t in COMMIT_ORDER},
                    }
                ),
                "counts": stable_json(report.rows),
                "status": "completed",
                "duration_s": (finished - started).total_seconds(),
                "table_versions": stable_json(versions),
            }
            data = pa.concat_tables([data, to_table("runs", [row])])
        manifests.tables.commit(table, data, MIGRATE_RUN)
        report.rows[table] = data.num_rows
        log.info("migrated %s: %d rows", table, data.num_rows)
    return run_id
