"""What the command line writes into a file or a pipe (issue 41): the CLI runs as a child process with stdout and
stderr redirected to files, as ``piv3etl sql STORE QUERY > f`` does, at the 80 columns rich assumes there."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import pytest

from piv3etl.store.lock import StoreLease
from piv3etl.store.schema import TABLES

CLI = [sys.executable, "-m", "piv3etl.cli"]
ENV = {**os.environ, "COLUMNS": "80", "TERM": "xterm-256color"}  # a narrow terminal's settings, stdout a file


def piped(
    tmp_path: Path, *args: str, program: list[str] = CLI, env: dict[str, str] | None = None
) -> tuple[int, str, str]:
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with out.open("w") as o, err.open("w") as e:
        rc = subprocess.run([*program, *args], stdout=o, stderr=e, env={**ENV, **(env or {})}, timeout=300).returncode
    return rc, out.read_text(), err.read_text()


def test_a_piped_table_is_one_line_per_row_and_keeps_every_value_whole(small_store, tmp_path):
    rc, table, err = piped(tmp_path, "sql", str(small_store), "SELECT * FROM alignment ORDER BY camera")
    assert rc == 0, err
    rc, as_csv, err = piped(
        tmp_path, "sql", str(small_store), "SELECT * FROM alignment ORDER BY camera", "--format", "csv"
    )
    records = list(csv.reader(io.StringIO(as_csv)))
    header, rows = records[0], records[1:]
    lines = table.splitlines()
    assert len(header) > 20 and len(rows) >= 2
    assert len(lines) == 1 + len(rows)  # no wrapped header, no folded cell, no box lines
    assert lines[0].split() == header
    assert not any(ch in table for ch in "│┃━─\x1b")
    for line, row in zip(lines[1:], rows, strict=True):
        assert row[header.index("run_id")] in line  # a run id can be copied from the table into --as-of
        assert row[header.index("alignment_key")] in line


def test_csv_json_and_jsonl_write_json_cells_iso_times_and_full_precision(small_store, tmp_path):
    query = (
        "SELECT run_id, started_at, [1.5, 2.0] AS xs, {'a': 1, 'b': [true]} AS s, 1 / 3 AS third, NULL AS nothing "
        "FROM runs ORDER BY started_at LIMIT 1"
    )
    rc, text, err = piped(tmp_path, "sql", str(small_store), query, "--format", "csv")
    assert rc == 0, err
    (row,) = list(csv.DictReader(io.StringIO(text)))
    assert json.loads(row["xs"]) == [1.5, 2.0] and json.loads(row["s"]) == {"a": 1, "b": [True]}
    assert "T" in row["started_at"] and datetime.fromisoformat(row["started_at"])
    assert float(row["third"]) == 1 / 3 and row["nothing"] == ""
    rc, text, err = piped(tmp_path, "sql", str(small_store), query, "--format", "json")
    (doc,) = json.loads(text)
    assert doc["xs"] == [1.5, 2.0] and doc["third"] == 1 / 3 and doc["nothing"] is None
    assert datetime.fromisoformat(doc["started_at"]) and "T" in doc["started_at"]
    rc, text, err = piped(tmp_path, "sql", str(small_store), "SELECT run_id, kind FROM runs", "--format", "jsonl")
    assert rc == 0 and all(set(json.loads(line)) == {"run_id", "kind"} for line in text.splitlines())
    rc, text, err = piped(tmp_path, "sql", str(small_store), query)
    assert "0.333333 " in text.splitlines()[1] + " "  # a table shows 6 significant digits


def test_every_command_that_prints_rows_takes_the_same_formats(small_store, small_capture, tmp_path):
    rc, text, err = piped(tmp_path, "status", str(small_store), str(small_capture), "--format", "csv")
    assert rc == 0, err
    rows = {r["what"]: r for r in csv.DictReader(io.StringIO(text))}
    assert {f"table {t}" for t in TABLES} <= set(rows)  # every table, not five of them
    rc, text, err = piped(tmp_path, "status", str(small_store), str(small_capture), "--format", "json")
    info = json.loads(text)
    assert sum(info["files_by_kind"].values()) == info["files"] and set(info["rows"]) == set(TABLES)
    out = tmp_path / "export"
    rc, text, err = piped(tmp_path, "export", str(small_store), str(out), "--format", "jsonl")
    assert rc == 0, err
    written = [json.loads(line) for line in text.splitlines()]
    assert written and all(set(w) == {"folder", "files"} for w in written) and err.strip() == ""  # no bar piped


def test_messages_on_stderr_stay_one_line_when_piped(tmp_path):
    missing = tmp_path / ("a-store-path-long-enough-to-wrap-at-eighty-columns-" * 2) / "store"
    rc, out, err = piped(tmp_path, "verify", str(missing))
    assert rc == 2 and out == "" and len(err.splitlines()) == 1 and str(missing) in err


def test_a_reserved_word_used_as_a_column_is_named_with_its_quoting(small_store, tmp_path):
    rc, out, err = piped(tmp_path, "sql", str(small_store), "SELECT left, right FROM calibration")
    assert rc == 1 and "left is a reserved word" in err and '"left"' in err and '"right"' in err
    rc, out, err = piped(tmp_path, "sql", str(small_store), 'SELECT "left" FROM calibration', "--format", "json")
    assert rc == 0 and len(json.loads(out)[0]["left"]) == 9


@pytest.mark.parametrize("command", ["ingest", "stats", "register"])
def test_a_store_in_use_is_refused_before_any_orchestration_starts(small_store, small_capture, tmp_path, command):
    """Issue 41: a second run on a store in use exited 4 only after starting Dask and Prefect (32 s). The lease is
    now checked first: exit 4, one line naming the holder, and Prefect, Dask and distributed never imported."""
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    imported = tmp_path / "imported.json"
    program = [
        sys.executable,
        "-c",
        "import atexit, json, os, sys; atexit.register(lambda: open(os.environ['IMPORTED'], 'w').write("
        "json.dumps(sorted(m for m in ('prefect', 'dask', 'distributed', 'flows') if m in sys.modules)))); "
        "sys.argv[0] = 'piv3etl'; "
        "from piv3etl.cli import app; app()",
    ]
    args = {"ingest": [str(store), str(small_capture), "--no-clip-limits"], "stats": [str(store), "--no-detect"]}
    with StoreLease(store, "20261225T000000Z-holder"):
        rc, out, err = piped(
            tmp_path, command, *args.get(command, [str(store)]), program=program, env={"IMPORTED": str(imported)}
        )
    assert rc == 4, err
    assert len(err.splitlines()) == 1 and "in use by run 20261225T000000Z-holder" in err and "--wait" in err
    assert json.loads(imported.read_text()) == []
