"""One Delta Lake table per manifest table: ``STORE/manifests/<table>/`` with its ``_delta_log/``.

Why Delta: every change is one commit in a transaction log, so any Delta reader (DuckDB ``delta_scan``,
``deltalake``, polars) sees exactly the live rows of a version, rows that a later run replaces included, and
each version stays readable for lineage (time travel) until it is vacuumed. Nothing here needs ``rename`` or
``O_EXCL``, which object storage lacks.

Idempotence: each commit carries a Delta application transaction ``(app_id = piv3etl-<run_id>, version 0)``. A
commit whose transaction the table already holds is skipped, so a run that is committed again after a crash (or
a commit retried after a conflict) never adds its rows twice.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from deltalake import CommitProperties, DeltaTable, Field, QueryBuilder, Transaction, WriterProperties, write_deltalake
from deltalake.exceptions import CommitFailedError, DeltaError, TableNotFoundError

from piv3etl.errors import SchemaError, StorageAccessError, StoreLayoutError, TableCommitError
from piv3etl.store.location import Location, as_location
from piv3etl.store.schema import added_columns, arrow_schema, empty_table, replace_key, schema_version

log = logging.getLogger(__name__)

# A checkpoint every 10 commits keeps opening a table (log replay) flat however many runs a store has seen.
TABLE_CONFIGURATION = {"delta.checkpointInterval": "10"}
# A table with more data files than this is compacted after a commit: each run adds one small file per table it
# touches, and a MERGE (and a query) opens every file whose statistics it cannot rule out, so without this the
# commit and query time grow with the number of runs (bench/manifests.py: 32 files gave 1.6× after 50 runs).
COMPACT_AFTER_FILES = 8
COMMIT_ATTEMPTS = 5
WRITER = WriterProperties(compression="ZSTD")


# What makes a table version: a commit (00000000000000000000.json), a checkpoint, or the pointer to the last one.
_LOG_ENTRY = re.compile(r"^(\d{20}\.(json|checkpoint(\.\d+\.\d+)?\.parquet)|_last_checkpoint)$")


def txn_id(run_id: str) -> str:
    return f"piv3etl-{run_id}"


def _merge_predicate(key: tuple[str, ...]) -> str:
    return " AND ".join(f"t.{c} = s.{c}" for c in key)


class DeltaTables:
    """The manifest tables of one store (a local directory or an S3 prefix, ``piv3etl.store.location``)."""

    def __init__(self, manifests_dir: str | os.PathLike[str] | Location):
        self.dir = as_location(manifests_dir)
        self._options = self.dir.delta_options()
        self._known: set[str] = set()  # tables seen to exist (a table is never deleted under a live store)
        # Open tables, refreshed incrementally (only log entries newer than what was read) instead of replaying
        # each table's log from its last checkpoint on every access. Per thread: a table object is not shared
        # between concurrent writers (they meet in the log, as separate processes do).
        self._local = threading.local()

    @property
    def _open(self) -> dict[str, DeltaTable]:
        if not hasattr(self._local, "tables"):
            self._local.tables = {}
        return self._local.tables

    def path(self, table: str) -> Location:
        return self.dir / table

    def uri(self, table: str) -> str:
        return self.path(table).delta_uri()

    def exists(self, table: str) -> bool:
        """The table has a version: its log holds a commit or a checkpoint. A ``_delta_log`` folder alone is a
        creation cut off between delta-rs making the folder and writing version 0 (a process killed there, seen
        in the migrate kill test): such a table was never created, and ``create`` makes it."""
        if table not in self._known:
            if any(_LOG_ENTRY.match(name) for name in (self.path(table) / "_delta_log").list_dir()[1]):
                self._known.add(table)
        return table in self._known

    def _delta(self, table: str, version: int | None = None) -> DeltaTable:
        return DeltaTable(self.uri(table), version=version, storage_options=self._options)

    def created(self, table: str) -> DeltaTable:
        """The table, which ``create`` has made (or another writer has): a commit needs it."""
        dt = self.open(table)
        if dt is None:
            raise TableCommitError(f"{self.path(table)}: the Delta table vanished after it was created")
        return dt

    def open(self, table: str, version: int | None = None) -> DeltaTable | None:
        """The table (at ``version``), or None when it was never created. Raises ``StoreLayoutError`` naming the
        table when its folder is not a readable Delta table."""
        if not self.exists(table):
            self._open.pop(table, None)
            return None
        try:
            if version is not None:
                return self._delta(table, version)
            dt = self._open.get(table)
            if dt is None:
                dt = self._open[table] = self._delta(table)
            else:
                dt.update_incremental()
            return dt
        except TableNotFoundError as exc:
            raise StoreLayoutError(
                f"{self.path(table)}: not a Delta table ({exc}); restore it from a backup or re-ingest into a new store"
            ) from exc
        except DeltaError as exc:
            _raise_if_unreachable(exc, self.path(table))
            if version is not None:
                raise StoreLayoutError(
                    f"{self.path(table)}: version {version} cannot be read ({exc}); it may "
                    "have been vacuumed by `piv3etl maintain`"
                ) from exc
            raise StoreLayoutError(f"{self.path(table)}: unreadable Delta table ({exc})") from exc

    def create(self, table: str) -> None:
        """Create ``table`` empty with the schema of its newest JSON schema (no-op when it exists)."""
        if self.exists(table):
            return
        try:
            DeltaTable.create(
                self.uri(table),
                schema=arrow_schema(table),
                mode="ignore",
                name=table,
                description=f"piv3etl manifest table {table}",
                configuration=TABLE_CONFIGURATION,
                storage_options=self._options,
            )
            self._known.add(table)
        except DeltaError as exc:
            _raise_if_unreachable(exc, self.path(table))
            if not self.exists(table):  # another process creating it at the same moment is fine
                raise TableCommitError(f"{self.path(table)}: cannot create the Delta table ({exc})") from exc

    def _add_new_columns(self, table: str) -> None:
        """Schema evolution, additive only: columns a newer JSON schema added (``x-since``) are added to a table
        written before them, in their own Delta commit, before the first rows that carry them. Older versions keep
        their schema; readers see nulls there."""
        dt = self.created(table)
        found = set(pa.schema(dt.schema().to_arrow()).names)
        new = [arrow_schema(table).field(c) for c in added_columns(table) if c not in found]
        if not new:
            return
        try:
            dt.alter.add_columns([Field.from_arrow(f) for f in new])
        except DeltaError as exc:
            dt.update_incremental()
            if {f.name for f in new} - set(pa.schema(dt.schema().to_arrow()).names):  # not another writer's doing
                _raise_if_unreachable(exc, self.path(table))
                raise TableCommitError(
                    f"{self.path(table)}: cannot add columns {[f.name for f in new]} ({exc})"
                ) from exc
        log.info("%s: added columns %s (schema version %d)", table, [f.name for f in new], schema_version(table))
        dt.update_incremental()

    def version(self, table: str) -> int | None:
        dt = self.open(table)
        return None if dt is None else dt.version()

    def read(self, table: str, columns: list[str] | None = None, version: int | None = None) -> pa.Table:
        """Live rows of ``table`` (at ``version``), cast to the table's Arrow schema; empty when it does not exist."""
        schema = arrow_schema(table)
        dt = self.open(table, version)
        if dt is None:
            data = empty_table(table)
            return data.select(columns) if columns else data
        wanted = columns or schema.names
        present = set(pa.schema(dt.schema().to_arrow()).names)
        missing = [c for c in wanted if c not in present]
        later = set(added_columns(table))
        if set(missing) - later:
            raise SchemaError(
                f"{self.path(table)}: columns {sorted(set(missing) - later)} missing from the Delta "
                "table; it was not written by this piv3etl layout (run `piv3etl verify`)"
            )
        try:
            data = _scan(dt, [c for c in wanted if c in present], self.dir)
            for name in missing:  # a version from before the column was added: nulls, as Delta reads old files
                data = data.append_column(schema.field(name), pa.nulls(data.num_rows, schema.field(name).type))
        except StorageAccessError:
            raise
        except OSError as exc:  # a data file the log names is gone
            current = self.open(table)
            if version is not None and current is not None and version < current.version():
                raise StoreLayoutError(
                    f"{self.path(table)}: version {version} cannot be read: its data files were "
                    "vacuumed by `piv3etl maintain` (time travel reaches back --vacuum-hours)"
                ) from exc
            raise StoreLayoutError(
                f"{self.path(table)}: a data file of the current version is missing ({exc}); restore it from a backup"
            ) from exc
        return data.cast(pa.schema([schema.field(n) for n in wanted]))

    def schema_problems(self, table: str) -> list[str]:
        """Differences between the table's Delta schema and the one piv3etl writes (names, types, order)."""
        dt = self.open(table)
        if dt is None:  # not created yet (a job died while creating the tables): reads as empty, made next run
            return []
        found = pa.schema(dt.schema().to_arrow())
        expected = arrow_schema(table)
        problems = []
        later = set(added_columns(table))
        for field in expected:
            if field.name not in found.names:
                if field.name not in later:  # a newer schema's column is added by the next commit
                    problems.append(f"{table}: column {field.name!r} missing")
                continue
            have = found.field(field.name).type
            if not _same_type(have, field.type):
                problems.append(f"{table}: column {field.name!r} is {have}, expected {field.type}")
        extra = [n for n in found.names if n not in expected.names]
        if extra:
            problems.append(f"{table}: columns not in schema {table}: {extra}")
        return problems

    def commit(self, table: str, data: pa.Table, run_id: str) -> int | None:
        """Commit ``data`` as run ``run_id``'s change of ``table`` in one Delta transaction: an append, or — for a
        table with an ``x-replace-key`` — a MERGE that replaces the rows with the same key, so the table's current
        version holds only live rows. Returns the new version, or None when the run had committed it already.
        Conflicts with another writer are retried with the same rows."""
        self.create(table)
        self._add_new_columns(table)
        app_id = txn_id(run_id)
        key = replace_key(table)
        for attempt in range(1, COMMIT_ATTEMPTS + 1):
            dt = self.created(table)
            if dt.transaction_version(app_id) is not None:
                return None
            # The table's own field metadata (column descriptions as they were when the table was created) wins
            # over the newest JSON schema's wording: Delta refuses to merge two descriptions of one column.
            data = data.select(dt.schema().to_arrow().names).cast(pa.schema(dt.schema().to_arrow()))
            props = CommitProperties(
                custom_metadata={"piv3etl.run_id": run_id}, app_transactions=[Transaction(app_id=app_id, version=0)]
            )
            try:
                if key and _any_key_present(dt, data, key):
                    (
                        dt.merge(
                            data,
                            predicate=_merge_predicate(key),
                            source_alias="s",
                            target_alias="t",
                            commit_properties=props,
                            writer_properties=WRITER,
                        )
                        .when_matched_update_all()
                        .when_not_matched_insert_all()
                        .execute()
                    )
                else:
                    write_deltalake(dt, data, mode="append", commit_properties=props, writer_properties=WRITER)
            except CommitFailedError as exc:
                if attempt == COMMIT_ATTEMPTS:
                    raise TableCommitError(
                        f"{self.path(table)}: commit of run {run_id} kept conflicting with "
                        f"another writer ({exc}); rerun the job"
                    ) from exc
                log.warning("%s: commit conflicted (%s); retrying with the same rows", table, exc)
                time.sleep(0.05 * attempt)
                continue
            except DeltaError as exc:
                _raise_if_unreachable(exc, self.path(table))
                raise TableCommitError(f"{self.path(table)}: commit of run {run_id} failed ({exc})") from exc
            dt.update_incremental()
            self._compact_if_fragmented(table, dt)
            return dt.version()
        return None  # unreachable: the loop returns or raises

    def _compact_if_fragmented(self, table: str, dt: DeltaTable) -> None:
        if len(dt.file_uris()) > COMPACT_AFTER_FILES:
            dt.optimize.compact(writer_properties=WRITER)

    def compact(self, table: str) -> dict[str, Any]:
        dt = self.open(table)
        return {} if dt is None else dt.optimize.compact(writer_properties=WRITER)

    def checkpoint(self, table: str) -> None:
        dt = self.open(table)
        if dt is not None:
            dt.create_checkpoint()

    def vacuum(self, table: str, retention_hours: float) -> list[str]:
        dt = self.open(table)
        if dt is None:
            return []
        return dt.vacuum(retention_hours=int(retention_hours), enforce_retention_duration=False, dry_run=False)


