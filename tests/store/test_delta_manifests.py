"""Manifests are Delta tables: every reader sees the same live rows, versions give lineage, commits are atomic
per table and idempotent per run, and bad tables get a message that names them."""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import threading
from datetime import UTC, datetime
from pathlib import Path

import deltalake
import duckdb
import numpy as np
import pandas as pd
import polars as pl
import pyarrow as pa
import pytest

from piv3etl.config import IngestConfig, RegisterConfig
from piv3etl.errors import SchemaError, StoreLayoutError
from piv3etl.ingest.run import ingest_in_process
from piv3etl.register.run import register_in_process
from piv3etl.store.delta import DeltaTables
from piv3etl.store.manifest import Manifests
from piv3etl.store.query import connect, extension_file
from piv3etl.store.schema import TABLES, added_columns, arrow_schema, to_table
from piv3etl.store.session import StoreSession
from piv3etl.store.verify import verify_store
from piv3etl.store.zarr_store import ArrayStore
from tests.conftest import SMALL_INGEST

REALIGNED = {"align": {**SMALL_INGEST["align"], "offsets": {"set01": {"p20": 0.1}}}}
PAIRS = [["zed", "canon"], ["canon", "zed"]]


def _value(v):
    """One representation per value whatever the reader: ISO UTC times, tuples for lists, None for NaN/NaT, and
    whole floats as ints (pandas holds a nullable integer column as float64)."""
    if v is pd.NaT or (isinstance(v, float) and math.isnan(v)):
        return None
    if isinstance(v, float) and v.is_integer():
        return int(v)
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return tuple(_value(x) for x in v)
    if hasattr(v, "to_pydatetime"):
        v = v.to_pydatetime()
    if isinstance(v, datetime):
        return (v.astimezone(UTC) if v.tzinfo else v).isoformat()
    if hasattr(v, "item"):
        return v.item()
    return v


def _rows(records: list[dict]) -> list[tuple]:
    return sorted(tuple((k, repr(_value(r[k]))) for k in sorted(r)) for r in records)


def _readers(store: Path, table: str) -> dict[str, list[tuple]]:
    path = str(store / "manifests" / table)
    con = duckdb.connect()
    con.execute(f"LOAD '{extension_file('delta')}'")
    scan = con.execute(f"SELECT * FROM delta_scan('{path}')").arrow().read_all()
    ours = connect(store).execute(f"SELECT * FROM {table}").arrow().read_all()
    pandas = deltalake.DeltaTable(path).to_pandas(engine="datafusion")
    return {
        "duckdb delta_scan": _rows(scan.to_pylist()),
        "deltalake → pandas": _rows(pandas.to_dict("records")),
        "polars.read_delta": _rows(pl.read_delta(path).to_dicts()),
        "piv3etl sql": _rows(ours.to_pylist()),
        "Manifests.read": _rows(Manifests(store / "manifests").read(table).to_pylist()),
    }


@contextlib.contextmanager
def dies_before_committing(victim: str):
    """The process "dies" (KeyboardInterrupt, like a kill) when its commit reaches table ``victim``: the tables
    before it in COMMIT_ORDER are committed, the rest not."""
    real_commit = DeltaTables.commit

    def commit(self, table, data, run_id):
        if table == victim:
            raise KeyboardInterrupt("killed between two tables' commits")
        return real_commit(self, table, data, run_id)

    DeltaTables.commit = commit
    try:
        yield
    finally:
        DeltaTables.commit = real_commit


@pytest.fixture(scope="module")
def lived_store(small_store, small_capture, tmp_path_factory):
    """A store that went through ingest, a re-alignment, a registration, a re-registration with other
    parameters and a crash between two tables' commits that the next run rolled forward."""
    store = tmp_path_factory.mktemp("lived") / "store"
    shutil.copytree(small_store, store)
    first = Manifests(store / "manifests").read("runs").column("run_id").to_pylist()
    realigned = ingest_in_process(small_capture, store, IngestConfig.from_dict(REALIGNED))
    register_in_process(store, RegisterConfig.from_dict({"pairs": PAIRS}))
    # Crash: the re-registration commits registration, then dies before its runs row.
    with dies_before_committing("runs"), pytest.raises(KeyboardInterrupt):
        register_in_process(store, RegisterConfig.from_dict({"pairs": PAIRS, "ecc": False}))
    pending = Manifests(store / "manifests").pending_runs()
    # The next run (an unchanged ingest) recovers the dead run: finishes its commit, adds nothing twice.
    ingest_in_process(small_capture, store, IngestConfig.from_dict(REALIGNED))
    return {"store": store, "first_run": first[0], "realign_run": realigned["run_id"], "crashed": pending}


