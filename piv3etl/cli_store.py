"""``piv3etl verify | status | sql | migrate | maintain``: commands that read or look after a store."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import typer
from rich.table import Table

from piv3etl.cli_common import (
    _fail,
    _reported,
    command,
    console,
    format_option,
    locate,
    out,
    storage_options_param,
    store_argument,
)
from piv3etl.errors import Piv3Error

EXAMPLES = {
    "verify": ("piv3etl verify demo/store", "piv3etl verify s3://bucket/store --quick"),
    "status": ("piv3etl status demo/store demo/capture", "piv3etl status demo/store --format json"),
    "sql": (
        'piv3etl sql demo/store "SELECT camera, count(*) AS images FROM images GROUP BY camera"',
        'piv3etl sql demo/store "SHOW TABLES" --format csv',
    ),
    "migrate": ("piv3etl migrate old-store/",),
    "maintain": ("piv3etl maintain demo/store", "piv3etl maintain demo/store --vacuum-hours 0 --grace-hours 1"),
}


def register_store_commands(app: typer.Typer) -> None:
    for function in (verify, status, sql, migrate, maintain):
        command(app, examples=EXAMPLES[function.__name__])(function)


def verify(
    store: str = store_argument("Store to check (path or s3:// URL)."),
    quick: bool = typer.Option(False, "--quick", help="Skip content checksums (shape/dtype/schema only)."),
    storage_option: list[str] = storage_options_param(),
) -> None:
    """Check every Delta table (layout, schema, one live row per key) and every row against the arrays it
    points to (exists, shape, dtype, checksum)."""
    from piv3etl.store.verify import verify_store

    root = locate(store, storage_option)
    with console.status("verifying"), _reported("verify", False):
        report = verify_store(root, checksums=not quick)
    for warning in report.warnings:
        console.print(f"[yellow]warning:[/] {warning}")
    for problem in report.problems:
        console.print(f"[red]problem:[/] {problem}")
    checked = ", ".join(f"{v} {k}" for k, v in sorted(report.checked.items()))
    if report.ok:
        out.print(f"store OK ({checked})")
    else:
        out.print(f"store has {len(report.problems)} problem(s) ({checked})")
        raise typer.Exit(1)


def status(
    store: str = store_argument("Store to describe (path or s3:// URL)."),
    input_root: str | None = typer.Argument(
        None, metavar="INPUT", show_default=False, help="Capture folder or s3:// URL: also say what a run would do now."
    ),
    fmt: str = format_option(),
    as_json: bool = typer.Option(False, "--json", hidden=True, help="Old spelling of --format json."),
    storage_option: list[str] = storage_options_param(),
) -> None:
    """What the store holds and, with INPUT, what is done, pending and failed (writes nothing)."""
    from piv3etl.ingest.run import store_status
    from piv3etl.store.manifest import require_store

    root = locate(store, storage_option)
    source = locate(input_root, storage_option) if input_root is not None else None
    try:
        require_store(root)
        info = store_status(root, source)
    except Piv3Error as exc:
        _fail(str(exc))
    if as_json or fmt == "json":
        out.print_json(json.dumps(info, default=str))
        return
    rows = [(f"{name} rows", str(n)) for name, n in info["rows"].items()]
    rows += [
        (key, str(info[key])) for key in ("files", "new_files", "done", "pending", "failed", "ignored") if key in info
    ]
    rows.append(("Delta versions", ", ".join(f"{t} {v}" for t, v in info["table_versions"].items())))
    if info["interrupted_runs"]:
        rows.append(("interrupted runs (committed by the next ingest)", ", ".join(info["interrupted_runs"])))
    if fmt == "csv":
        _write_csv(["what", "value"], rows)
        return
    table = Table(title=f"store {info['store']}")
    table.add_column("what")
    table.add_column("value", justify="right")
    for row in rows:
        table.add_row(*row)
    out.print(table)


def _write_csv(columns: list[str], rows: Iterable[Sequence[object]]) -> None:
    import csv

    writer = csv.writer(sys.stdout)
    writer.writerow(columns)
    writer.writerows(rows)


def sql(
    store: str = store_argument("Store whose manifests to query (path or s3:// URL)."),
    query: str = typer.Argument(
        ...,
        metavar="QUERY",
        help="DuckDB SQL. One view per manifest table and per statistics summary; SHOW "
        "TABLES lists them all (docs/manifests.md describes each).",
    ),
    fmt: str = format_option(),
    max_rows: int = typer.Option(1000, "--max-rows", min=1, help="Rows to print at most (table format)."),
    as_of: str | None = typer.Option(
        None,
        "--as-of",
        metavar="RUN_ID",
        help="Query the manifests as run RUN_ID left them (its recorded Delta versions).",
    ),
    storage_option: list[str] = storage_options_param(),
) -> None:
    """Run DuckDB SQL over the store's Delta manifest tables (each a view over delta_scan)."""
    import duckdb

    from piv3etl.store.query import connect, tables_in

    root = locate(store, storage_option)
    try:
        con = connect(root, as_of=as_of, only=tables_in(query))
        result = con.execute(query)
    except Piv3Error as exc:
        _fail(str(exc))
    except duckdb.Error as exc:
        _fail(f"query failed: {exc}")
    columns = [d[0] for d in result.description]
    rows = result.fetchall()
    if fmt == "json":
        out.print_json(json.dumps([dict(zip(columns, r)) for r in rows], default=str))
    elif fmt == "csv":
        _write_csv(columns, rows)
    else:
        table = Table(show_lines=False)
        for c in columns:
            table.add_column(c, overflow="fold")
        for r in rows[:max_rows]:
            table.add_row(*("" if v is None else str(v) for v in r))
        out.print(table)
        if len(rows) > max_rows:
            console.print(f"({len(rows) - max_rows} more rows; use --max-rows or --format csv)")


