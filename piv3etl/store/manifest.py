"""The table half of the output store: one Delta Lake table per manifest table (``store.delta``).

Write path, in the order that keeps the store consistent at every instant:

1. a unit of work commits its arrays (``zarr_store``), then
2. its rows go to ``manifests/_pending/<run_id>/<unit>/<table>.parquet``, then the unit's ``_complete`` marker
   (a unit without it is ignored: no rename needed, so the same code runs on S3); no reader looks there, so staged
   rows stay invisible, then
3. at the end of the run (or at the start of the next one, after a crash) ``commit_pending`` commits each table's
   pending rows in one Delta transaction per table, in ``COMMIT_ORDER`` (referenced tables first, ``runs`` last),
   and only then deletes the pending files. Each commit is tagged with the run's transaction id, so committing a
   run again after a crash skips the tables it had committed: a unit is never committed twice.

Readers see a table's current Delta version: every row there points at arrays that were committed before it.
"""

from __future__ import annotations

import difflib
import io
import json
import logging
import os
import re
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from piv3etl.errors import MigrationRequiredError, SchemaError, StoreError, StoreLayoutError
from piv3etl.store.delta import DeltaTables
from piv3etl.store.location import Location, as_location
from piv3etl.store.schema import MANIFEST_LAYOUT, TABLES, arrow_schema, empty_table, replace_key, to_table

log = logging.getLogger(__name__)

PENDING = "_pending"
LAYOUT_FILE = "_layout.json"
# Tables are committed one transaction each, referenced tables first (images rows point at arrays rows), and
# the runs row last: it marks the run complete. A crash between two commits leaves a consistent prefix, which
# the next run completes (``recover``).
COMMIT_ORDER = (
    "arrays",
    "images",
    "videos",
    "frames",
    "alignment",
    "depth",
    "poses",
    "calibration",
    "cameras",
    "inputs",
    "failures",
    "stats_histograms",
    "depth_density",
    "detections",
    "stats_units",
    "registration",
    "runs",
)
SUPERSEDES = "_supersedes.json"
COMPLETE = "_complete"
assert sorted(COMMIT_ORDER) == sorted(TABLES)
# delta-rs names its data files part-<5 digits>-<uuid>-c<3 digits>[.codec].parquet; layout 1 used part-<run_id>.
_DELTA_DATA_FILE = re.compile(r"^part-\d{5}-[0-9a-f-]{36}-c\d{3}(\.\w+)?\.parquet$")


def old_layout_parts(manifests_dir: Path | Location) -> list[Path]:
    """Part files of the layout-1 store (``<table>/part-<run_id>.parquet``, written before the Delta tables;
    only local stores had that layout)."""
    loc = as_location(manifests_dir)
    if not loc.is_local:
        return []
    found = []
    for table in TABLES:
        d = loc.path / table
        if d.is_dir():
            found += [p for p in sorted(d.glob("part-*.parquet")) if not _DELTA_DATA_FILE.match(p.name)]
    return found


