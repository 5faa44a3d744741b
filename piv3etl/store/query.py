"""DuckDB over the manifests: every table is a view by its own name over ``delta_scan`` of its Delta table.

DuckDB's ``delta`` extension is loaded from the ``duckdb-extension-delta`` package's own file, never downloaded
(``INSTALL delta`` would try the network); for an ``s3://`` store ``httpfs`` comes the same way, with an S3 secret
made from the store's own settings (``piv3etl.store.credentials``). The views read a table's current version, or
— ``as_of`` a run — the
versions that run recorded in ``runs.table_versions``: the store exactly as that run left it.
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import duckdb

from piv3etl.errors import StoreError
from piv3etl.store.manifest import Manifests, require_store
from piv3etl.store.schema import SUMMARY_TABLES, TABLES, empty_table


@functools.cache
def extension_file(name: str) -> Path:
    """The extension binary shipped in the ``duckdb-extension-<name>`` package for this DuckDB version."""
    try:
        module = __import__(f"duckdb_extension_{name}")
    except ImportError as exc:
        raise StoreError(
            f"the DuckDB {name} extension is not installed; pip install duckdb-extension-{name}=={duckdb.__version__}"
        ) from exc
    found = sorted(Path(str(module.__file__)).parent.glob(f"extensions/v{duckdb.__version__}/{name}.duckdb_extension"))
    if not found:
        raise StoreError(
            f"duckdb-extension-{name} has no build for DuckDB {duckdb.__version__}; install the "
            f"matching version (pip install duckdb-extension-{name}=={duckdb.__version__})"
        )
    return found[0]


def load_extension(con: duckdb.DuckDBPyConnection, name: str) -> None:
    con.execute(f"LOAD '{_quote(str(extension_file(name)))}'")


def _quote(text: str) -> str:
    return text.replace("'", "''")  # DDL takes no parameters


def tables_in(query: str) -> list[str] | None:
    """The manifest and summary tables a query names (None: it may look at all of them, e.g. SHOW TABLES)."""
    if re.search(r"\b(show|describe|information_schema|duckdb_\w+|pragma)\b", query, re.I):
        return None
    named = [t for t in (*TABLES, *SUMMARY_TABLES) if re.search(rf"\b{t}\b", query, re.I)]
    return named or None


def connect(
    store: str | os.PathLike[str], *, as_of: str | None = None, only: list[str] | None = None
) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with one view per manifest table (``schema.TABLES``) and per statistics
    summary of the last ``piv3etl stats`` run (``schema.SUMMARY_TABLES``, empty before the first).

    ``as_of``: a run id; the manifest views then read the table versions that run recorded. ``only``: create just
    these views (each binds its table's Delta log, ~10 ms; ``tables_in(query)`` names what a query needs)."""
    root = require_store(store)
    manifests = Manifests(root / "manifests")
    versions = manifests.versions_as_of(as_of) if as_of else {}
    con = duckdb.connect(":memory:")
    secret = root.duckdb_secret()
    if secret is not None:  # object storage
        load_extension(con, "httpfs")
        con.execute(secret)
    load_extension(con, "delta")
    wanted = set(only) if only else None
    for table in TABLES:
        if wanted is not None and table not in wanted:
            continue
        if manifests.tables.exists(table) and (not as_of or table in versions):
            version = f", version => {int(versions[table])}" if as_of else ""
            path = _quote(manifests.tables.uri(table))
            con.execute(f"CREATE VIEW {table} AS SELECT * FROM delta_scan('{path}'{version})")
        else:
            _empty_view(con, table)
    for table in SUMMARY_TABLES:
        if wanted is not None and table not in wanted:
            continue
        summary = root / "stats" / f"{table}.parquet"
        if not as_of and summary.exists():
            con.execute(f"CREATE VIEW {table} AS SELECT * FROM read_parquet('{_quote(summary.url)}')")
        else:  # summaries are rebuilt whole by each stats run and have no history: empty as of an older run
            _empty_view(con, table)
    return con


def _empty_view(con: duckdb.DuckDBPyConnection, table: str) -> None:
    con.register(f"_{table}_empty", empty_table(table))
    con.execute(f"CREATE VIEW {table} AS SELECT * FROM _{table}_empty")


_WORD = re.compile(r"\"[^\"]*\"|'[^']*'|\b([A-Za-z_][A-Za-z0-9_]*)\b")


def reserved_columns_in(con: duckdb.DuckDBPyConnection, query: str) -> list[str]:
    """Column names of the store's views that ``query`` writes unquoted although SQL reserves them as column
    names (``left``, ``right``, ``array``, ...): DuckDB reports only a bare syntax error for those."""
    words = {m.group(1).lower() for m in _WORD.finditer(query) if m.group(1)}
    if not words:
        return []
    rows = con.execute(
        "SELECT DISTINCT lower(c.column_name) FROM duckdb_columns() c JOIN duckdb_keywords() k "
        "ON lower(c.column_name) = k.keyword_name WHERE k.keyword_category IN ('reserved', 'type_function') ORDER BY 1"
    ).fetchall()
    return [name for (name,) in rows if name in words]
