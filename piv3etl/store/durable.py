"""fsync helpers: a rename is atomic, but only what was flushed before it survives a power loss."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """Flush every file under ``root``, then every directory bottom-up (so their entries are durable too)."""
    dirs = []
    for dirpath, _, filenames in os.walk(root):
        dirs.append(Path(dirpath))
        for name in filenames:
            fd = os.open(Path(dirpath) / name, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    for d in reversed(dirs):
        fsync_dir(d)


def write_parquet_atomic(table: Any, path: Any, *, row_group_rows: int = 65_536) -> None:
    """Write a whole Parquet file (a local path or a ``Location``) so that readers see the old file or the new
    one, never a partial one: one object put (a temporary file and a rename on a local disk)."""
    import io

    import pyarrow.parquet as pq

    from piv3etl.store.location import as_location

    sink = io.BytesIO()
    pq.write_table(table, sink, row_group_size=row_group_rows, compression="zstd")
    as_location(path).write_bytes(sink.getvalue())
