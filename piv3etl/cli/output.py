"""Rows as a table, CSV, JSON or JSON Lines: the one way every command prints rows, on a terminal or into a pipe.

On a terminal a table fits the window (long cells fold) and floats show 6 significant digits. Into a file or a
pipe nothing is ever wrapped or cut: the same columns, aligned with spaces, no box drawing, one line per row, so a
run id can be copied into ``--as-of`` and ``grep``/``awk`` see whole rows. CSV and JSON keep full precision; a
list or struct in a CSV cell is JSON, timestamps are ISO 8601 everywhere, SQL NULL is an empty CSV cell and
``null`` in JSON.
"""

from __future__ import annotations

import csv
import datetime as dt
import decimal
import json
import math
import uuid
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from rich.table import Table
from rich.text import Text

from piv3etl.cli.common import FORMATS, out


def json_value(value: Any) -> Any:
    """``value`` as what ``json.dumps`` writes faithfully: ISO 8601 for times, lists for arrays, ``None`` for
    NaN and infinity (JSON has neither), text for the rest DuckDB and pyarrow return."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dt.datetime | dt.date | dt.time):
        return value.isoformat()
    if isinstance(value, dt.timedelta):
        return value.total_seconds()
    if isinstance(value, decimal.Decimal):
        return float(value)
    if isinstance(value, Mapping):
        return {str(k): json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_value(v) for v in value]
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    if isinstance(value, uuid.UUID):
        return str(value)
    item = getattr(value, "item", None)  # numpy scalars
    if callable(item):
        return json_value(item())
    tolist = getattr(value, "tolist", None)  # numpy arrays
    if callable(tolist):
        return json_value(tolist())
    return str(value)


def dumps(document: Any) -> str:
    """One JSON document with the conversions of ``json_value`` (for commands that print one object)."""
    return json.dumps(json_value(document), ensure_ascii=False)


def _text_cell(value: Any, *, short_floats: bool) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}" if short_floats else repr(value)
    if isinstance(value, str):
        return value
    if isinstance(value, int):
        return str(value)
    converted = json_value(value)
    if isinstance(converted, dict | list):
        return json.dumps(converted, ensure_ascii=False, separators=(",", ":"))
    if isinstance(converted, float) or converted is None:
        return _text_cell(converted, short_floats=short_floats)
    return str(converted)


def print_rows(
    columns: Sequence[str],
    rows: Iterable[Sequence[Any]],
    fmt: str = "table",
    *,
    title: str | None = None,
    right_align: Sequence[str] = (),
) -> None:
    """Print ``rows`` (sequences in the order of ``columns``) to stdout as ``fmt``, one of ``FORMATS``.

    ``title`` heads a table (as its caption on a terminal, a ``# title`` line when piped); CSV and JSON carry
    only the rows. ``right_align``: columns to right-align in a table (counts)."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
    rows = list(rows)
    stream = out.file
    if fmt == "csv":
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows([_text_cell(v, short_floats=False) for v in r] for r in rows)
    elif fmt == "json":
        stream.write(dumps([dict(zip(columns, r, strict=True)) for r in rows]) + "\n")
    elif fmt == "jsonl":
        for r in rows:
            stream.write(dumps(dict(zip(columns, r, strict=True))) + "\n")
    elif out.is_terminal:
        table = Table(title=Text(title) if title else None)
        for c in columns:
            table.add_column(Text(c), overflow="fold", justify="right" if c in right_align else "left")
        for r in rows:  # Text: a value's [brackets] are data, not rich markup
            table.add_row(*(Text(_text_cell(v, short_floats=True)) for v in r))
        out.print(table)
    else:
        _write_aligned(stream, columns, rows, title, right_align)
    stream.flush()


def _write_aligned(
    stream: Any, columns: Sequence[str], rows: list[Sequence[Any]], title: str | None, right_align: Sequence[str]
) -> None:
    # A cell's line breaks would split its row: they are written as \n, as DuckDB's own CLI does.
    cells = [[_text_cell(v, short_floats=True).replace("\n", "\\n") for v in r] for r in rows]
    widths = [max([len(c), *(len(r[i]) for r in cells)]) for i, c in enumerate(columns)]
    right = [c in right_align for c in columns]

    def line(values: Sequence[str]) -> str:
        parts = [v.rjust(w) if r else v.ljust(w) for v, w, r in zip(values, widths, right, strict=True)]
        return "  ".join(parts).rstrip()

    if title:
        stream.write(f"# {title}\n")
    stream.write(line(columns) + "\n")
    for r in cells:
        stream.write(line(r) + "\n")


def print_counts(title: str, counts: Mapping[str, Any], fmt: str = "table") -> None:
    """A run's counts (``what``, ``value``) as rows."""
    print_rows(["count", "value"], list(counts.items()), fmt, title=title, right_align=("value",))


def print_document(document: Any) -> None:
    """One JSON object (``status --format json``, ``calib``): indented, ISO 8601 times, never wrapped."""
    out.print_json(dumps(document))