def _scan(dt: DeltaTable, columns: list[str], base: Location) -> pa.Table:
    """The rows of ``dt``'s version: its data files, read as Parquet (~1 ms a file; building the Delta pyarrow
    dataset costs ~45 ms a table even when empty). Equivalent because piv3etl's tables have no partition columns
    and no deletion vectors (a MERGE rewrites files); a table that has them is read through the Delta dataset.
    On S3 the files are fetched through the store's own client (same endpoint and identity as everything else)."""
    features = dt.protocol().reader_features or []
    if "deletionVectors" in features or dt.metadata().partition_columns:
        return dt.to_pyarrow_dataset().to_table(columns=columns)
    files = dt.file_uris()
    schema = pa.schema(dt.schema().to_arrow())
    if not files:
        return schema.empty_table().select(columns)
    sources = files if base.is_local else (pa.BufferReader(base.at(f).read_bytes()) for f in files)
    return pa.concat_tables([_read_file(src, columns, schema) for src in sources], promote_options="permissive")


def _read_file(source: Any, columns: list[str], schema: pa.Schema) -> pa.Table:
    """``columns`` of one data file; a column the table gained after the file was written reads as nulls (the
    Delta rule for files older than an added column)."""
    part = pq.ParquetFile(source)
    present = set(part.schema_arrow.names)
    data = part.read(columns=[c for c in columns if c in present])
    for name in columns:
        if name not in present:
            data = data.append_column(schema.field(name), pa.nulls(data.num_rows, schema.field(name).type))
    return data.select(columns)