class Manifests:
    """The manifests of one store: staged rows of running jobs and the committed Delta tables."""

    def __init__(self, root: str | os.PathLike[str] | Location, *, check_layout: bool = True):
        self.dir = as_location(root)
        self.tables = DeltaTables(self.dir)
        # Units staged through this object, as Arrow tables: the commit uses them instead of reading the files
        # back (the files are for a recovery by another process after a crash).
        self._staged: dict[Location, dict[str, pa.Table]] = {}
        # And what each of them supersedes ({} for none): the commit needs it for every unit, and reading each
        # unit's _supersedes.json back was one GET per unit on S3.
        self._supersedes: dict[Location, dict[str, list[str]]] = {}
        if check_layout:
            self.check_layout()

    # -- layout -------------------------------------------------------------------------------------------------

    def layout(self) -> int | None:
        """The manifest layout recorded in ``_layout.json``: 2 (Delta); 1 for a store of Parquet part files;
        None for a store with no manifests yet."""
        try:
            return int(json.loads((self.dir / LAYOUT_FILE).read_bytes())["manifest_layout"])
        except FileNotFoundError:
            if old_layout_parts(self.dir):
                return 1
            # Delta tables whose layout file is not written yet (a store created by hand or by a test)
            return MANIFEST_LAYOUT if any(self.tables.exists(t) for t in TABLES) else None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise StoreLayoutError(f"{self.dir / LAYOUT_FILE}: unreadable ({exc})") from exc

    def check_layout(self) -> None:
        layout = self.layout()
        store = self.dir.parent
        if layout == 1:
            raise MigrationRequiredError(
                f"{store}: its manifests are Parquet part files written by an older piv3etl (manifest layout 1); "
                f"this piv3etl reads Delta tables (layout {MANIFEST_LAYOUT}). Run `piv3etl migrate {store}` once "
                "to convert them in place (idempotent; the arrays are not touched)"
            )
        if layout is not None and layout != MANIFEST_LAYOUT:
            raise StoreLayoutError(
                f"{store}: manifest layout {layout}, this piv3etl reads layout "
                f"{MANIFEST_LAYOUT}; use the piv3etl release that wrote it"
            )

    def create(self) -> None:
        """Record the layout, then create every table (empty); idempotent. Called by the store session.

        The layout file comes first: a crash between two tables must not leave a store that looks like layout 1
        (tables without a layout file). A missing table reads as empty and is created by the next job."""
        self.check_layout()
        self.write_layout()
        missing = [t for t in TABLES if not self.tables.exists(t)]
        if missing:  # delta-rs releases the GIL: a new store's 16 tables in ~50 ms instead of ~120 ms
            with ThreadPoolExecutor(max_workers=4, thread_name_prefix="piv3etl-create") as pool:
                list(pool.map(self.tables.create, missing))

    def write_layout(self) -> None:
        path = self.dir / LAYOUT_FILE
        if not path.exists():
            path.create((json.dumps({"manifest_layout": MANIFEST_LAYOUT, "format": "delta"}) + "\n").encode())

    # -- read path ----------------------------------------------------------------------------------------------

    def table_dir(self, table: str) -> Location:
        if table not in TABLES:
            raise SchemaError(f"unknown manifest table {table!r}; tables are {', '.join(TABLES)}")
        return self.dir / table

    def read(self, table: str, columns: list[str] | None = None, *, version: int | None = None) -> pa.Table:
        """The live rows of ``table`` (at Delta ``version``; default the current one). Empty, with the right
        schema, when there are none."""
        self.table_dir(table)
        return self.tables.read(table, columns, version)

    def versions(self) -> dict[str, int]:
        """The current Delta version of every manifest table (what a reader sees now): lineage for consumers."""
        return {t: v for t in TABLES if (v := self.tables.version(t)) is not None}

    def versions_as_of(self, run_id: str) -> dict[str, int]:
        """The table versions recorded by run ``run_id`` (``runs.table_versions``). Raises ``StoreError`` naming
        the run when it is unknown or predates lineage."""
        runs = self.read("runs", ["run_id", "table_versions"]).to_pylist()
        row = next((r for r in runs if r["run_id"] == run_id), None)
        if row is None:
            known = ", ".join(sorted(r["run_id"] for r in runs)[-5:]) or "none"
            raise StoreError(f"{self.dir.parent}: no run {run_id!r} in the runs table (latest: {known})")
        if not row["table_versions"]:
            raise StoreError(
                f"run {run_id} was migrated from the part-file layout and has no table versions; "
                "--as-of works for runs committed since"
            )
        return {t: int(v) for t, v in json.loads(row["table_versions"]).items()}

    # -- write path ---------------------------------------------------------------------------------------------

    def stage_unit(
        self,
        run_id: str,
        unit: str,
        rows: dict[str, list[dict[str, Any]]],
        *,
        supersedes: dict[str, list[str]] | None = None,
    ) -> None:
        """Record the rows of one finished unit of work (all tables at once, atomically).

        ``supersedes`` maps other pending units of the run to tables of theirs this unit replaces (the set
        alignment rewrites its videos' frames rows); replaced rows are dropped at commit. The ``_complete``
        marker, written last, makes the new rows and the replacement count together, so a crash never leaves
        one without the other.
        """
        tables = {name: to_table(name, r) for name, r in rows.items() if r}
        final = self.dir / PENDING / run_id / unit
        (final / COMPLETE).unlink()  # a retried task replaces its earlier attempt: incomplete until rewritten
        for stale in [name for name, _ in final.walk() if name != COMPLETE]:
            (final / stale).unlink()
        for name, table in tables.items():
            (final / f"{name}.parquet").write_bytes(parquet_bytes(table))
        if supersedes:
            (final / SUPERSEDES).write_text(json.dumps(supersedes, sort_keys=True))
        (final / COMPLETE).write_bytes(b"")
        self._staged[final] = tables
        self._supersedes[final] = dict(supersedes or {})

    def pending_runs(self) -> list[str]:
        return sorted(d for d in (self.dir / PENDING).list_dir()[0] if not d.startswith("."))

    def pending_units(self, run_id: str) -> list[Location]:
        """The complete staged units of ``run_id`` (one listing: also on S3)."""
        return self._pending_listing(run_id)[0]

    def _pending_listing(self, run_id: str) -> tuple[list[Location], set[str]]:
        """(complete units, names of the units that supersede others), from one listing of the run's folder."""
        d = self.dir / PENDING / run_id
        files = [rel.split("/") for rel, _ in d.walk() if rel.count("/") == 1]
        complete = {unit for unit, name in files if name == COMPLETE and not unit.startswith(".")}
        superseding = {unit for unit, name in files if name == SUPERSEDES}
        return [d / u for u in sorted(complete)], superseding

    def commit_pending(
        self,
        run_id: str,
        extra: dict[str, list[dict[str, Any]]] | None = None,
        run_row: dict[str, Any] | None = None,
        before_each: Callable[[], None] | None = None,
    ) -> dict[str, int]:
        """Commit the pending rows of ``run_id`` (plus ``extra`` rows): one Delta transaction per table.

        ``run_row`` (the run's ``runs`` row) is committed last, with ``table_versions`` filled in. Returns rows
        committed per table. Safe to call again after a crash at any point: tables the run committed already are
        skipped by their transaction id. ``before_each`` is called before each table's commit (the session's
        lease check).
        """
        self.write_layout()
        units, superseding = self._pending_listing(run_id)
        replaced = self._superseded(units, superseding)
        extra = dict(extra or {})
        counts: dict[str, int] = {}
        for table in COMMIT_ORDER:
            pieces = [self._staged_rows(u, table) for u in units if (u.name, table) not in replaced]
            pieces = [p for p in pieces if p is not None]
            if table == "runs" and run_row is not None:
                versions = self.versions()
                versions["runs"] = (versions.get("runs", -1)) + 1  # under the store lease: the next commit's
                extra["runs"] = [
                    *extra.get("runs", []),
                    {**run_row, "table_versions": json.dumps(versions, sort_keys=True)},
                ]
            if extra.get(table):
                pieces.append(to_table(table, extra[table]))
            if not pieces:
                continue
            combined = pa.concat_tables(pieces)
            if before_each is not None:
                before_each()
            key = replace_key(table)
            if key:  # one source row per key: a MERGE refuses several, and the last staged one is the newest
                combined = newest_rows(combined, key)
            if self.tables.commit(table, combined, run_id) is not None:
                counts[table] = combined.num_rows
        (self.dir / PENDING / run_id).remove_tree()
        for unit in units:
            self._staged.pop(unit, None)
            self._supersedes.pop(unit, None)
        return counts

    def _staged_rows(self, unit: Location, table: str) -> pa.Table | None:
        if unit in self._staged:
            return self._staged[unit].get(table)
        return _read_parquet(unit / f"{table}.parquet", table)

    def _superseded(self, units: list[Location], superseding: set[str] | None = None) -> set[tuple[str, str]]:
        """(unit, table) pairs that ``units`` replace. Units staged through this object are known without a read;
        of the others, only those a listing shows with a ``_supersedes.json`` (``superseding``; all when no
        listing was made) are read: a run staged by Dask workers is committed by another process."""
        out: set[tuple[str, str]] = set()
        for u in units:
            replaced = self._supersedes.get(u)
            if replaced is None and (superseding is None or u.name in superseding):
                try:
                    replaced = json.loads((u / SUPERSEDES).read_bytes())
                except FileNotFoundError:
                    continue
            for unit, tables in (replaced or {}).items():
                out.update((unit, t) for t in tables)
        return out

    def read_pending(self, run_id: str, table: str, among: Iterable[str] | None = None) -> pa.Table:
        """Rows of ``table`` staged so far by ``run_id`` (not yet visible to readers), with a ``_unit`` column.

        ``among`` names the only units that can hold the rows wanted (what a unit reads of its run's earlier
        units): their complete ones are read, and nothing is listed. A run's alignment reads a set's videos this
        way, so it costs the set's units, not the whole run's (which made a run of many sets quadratic)."""
        pieces = []
        if among is None:
            units = self.pending_units(run_id)
        else:
            d = self.dir / PENDING / run_id
            units = [d / u for u in sorted(set(among)) if (d / u / COMPLETE).exists()]
        replaced = self._superseded(units)
        for u in units:
            t = self._staged_rows(u, table) if (u.name, table) not in replaced else None
            if t is not None:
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
        """Remove temporary files a local write left when its process died (object storage has none)."""
        if not self.dir.is_local:
            return 0
        removed = 0
        for rel, _ in (self.dir / PENDING).walk():
            if rel.rsplit("/", 1)[-1].startswith(".") and rel.endswith(".tmp"):
                (self.dir / PENDING / rel).unlink()
                removed += 1
        return removed