@pytest.mark.slow
def test_every_reader_returns_the_same_live_rows(lived_store):
    store = lived_store["store"]
    for table in TABLES:
        seen = _readers(store, table)
        reference = seen.pop("Manifests.read")
        for reader, rows in seen.items():
            assert rows == reference, f"{table}: {reader} disagrees"


def test_superseded_rows_are_not_visible(lived_store):
    store = lived_store["store"]
    con = connect(store)
    arrays = ArrayStore(store)
    videos = con.execute('SELECT "array", frame_count FROM videos').fetchall()
    stored = sum(arrays.open_array(a).shape[0] for a, _ in videos)
    assert con.execute("SELECT count(*) FROM frames").fetchone()[0] == stored == sum(n for _, n in videos)
    assert con.execute("SELECT count(*) FROM alignment").fetchone()[0] == len(videos)
    pairs = con.execute(
        "SELECT count(*), count(DISTINCT (scene, index, media, camera_from, camera_to)) FROM registration"
    ).fetchone()
    assert pairs[0] == pairs[1] > 0
    # The plain Parquet glob still reads superseded files: that is why readers must go through Delta.
    glob = duckdb.sql(f"SELECT count(*) FROM read_parquet('{store}/manifests/frames/*.parquet')").fetchone()[0]
    assert glob > stored
    assert verify_store(store).ok, verify_store(store).problems


def test_the_crashed_run_was_rolled_forward_once(lived_store):
    store = lived_store["store"]
    assert len(lived_store["crashed"]) == 1
    m = Manifests(store / "manifests")
    assert not m.pending_runs()
    history = [
        c.get("piv3etl.run_id") for c in deltalake.DeltaTable(str(store / "manifests" / "registration")).history()
    ]
    crashed = lived_store["crashed"][0]
    assert history.count(crashed) == 1, "the dead run's registration was committed exactly once"
    ecc = {r["ecc_refined"] for r in m.read("registration").to_pylist()}
    assert ecc == {False}, "the re-registration (ecc off) replaced every pair's row"


def test_as_of_an_earlier_run_returns_the_store_as_it_left_it(lived_store):
    store = lived_store["store"]
    query = "SELECT camera, offset_frames FROM alignment ORDER BY camera"
    before = dict(connect(store, as_of=lived_store["first_run"]).execute(query).fetchall())
    now = dict(connect(store).execute(query).fetchall())
    assert before.keys() == now.keys() and before["canon"] == now["canon"]
    assert before["p20"] != pytest.approx(now["p20"]), "the re-alignment moved the P20"
    assert dict(connect(store, as_of=lived_store["realign_run"]).execute(query).fetchall()) == now
    first_runs = connect(store, as_of=lived_store["first_run"]).execute("SELECT run_id FROM runs").fetchall()
    assert first_runs == [(lived_store["first_run"],)]
    with pytest.raises(Exception, match="no run 'nope'"):
        connect(store, as_of="nope")


def test_every_run_records_the_versions_it_left(lived_store):
    store = lived_store["store"]
    runs = Manifests(store / "manifests").read("runs").to_pylist()
    kinds = sorted(r["kind"] for r in runs)
    assert kinds == ["ingest", "ingest", "ingest", "register"], "the crashed register run has no runs row"
    for run in runs:
        versions = json.loads(run["table_versions"])
        assert set(versions) == set(TABLES)
        at = deltalake.DeltaTable(str(store / "manifests" / "runs"), version=versions["runs"]).to_pyarrow_table(
            engine="datafusion"
        )
        assert run["run_id"] in at.column("run_id").to_pylist(), "the runs row is in the version it names"