def _raise_if_unreachable(exc: BaseException, where: Location) -> None:
    """delta-rs reports network and permission problems as generic errors: name them as the store's."""
    from piv3etl.store.objects import classify

    err = None if where.is_local else classify(exc, str(where), known_only=True)
    if err is not None:
        raise err from exc


def _any_key_present(dt: DeltaTable, data: pa.Table, key: tuple[str, ...]) -> bool:
    """Whether any incoming row may replace a row of the table. False means a MERGE would only insert, so an
    append is the same commit without reading the table (rows of new recordings, new pairs). The condition (each
    key column among the incoming values) is conservative: a combination that only looks present still MERGEs.
    delta-rs's query engine skips files by their statistics. Under the store's single-writer lock no other run
    adds rows between this look and the commit."""
    if not dt.file_uris():
        return False
    terms = []
    for column in key:
        values = pc.unique(data.column(column)).to_pylist()
        literals = ", ".join(_sql_literal(v) for v in values)
        terms.append(f'"{column}" IN ({literals})')
    found = QueryBuilder().register("t", dt).execute(f"SELECT 1 FROM t WHERE {' AND '.join(terms)} LIMIT 1")
    return pa.table(found).num_rows > 0


def _sql_literal(value: object) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise TypeError(f"replace-key value {value!r} of type {type(value).__name__} is not comparable in SQL")
    return "'" + value.replace("'", "''") + "'" if isinstance(value, str) else repr(value)


def _same_type(found: pa.DataType, expected: pa.DataType) -> bool:
    """Equal up to the list item's field name and string/large-string width (readers differ there)."""
    if pa.types.is_list(expected) or pa.types.is_large_list(expected):
        return (pa.types.is_list(found) or pa.types.is_large_list(found)) and _same_type(
            found.value_type, expected.value_type
        )
    if pa.types.is_string(expected):
        return pa.types.is_string(found) or pa.types.is_large_string(found) or pa.types.is_string_view(found)
    return found.equals(expected)