def parquet_bytes(table: pa.Table) -> bytes:
    sink = io.BytesIO()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue()


def _read_parquet(obj: Location, table: str) -> pa.Table | None:
    try:
        data = obj.read_bytes()
    except FileNotFoundError:
        return None
    return pq.read_table(pa.BufferReader(data), schema=arrow_schema(table))


def newest_rows(table: pa.Table, key: tuple[str, ...]) -> pa.Table:
    """Keep, per ``key``, the last row (rows are in staging order: a later row replaces an earlier one)."""
    indexed = table.append_column("_row", pa.array(range(table.num_rows), pa.int64()))
    last = indexed.group_by(list(key), use_threads=False).aggregate([("_row", "max")]).column("_row_max")
    keep = pc.is_in(indexed.column("_row"), value_set=last)
    return table.filter(keep)


def newest_per_source(manifests: Manifests, table: str) -> list[dict[str, Any]]:
    """Rows of ``images`` or ``videos``, the newest run's row per (camera, source_path): a re-ingest with other
    parameters writes new rows and arrays for the same file, and statistics must count the file once. (Run ids
    sort by time; a Delta table's row order says nothing about it.)"""
    rows = manifests.read(table)
    if rows.num_rows == 0:
        return []
    return newest_rows(rows.sort_by("run_id"), ("camera", "source_path")).to_pylist()