def test_an_unchanged_rerun_commits_only_its_runs_row(small_store, small_capture, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    m = Manifests(store / "manifests")
    before, files = m.versions(), sorted((store / "data.zarr").rglob("*"))
    summary = ingest_in_process(small_capture, store, IngestConfig.from_dict(SMALL_INGEST))
    after = m.versions()
    assert summary["counts"]["units"] == 0
    assert {t: after[t] - before[t] for t in TABLES if after[t] != before[t]} == {"runs": 1}
    assert sorted((store / "data.zarr").rglob("*")) == files, "no array file written"


def _failure_row(path: str) -> dict:
    """One `failures` row of run r1: the smallest table to commit."""
    return {
        "path": path,
        "sha256": None,
        "stage": "inspect",
        "error_type": "E",
        "message": "m",
        "cache_key": None,
        "run_id": "r1",
        "failed_at": datetime(2026, 1, 1, tzinfo=UTC),
    }


def test_a_commit_is_idempotent_under_concurrent_writers(tmp_path):
    tables = DeltaTables(tmp_path)
    rows = to_table("failures", [_failure_row(f"f{i}") for i in range(3)])
    tables.create("failures")
    barrier, results = threading.Barrier(4), []

    def commit():
        barrier.wait()
        results.append(tables.commit("failures", rows, "r1"))

    threads = [threading.Thread(target=commit) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results, key=lambda v: v is None)[0] == 1 and results.count(None) == 3
    assert tables.read("failures").num_rows == 3, "the same run's rows once, however many writers tried"


def test_a_table_whose_creation_was_cut_off_is_created_by_the_next_job(tmp_path):
    # What a process killed inside DeltaTable.create leaves (the migrate kill test found it): the log folder,
    # no version 0. Before, every later job stopped on "not a Delta table ... restore it from a backup".
    m = Manifests(tmp_path)
    (tmp_path / "failures" / "_delta_log").mkdir(parents=True)
    assert not m.tables.exists("failures")
    assert m.read("failures").num_rows == 0
    m.stage_unit("r1", "u", {"failures": [_failure_row("f")]})
    m.commit_pending("r1")
    assert [r["path"] for r in m.read("failures").to_pylist()] == ["f"]
    assert Manifests(tmp_path).tables.exists("failures"), "a table with a version is found by a new reader"


def test_a_merge_keeps_one_row_per_key_and_a_predicate_overwrite_is_not_needed(tmp_path):
    m = Manifests(tmp_path)
    frame = lambda i, aligned, run: {  # noqa: E731
        "scene": "s",
        "camera": "canon",
        "source_path": "v.mov",
        "frame_index": i,
        "pts_s": i / 30,
        "array": "a",
        "array_index": i,
        "aligned_index": aligned,
        "flags": [],
        "dropped_before": 0,
        "checksum": "0",
        "motion_x": None,
        "motion_y": None,
        "cache_key": "k",
        "run_id": run,
    }
    m.stage_unit("r1", "u", {"frames": [frame(i, None, "r1") for i in range(5)]})
    m.commit_pending("r1")
    m.stage_unit("r2", "u", {"frames": [frame(i, i + 1, "r2") for i in range(2, 7)]})
    m.commit_pending("r2")
    got = sorted((r["frame_index"], r["aligned_index"], r["run_id"]) for r in m.read("frames").to_pylist())
    assert got == [(0, None, "r1"), (1, None, "r1"), *((i, i + 1, "r2") for i in range(2, 7))]


def test_a_folder_that_is_not_a_delta_table_is_named(small_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    log = store / "manifests" / "images" / "_delta_log"
    for f in log.iterdir():
        f.write_text("not json\n")
    with pytest.raises(StoreLayoutError, match=r"manifests/images"):
        Manifests(store / "manifests").read("images")
    report = verify_store(store)
    assert not report.ok and any("images" in p for p in report.problems)


def test_a_table_with_another_schema_is_named_by_verify_and_readers(small_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    path = store / "manifests" / "alignment"
    deltalake.write_deltalake(str(path), pa.table({"scene": ["x"]}), mode="overwrite", schema_mode="overwrite")
    report = verify_store(store)
    assert any("alignment: column 'offset_frames' missing" in p for p in report.problems), report.problems
    with pytest.raises(SchemaError, match="alignment"):
        Manifests(store / "manifests").read("alignment")


def test_staged_rows_stay_invisible_until_the_commit(small_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    with StoreSession(store, "r-staging") as session:
        session.stage(
            "u",
            {
                "failures": [
                    {
                        "path": "x",
                        "sha256": None,
                        "stage": "inspect",
                        "error_type": "E",
                        "message": "m",
                        "cache_key": None,
                        "run_id": "r-staging",
                        "failed_at": datetime(2026, 1, 1, tzinfo=UTC),
                    }
                ]
            },
        )
        assert connect(store).execute("SELECT count(*) FROM failures WHERE path = 'x'").fetchone()[0] == 0
        assert not np.isin(["x"], pl.read_delta(str(store / "manifests" / "failures"))["path"].to_list()).any()
    # The session closed without a commit (as if the job died): the next session commits the staged rows.
    with StoreSession(store, "r-next") as session:
        assert session.recovered == ["r-staging"]
    assert connect(store).execute("SELECT count(*) FROM failures WHERE path = 'x'").fetchone()[0] == 1


@pytest.mark.slow
def test_a_crash_during_the_commit_loses_none_of_the_jobs_rows(small_store, small_capture, tmp_path):
    """The job's own rows (new inputs, planning failures) are staged before the commit: a crash between two
    tables leaves them to the next run, like the units' rows."""
    store, capture = tmp_path / "store", tmp_path / "capture"
    shutil.copytree(small_store, store)
    shutil.copytree(small_capture, capture)
    new = capture / "IMAGE_DATA" / "Compressed" / "Canon" / "Canon_000777.JPG"
    shutil.copy(next((capture / "IMAGE_DATA" / "Compressed" / "Canon").glob("Canon_000001.*")), new)
    with dies_before_committing("inputs"), pytest.raises(KeyboardInterrupt):
        ingest_in_process(capture, store, IngestConfig.from_dict(SMALL_INGEST))
    con = connect(store)
    assert con.execute("SELECT count(*) FROM images WHERE source_path LIKE '%000777%'").fetchone()[0] == 1
    assert con.execute("SELECT count(*) FROM inputs WHERE path LIKE '%000777%'").fetchone()[0] == 0, "not yet"
    with StoreSession(store, "next") as session:
        assert len(session.recovered) == 1
    assert connect(store).execute("SELECT count(*) FROM inputs WHERE path LIKE '%000777%'").fetchone()[0] == 1
    assert verify_store(store).ok


def test_status_shows_every_tables_delta_version(lived_store):
    import subprocess
    import sys

    store = lived_store["store"]
    done = subprocess.run(
        [sys.executable, "-m", "piv3etl.cli", "status", str(store), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["table_versions"] == Manifests(store / "manifests").versions()


def _registration(scene: str, run_id: str, uncertainty: float | None) -> dict:
    return {
        "scene": scene,
        "index": 0,
        "media": "image",
        "camera_from": "p20",
        "camera_to": "canon",
        "array_from": f"images/{scene}/p20",
        "array_to": f"images/{scene}/canon",
        "frame_from": None,
        "frame_to": None,
        "width_from": 8,
        "height_from": 6,
        "width_to": 8,
        "height_to": 6,
        "homography": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
        "matches": 50,
        "inliers": 40,
        "reprojection_px": 0.4,
        "overlap": 1.0,
        "photometric": 0.99,
        "scale": 1.0,
        "parallax_fraction": 0.0,
        "ecc_refined": True,
        "status": "ok",
        "reason": None,
        "register_key": "0" * 64,
        "run_id": run_id,
        "uncertainty_px": uncertainty,
        "feature_uncertainty_px": uncertainty,
        "ecc_uncertainty_px": uncertainty,
    }


def test_a_table_written_before_a_column_was_added_gains_it_on_the_next_commit(tmp_path):
    """Additive schema evolution (registration v1 → v2): an old table reads with nulls and verifies; the next
    commit adds the columns in a commit of their own; old versions still read, with nulls."""
    old = arrow_schema("registration", 1)
    assert set(arrow_schema("registration").names) - set(old.names) == set(added_columns("registration"))
    path = tmp_path / "registration"
    deltalake.DeltaTable.create(str(path), schema=old)
    first = _registration("000001", "r1", None)
    deltalake.write_deltalake(
        str(path), pa.Table.from_pylist([{k: first[k] for k in old.names}], schema=old), mode="append"
    )
    tables = DeltaTables(tmp_path)
    assert tables.schema_problems("registration") == []
    assert tables.read("registration").column("uncertainty_px").to_pylist() == [None]
    before = tables.version("registration")
    version = tables.commit("registration", to_table("registration", [_registration("000002", "r2", 0.07)]), "r2")
    assert version == before + 2, "one commit adds the columns, one the rows"
    assert set(added_columns("registration")) <= set(deltalake.DeltaTable(str(path)).schema().to_arrow().names)
    got = {r["scene"]: r["uncertainty_px"] for r in tables.read("registration").to_pylist()}
    assert got == {"000001": None, "000002": 0.07}
    assert tables.read("registration", version=before).column("ecc_uncertainty_px").to_pylist() == [None]
    con = duckdb.connect()
    con.execute(f"LOAD '{extension_file('delta')}'")
    assert sorted(con.execute(f"SELECT scene, uncertainty_px FROM delta_scan('{path}')").fetchall()) == [
        ("000001", None),
        ("000002", 0.07),
    ], "another Delta reader sees the same rows"
