"""DuckDB over the manifests: every table is a view by its own name (empty tables keep their schema)."""

from __future__ import annotations

import os
from pathlib import Path

import duckdb

from piv3etl.store.manifest import Manifests, require_store
from piv3etl.store.schema import SUMMARY_TABLES, TABLES, empty_table, replace_key


def connect(store: str | os.PathLike) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with one view per manifest table (``schema.TABLES``) and per statistics
    summary of the last ``piv3etl stats`` run (``schema.SUMMARY_TABLES``, empty before the first)."""
    root = require_store(store)
    manifests = Manifests(Path(root) / "manifests")
    con = duckdb.connect(":memory:")
    for table in TABLES:
        files = [str(p) for p in manifests.part_files(table)]
        if files:
            listed = ", ".join("'" + f.replace("'", "''") + "'" for f in files)  # DDL takes no parameters
            source = f"read_parquet([{listed}], union_by_name = true, filename = '_part')"
            key = replace_key(table)
            if key:  # rewritten rows: the newest run's row per key (part files are named by run id)
                keys = ", ".join(key)
                con.execute(f"CREATE VIEW {table} AS SELECT * EXCLUDE (_part) FROM {source} "
                            f"QUALIFY row_number() OVER (PARTITION BY {keys} ORDER BY _part DESC) = 1")
            else:
                con.execute(f"CREATE VIEW {table} AS SELECT * EXCLUDE (_part) FROM {source}")
        else:
            con.register(f"_{table}_empty", empty_table(table))
            con.execute(f"CREATE VIEW {table} AS SELECT * FROM _{table}_empty")
    for table in SUMMARY_TABLES:
        path = Path(root) / "stats" / f"{table}.parquet"
        if path.exists():
            quoted = str(path).replace("'", "''")
            con.execute(f"CREATE VIEW {table} AS SELECT * FROM read_parquet('{quoted}')")
        else:
            con.register(f"_{table}_empty", empty_table(table))
            con.execute(f"CREATE VIEW {table} AS SELECT * FROM _{table}_empty")
    return con