def check_manifest_layout(root: str | os.PathLike[str] | Location) -> None:
    """Refuse, with what to do, a store whose manifests this piv3etl cannot read (a new store passes)."""
    root = as_location(root)
    if (root / "manifests").is_dir():
        Manifests(root / "manifests")


CAPTURE_FOLDERS = ("IMAGE_DATA", "VIDEO_DATA")  # what a capture has at its root and a store never has


def not_a_store_reason(root: Location) -> str | None:
    """Why ``root`` is not a piv3etl store, worded for the three ways users get there (a typo'd path, the capture
    folder given in the store's place, some other folder), or ``None`` when it is one."""
    if (root / "data.zarr" / "zarr.json").exists():
        return None
    create = "`piv3etl ingest STORE INPUT` creates a store"
    if root.is_local and not root.path.exists():
        parent = root.path.parent
        siblings = [p.name for p in parent.iterdir()] if parent.is_dir() else []
        near = difflib.get_close_matches(root.path.name, siblings, n=1)
        hint = f"did you mean {parent / near[0]}? " if near else ""
        return f"{root}: no such folder; {hint}{create}"
    if root.is_local and any((root.path / d).is_dir() for d in CAPTURE_FOLDERS):
        return (
            f"{root} is a capture folder (it holds IMAGE_DATA/VIDEO_DATA), not a store: give the store that "
            f"`piv3etl ingest STORE {root}` wrote"
        )
    if root.is_local and root.path.is_dir():
        inside = sorted(str(c) for c in root.path.iterdir() if (c / "data.zarr" / "zarr.json").is_file())
        if inside:
            return f"{root}: not a piv3etl store, but it holds {', '.join(inside[:3])}: give that path"
    return f"{root}: not a piv3etl store (no data.zarr/zarr.json); {create}"


def require_store(root: str | os.PathLike[str] | Location) -> Location:
    """The store root, checked: a piv3etl store whose manifests this piv3etl reads (else a ``StoreError`` that
    says what to do)."""
    root = as_location(root)
    reason = not_a_store_reason(root)
    if reason is not None:
        raise StoreError(reason)
    Manifests(root / "manifests")
    return root
