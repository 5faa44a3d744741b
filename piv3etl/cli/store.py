"""``piv3etl verify | status | sql | migrate | maintain``: commands that read or look after a store."""

from __future__ import annotations

from pathlib import Path

import typer

from piv3etl.cli.common import (
    CommandGroup,
    _fail,
    console,
    format_option,
    locate,
    locate_store,
    out,
    storage_options_param,
    store_argument,
)
from piv3etl.cli.output import print_document, print_rows
from piv3etl.cli.progress import progress_bar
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


commands = CommandGroup()


@commands.command(examples=EXAMPLES["verify"])
def verify(
    store: str = store_argument("Store to check (path or s3:// URL)."),
    quick: bool = typer.Option(False, "--quick", help="Skip content checksums (shape/dtype/schema only)."),
    storage_option: list[str] = storage_options_param(),
) -> None:
    """Check every Delta table (layout, schema, one live row per key) and every row against the arrays it
    points to (exists, shape, dtype, checksum)."""
    from piv3etl.store.verify import verify_store

    root = locate_store(store, storage_option)
    with progress_bar("verifying arrays") as update:
        report = verify_store(root, checksums=not quick, progress=update)
    for warning in report.warnings:
        console.print(f"[yellow]warning:[/] {warning}")
    for problem in report.problems:
        console.print(f"[red]problem:[/] {problem}")
    checked = ", ".join(f"{v} {k}" for k, v in sorted(report.checked.items()))
    checked = f" ({checked})" if checked else " (nothing could be checked)"
    if report.ok:
        out.print(f"store OK{checked}")
    else:
        out.print(f"store has {len(report.problems)} problem(s){checked}")
        raise typer.Exit(1)


@commands.command(examples=EXAMPLES["status"])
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

    root = locate_store(store, storage_option)
    source = locate(input_root, storage_option) if input_root is not None else None
    try:
        require_store(root)
        info = store_status(root, source)
    except Piv3Error as exc:
        _fail(str(exc))
    if as_json or fmt == "json":
        print_document(info)
        return
    versions = info["table_versions"]
    rows: list[tuple[str, object, str]] = [
        (f"table {name}", n, f"rows; Delta version {versions.get(name, '-')}") for name, n in info["rows"].items()
    ]
    if "files" in info:
        kinds = info["files_by_kind"]
        rows += [
            (
                "files",
                info["files"],
                ", ".join(f"{n} {kind}" for kind, n in kinds.items()) + f"; {info['new_files']} new",
            ),
            ("units done", info["done"], "in the store with this content and these parameters"),
            ("units pending", info["pending"], "a run would ingest these now"),
            ("failed", info["failed"], "files and units that failed before; retried with ingest --retry-failed"),
            ("ignored", info["ignored"], "not capture files (text, unknown formats, exported depth maps)"),
        ]
    if info["interrupted_runs"]:
        rows.append(
            (
                "interrupted runs",
                len(info["interrupted_runs"]),
                "committed by the next ingest: " + ", ".join(info["interrupted_runs"]),
            )
        )
    print_rows(["what", "count", "detail"], rows, fmt, title=f"store {info['store']}", right_align=("count",))


@commands.command(examples=EXAMPLES["sql"])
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

    from piv3etl.store.query import connect, reserved_columns_in, tables_in

    root = locate_store(store, storage_option)
    try:
        con = connect(root, as_of=as_of, only=tables_in(query))
        result = con.execute(query)
    except Piv3Error as exc:
        _fail(str(exc))
    except duckdb.ParserException as exc:
        reserved = reserved_columns_in(con, query)
        hint = "".join(
            f'\nhint: {name} is a reserved word in SQL; as a column name write it quoted: "{name}"' for name in reserved
        )
        _fail(f"query failed: {exc}{hint}")
    except duckdb.Error as exc:
        _fail(f"query failed: {exc}")
    columns = [d[0] for d in result.description]
    rows = result.fetchall()
    shown = rows if fmt != "table" else rows[:max_rows]
    print_rows(columns, shown, fmt)
    if len(rows) > len(shown):
        console.print(f"({len(rows) - max_rows} more rows; use --max-rows or --format csv)")


@commands.command(examples=EXAMPLES["migrate"])
def migrate(store: Path = store_argument("Store written by an older piv3etl (Parquet part files).")) -> None:
    """Convert the store's manifests into Delta tables in place (idempotent; rerun it after any interruption)."""
    from piv3etl.store.migrate import migrate_store

    with console.status("migrating"):
        report = migrate_store(store)
    if report.already:
        out.print(f"{report.store}: manifests are Delta tables already; nothing to do")
        return
    rows = ", ".join(f"{n} {t}" for t, n in report.rows.items() if n)
    out.print(
        f"{report.store}: migrated ({rows or 'tables already converted'}); "
        f"{report.removed_parts} old part file(s) removed"
    )


@commands.command(examples=EXAMPLES["maintain"])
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

    root = locate_store(store, storage_option)
    with console.status("maintaining"):
        report = maintain_store(root, vacuum_hours=vacuum_hours, grace_hours=grace_hours, wait_s=wait)
    out.print(
        f"compacted {sum(report.files_compacted.values())} file(s), vacuumed "
        f"{sum(report.files_vacuumed.values())} file(s), removed {len(report.orphan_groups)} orphaned "
        "array group(s)"
    )
