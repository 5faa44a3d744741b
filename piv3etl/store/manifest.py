"""The table half of the output store: ``STORE/manifests/<table>/part-*.parquet``.

Write path, in the order that keeps the store consistent at every instant:

1. a unit of work commits its arrays (``zarr_store``), then
2. its rows go to ``manifests/_pending/<run_id>/<unit>/<table>.parquet`` (written to a temporary directory and
   renamed, so a pending unit is complete or absent), then
3. at the end of the run (or at the start of the next one, after a crash) ``commit_pending`` compacts each run's
   pending rows into one ``part-<run_id>.parquet`` per table (temp file + rename), in ``COMMIT_ORDER``, and only
   then deletes the pending files. A part that already exists is never rewritten, so a crash during clean-up
   cannot duplicate rows.

Readers (``read``, DuckDB via ``piv3etl sql``) only look at ``part-*.parquet``: they never see pending rows, and
every row they see points at arrays that were committed before it.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from piv3etl.errors import SchemaError, StoreError
from piv3etl.store.durable import fsync_dir, fsync_tree
from piv3etl.store.schema import TABLES, arrow_schema, empty_table, replace_key, to_table

log = logging.getLogger(__name__)

PENDING = "_pending"
ROW_GROUP_ROWS = 65_536
# Tables are committed one file at a time, referenced tables first (images rows point at arrays rows), and the
# runs row last: it marks the run complete. A crash between two files leaves a consistent prefix.
COMMIT_ORDER = ("arrays", "images", "videos", "frames", "alignment", "depth", "poses", "calibration", "inputs",
                "failures", "stats_histograms", "depth_density", "detections", "stats_units", "registration", "runs")
SUPERSEDES = "_supersedes.json"
assert sorted(COMMIT_ORDER) == sorted(TABLES)


def write_parquet_atomic(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    pq.write_table(table, tmp, row_group_size=ROW_GROUP_ROWS, compression="zstd")
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


class Manifests:
    """Parquet manifests of one store."""

    def __init__(self, root: str | os.PathLike):
        self.dir = Path(root)

    def table_dir(self, table: str) -> Path:
        if table not in TABLES:
            raise SchemaError(f"unknown manifest table {table!r}; tables are {', '.join(TABLES)}")
        return self.dir / table

    def part_files(self, table: str) -> list[Path]:
        d = self.table_dir(table)
        return sorted(d.glob("part-*.parquet")) if d.exists() else []

    def read(self, table: str, columns: list[str] | None = None) -> pa.Table:
        """All committed rows of ``table`` (an empty table of the right schema when there are none)."""
        files = self.part_files(table)
        schema = arrow_schema(table)
        if not files:
            empty = empty_table(table)
            return empty.select(columns) if columns else empty
        key = replace_key(table)
        wanted = None if columns is None else list(dict.fromkeys([*columns, *(key or ())]))
        parts = [pq.read_table(f, columns=wanted, schema=schema) for f in files]
        combined = pa.concat_tables(parts)
        if key and len(parts) > 1:
            combined = newest_rows(combined, key)
        return combined.select(columns) if columns else combined

    # -- write path ---------------------------------------------------------------------------------------------

    def stage_unit(self, run_id: str, unit: str, rows: dict[str, list[dict[str, Any]]], *,
                   supersedes: dict[str, list[str]] | None = None) -> None:
        """Record the rows of one finished unit of work (all tables at once, atomically).

        ``supersedes`` maps other pending units of the run to tables of theirs this unit replaces (the set
        alignment rewrites its videos' frames rows); replaced rows are dropped at commit. One rename makes the
        new rows and the replacement visible together, so a crash never leaves both or neither.
        """
        tables = {name: to_table(name, r) for name, r in rows.items() if r}
        final = self.dir / PENDING / run_id / unit
        if final.exists():
            shutil.rmtree(final)  # a retried task replaces its earlier attempt
        tmp = self.dir / PENDING / run_id / f".{unit}.{uuid.uuid4().hex}.tmp"
        tmp.mkdir(parents=True)
        for name, table in tables.items():
            pq.write_table(table, tmp / f"{name}.parquet", compression="zstd")
        if supersedes:
            (tmp / SUPERSEDES).write_text(json.dumps(supersedes, sort_keys=True))
        (tmp / "_complete").touch()
        fsync_tree(tmp)
        os.rename(tmp, final)
        fsync_dir(final.parent)

    def pending_runs(self) -> list[str]:
        d = self.dir / PENDING
        return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.exists() else []

    def pending_units(self, run_id: str) -> list[Path]:
        d = self.dir / PENDING / run_id
        if not d.exists():
            return []
        return sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".") and (p / "_complete").exists())

    def commit_pending(self, run_id: str, extra: dict[str, list[dict[str, Any]]] | None = None) -> dict[str, int]:
        """Compact the pending rows of ``run_id`` (plus ``extra`` rows) into one part file per table.

        Returns rows committed per table. Safe to call again after a crash at any point.
        """
        units = self.pending_units(run_id)
        replaced = self._superseded(units)
        counts: dict[str, int] = {}
        for table in COMMIT_ORDER:
            target = self.table_dir(table) / f"part-{run_id}.parquet"
            if target.exists():
                continue  # committed before a crash interrupted the clean-up
            pieces = [pq.read_table(u / f"{table}.parquet", schema=arrow_schema(table))
                      for u in units if (u / f"{table}.parquet").exists() and (u.name, table) not in replaced]
            if extra and extra.get(table):
                pieces.append(to_table(table, extra[table]))
            if not pieces:
                continue
            combined = pa.concat_tables(pieces)
            write_parquet_atomic(combined, target)
            counts[table] = combined.num_rows
        shutil.rmtree(self.dir / PENDING / run_id, ignore_errors=True)
        return counts

    @staticmethod
    def _superseded(units: list[Path]) -> set[tuple[str, str]]:
        out = set()
        for u in units:
            if (u / SUPERSEDES).exists():
                for unit, tables in json.loads((u / SUPERSEDES).read_text()).items():
                    out.update((unit, t) for t in tables)
        return out

    def read_pending(self, run_id: str, table: str) -> pa.Table:
        """Rows of ``table`` staged so far by ``run_id`` (not yet visible to readers), with a ``_unit`` column."""
        pieces = []
        units = self.pending_units(run_id)
        replaced = self._superseded(units)
        for u in units:
            if (u / f"{table}.parquet").exists() and (u.name, table) not in replaced:
                t = pq.read_table(u / f"{table}.parquet", schema=arrow_schema(table))
                pieces.append(t.append_column("_unit", pa.array([u.name] * t.num_rows, pa.string())))
        if not pieces:
            empty = empty_table(table)
            return empty.append_column("_unit", pa.array([], pa.string()))
        return pa.concat_tables(pieces)

    def recover(self, current_run: str) -> list[str]:
        """Commit what runs that died left pending (their arrays were committed first). Call under the lock."""
        recovered = []
        for run in self.pending_runs():
            if run != current_run:
                log.warning("committing rows left pending by interrupted run %s", run)
                self.commit_pending(run)
                recovered.append(run)
        return recovered

    def clean_temporaries(self) -> int:
        removed = 0
        for tmp in self.dir.rglob(".*.tmp"):
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)
            removed += 1
        return removed


def newest_rows(table: pa.Table, key: tuple[str, ...]) -> pa.Table:
    """Keep, per ``key``, the row of the newest run (rows are in run order: part files sort by run id)."""
    indexed = table.append_column("_row", pa.array(range(table.num_rows), pa.int64()))
    last = indexed.group_by(list(key), use_threads=False).aggregate([("_row", "max")]).column("_row_max")
    keep = pc.is_in(indexed.column("_row"), value_set=last)
    return table.filter(keep)


def require_store(root: str | os.PathLike) -> Path:
    root = Path(root)
    if not (root / "data.zarr" / "zarr.json").exists():
        raise StoreError(f"{root}: not a piv3etl store (no data.zarr/zarr.json); create one with `piv3etl ingest`")
    return root