def migrate(store: Path = store_argument("Store written by an older piv3etl (Parquet part files).")) -> None:
    """Convert the store's manifests into Delta tables in place (idempotent; rerun it after any interruption)."""
    from piv3etl.store.migrate import migrate_store

    with console.status("migrating"), _reported("migrate", False):
        report = migrate_store(store)
    if report.already:
        out.print(f"{report.store}: manifests are Delta tables already; nothing to do")
        return
    rows = ", ".join(f"{n} {t}" for t, n in report.rows.items() if n)
    out.print(
        f"{report.store}: migrated ({rows or 'tables already converted'}); "
        f"{report.removed_parts} old part file(s) removed"
    )


def maintain(
    store: str = store_argument("Store to maintain (path or s3:// URL)."),
    vacuum_hours: float = typer.Option(
        168.0,
        "--vacuum-hours",
        min=0,
        help="Keep data files that versions of the last H hours need (time travel to older versions is given up).",
    ),
    grace_hours: float = typer.Option(
        24.0, "--grace-hours", min=0, help="Remove unreferenced array groups only when older than this."
    ),
    wait: float = typer.Option(0.0, "--wait", min=0, help="Seconds to wait for a store another run holds."),
    storage_option: list[str] = storage_options_param(),
) -> None:
    """Checkpoint, compact and vacuum every manifest table; remove orphaned array groups."""
    from piv3etl.store.maintain import maintain_store

    root = locate(store, storage_option)
    with console.status("maintaining"), _reported("maintain", False):
        report = maintain_store(root, vacuum_hours=vacuum_hours, grace_hours=grace_hours, wait_s=wait)
    out.print(
        f"compacted {sum(report.files_compacted.values())} file(s), vacuumed "
        f"{sum(report.files_vacuumed.values())} file(s), removed {len(report.orphan_groups)} orphaned "
        "array group(s)"
    )
