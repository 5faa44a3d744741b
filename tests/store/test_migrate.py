"""``piv3etl migrate``: a store written by the last part-file release (``tests/fixtures/layout1``) becomes Delta
tables in place, row for row, and survives being killed at any point."""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from piv3etl.config import IngestConfig
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.manifest import LAYOUT_FILE, Manifests, old_layout_parts
from piv3etl.store.migrate import JOURNAL, migrate_store
from piv3etl.store.query import connect
from piv3etl.store.schema import TABLES, json_schema
from piv3etl.store.verify import verify_store
from tests.conftest import SMALL_INGEST

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "layout1"
EXPECTED = json.loads((FIXTURE / "expected_rows.json").read_text())
CLI = [sys.executable, "-m", "piv3etl.cli"]


def release_digest(manifests: Manifests, table: str) -> dict:
    """What ``expected_rows.py`` computed with the old release: the rows in its (v1) columns, sorted."""
    columns = list(json_schema(table, 1)["properties"])
    rows = manifests.read(table).to_pylist()
    if table == "runs":
        rows = [r for r in rows if r["kind"] != "migrate"]
    text = sorted(json.dumps({c: r[c] for c in columns}, sort_keys=True, default=str) for r in rows)
    return {"rows": len(text), "sha256": hashlib.sha256("\n".join(text).encode()).hexdigest()}


# The sample is deterministic on one machine, not across all of them: the fixture first built on an earlier
# machine differed from this (AVX2-only) machine's capture in every video and in the blurred photo, a few hundred
# bytes each. NumPy and OpenCV pick kernels by CPU feature at run time, so the fixture is built with AVX-512 off
# (build_with_release.py) and so is the capture here (libx264, the third, is capped by the sample itself); the
# fixture below checks every byte and names the files if a machine still renders them differently. The names are
# each library's own: NumPy 2.4 groups AVX-512 as X86_V4 (the older names alone left it on, seen on an AVX-512
# machine), OpenCV spells its features with hyphens (it warned "unknown CPU feature" for AVX512_SKX and ran it).
BASELINE_CPU = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR",
    "OPENCV_CPU_DISABLE": "AVX512F,AVX512-COMMON,AVX512-SKX",
}


@pytest.fixture(scope="module")
def fixture_capture(tmp_path_factory) -> Path:
    """The capture the fixture's manifests describe, byte for byte (checked against their ``inputs`` rows)."""
    out = tmp_path_factory.mktemp("layout1-capture") / "capture"
    script = (
        "import sys; from piv3etl.sample import make_sample; "
        "make_sample(sys.argv[1], scenes=1, seed=3, video_sets=1, zed_pairs=1)"
    )
    subprocess.run(
        [sys.executable, "-c", script, str(out)],
        check=True,
        capture_output=True,
        env={**os.environ, **BASELINE_CPU},
        timeout=600,
    )
    described = pq.read_table(list((FIXTURE / "manifests" / "inputs").glob("*.parquet")), columns=["path", "sha256"])
    differ = [
        Path(p).name
        for p, sha in zip(*described.to_pydict().values())
        if (out / p).is_file() and hashlib.sha256((out / p).read_bytes()).hexdigest() != sha
    ]
    assert not differ, f"the sample rendered here differs from the fixture's capture: {differ}"
    return out


@pytest.fixture(scope="module")
def layout1_store(fixture_capture, tmp_path_factory) -> Path:
    """The fixture's manifests (two ingests, the second re-aligning the set, and a registration, all by the
    release) over the arrays today's ingest writes for the same capture (the sample is deterministic)."""
    capture = fixture_capture
    store = tmp_path_factory.mktemp("layout1") / "store"
    # with the release's codec: its frames rows carry the checksums of Zstandard-coded shards
    # and its frame tiles (~512 px; the tiles since 2026-12-25 are ~256 px): the stored files it checksummed
    release = {"rgb_codec": "blosc", "frame_tile_px": 512}
    ingest_in_process(capture, store, IngestConfig.from_dict({**SMALL_INGEST, "store": release}))
    shutil.rmtree(store / "manifests")
    shutil.copytree(FIXTURE / "manifests", store / "manifests")
    return store


def _as_released(m: Manifests, table: str) -> bool:
    """The table holds what the release wrote; a table it did not have (``cameras``) is there, empty."""
    if table not in EXPECTED:
        return m.read(table).num_rows == 0
    return release_digest(m, table) == EXPECTED[table]


@pytest.fixture
def old_store(layout1_store, tmp_path) -> Path:
    store = tmp_path / "store"
    shutil.copytree(layout1_store, store)
    return store


def test_every_command_on_an_old_store_says_run_migrate(old_store, fixture_capture, tmp_path):
    commands = [
        ["verify", old_store],
        ["status", old_store],
        ["sql", old_store, "SELECT 1"],
        ["stats", old_store, "--serial"],
        ["register", old_store, "--serial"],
        ["report", old_store],
        ["export", old_store, tmp_path / "out"],
        ["maintain", old_store],
        ["pairs", old_store, "--out", tmp_path / "pairs", "--from", "zed", "--to", "canon"],
        ["ingest", fixture_capture, "--store", old_store],
    ]
    for command in commands:
        done = subprocess.run([*CLI, *map(str, command)], capture_output=True, text=True, timeout=300)
        said = " ".join((done.stdout + done.stderr).split())
        assert done.returncode == 1, (command[0], done.returncode, said)
        assert f"piv3etl migrate {old_store}" in said, (command[0], said)
        assert "Traceback" not in said, command[0]
    assert old_layout_parts(old_store / "manifests"), "nothing was converted or removed"
    assert not (old_store / "manifests" / LAYOUT_FILE).exists()


def test_migrate_keeps_every_row_and_the_store_verifies(old_store):
    report = migrate_store(old_store)
    assert not report.already and report.removed_parts == len(list(FIXTURE.glob("manifests/*/*.parquet")))
    m = Manifests(old_store / "manifests")
    for table in TABLES:
        assert _as_released(m, table), table
    result = verify_store(old_store)
    assert result.ok, result.problems
    assert not old_layout_parts(old_store / "manifests") and not (old_store / "manifests" / JOURNAL).exists()
    # Rows replaced by the release's re-alignment stay replaced: one live frames row per stored frame.
    con = connect(old_store)
    assert (
        con.execute("SELECT count(*) FROM frames").fetchone()[0]
        == EXPECTED["frames"]["rows"]
        == con.execute("SELECT sum(frame_count) FROM videos").fetchone()[0]
    )
    runs = con.execute("SELECT kind, count(*) FROM runs GROUP BY kind ORDER BY kind").fetchall()
    assert runs == [("ingest", 2), ("migrate", 1)]
    migrate_run = con.execute("SELECT run_id FROM runs WHERE kind = 'migrate'").fetchone()[0]
    assert connect(old_store, as_of=migrate_run).execute("SELECT count(*) FROM frames").fetchone()[0] == 717
    assert migrate_store(old_store).already, "a second migrate has nothing to do"


def test_a_migrated_store_is_recognised_by_the_next_ingest(old_store, fixture_capture):
    migrate_store(old_store)
    summary = ingest_in_process(
        fixture_capture,
        old_store,
        IngestConfig.from_dict({"align": {**SMALL_INGEST["align"], "offsets": {"set01": {"p20": 0.1}}}}),
    )
    assert summary["counts"]["units"] == 0 and summary["counts"]["skipped_done"] == 7
    assert summary["counts"]["sets_aligned"] == 0, "the release's alignment with this offset is kept"


def _run_migrate(store: Path) -> subprocess.Popen:
    return subprocess.Popen([*CLI, "migrate", str(store)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _converted_tables(manifests: Path) -> int:
    """How many tables the migration has committed so far: each is created at Delta version 0, then gets its
    rows as version 1 (one commit per table, in ``COMMIT_ORDER``)."""
    return len(list(manifests.glob(f"*/_delta_log/{1:020d}.json")))


def _wait_for_progress(proc: subprocess.Popen, manifests: Path, tables: int) -> bool:
    """Poll until the migration has written its journal and converted ``tables`` tables, or has ended; True when
    that point was reached while it was still running."""
    while proc.poll() is None:
        if (manifests / JOURNAL).exists() and _converted_tables(manifests) >= tables:
            return True
        time.sleep(0.002)
    return False


def test_migrate_killed_at_any_point_finishes_on_rerun(layout1_store, tmp_path):
    """SIGKILL at points spread over a whole migration, then a rerun: every trial ends in a store that verifies
    with the release's rows. The kills are placed by the migration's own progress, not by a clock: half while it
    starts (before its journal is written: start-up, the lock), half once it has committed a random number of
    tables (the journal exists, some tables converted, the old parts still there; after the last table, the
    layout file and the removal of old parts). A machine slower or faster than usual still gets its kills inside
    the migration."""
    probe = tmp_path / "probe"
    shutil.copytree(layout1_store, probe)
    started = time.monotonic()
    proc = _run_migrate(probe)
    assert _wait_for_progress(proc, probe / "manifests", 0), "the probe migration never wrote its journal"
    before = time.monotonic() - started
    assert proc.wait(timeout=120) == 0
    tables = _converted_tables(probe / "manifests")
    print(f"migration: journal written after {before:.2f} s; {tables} tables converted")
    assert tables >= 8, "the fixture's store should convert most manifest tables"
    rng = random.Random(14)
    trials, interrupted = 12, 0
    for trial in range(trials):
        store = tmp_path / f"trial{trial}"
        shutil.copytree(layout1_store, store)
        manifests = store / "manifests"
        journal = manifests / JOURNAL
        proc = _run_migrate(store)
        if trial % 2:
            after = rng.randrange(tables + 1)  # 0: only the journal; `tables`: every table converted
            _wait_for_progress(proc, manifests, after)
            time.sleep(rng.uniform(0.0, 0.02))
        else:
            time.sleep(rng.uniform(0.3, 1.0) * before)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        if journal.exists():
            interrupted += 1  # killed mid-way: some tables converted, the old parts still there
        lock = store / ".lock"
        assert subprocess.run([*CLI, "migrate", str(store)], capture_output=True, timeout=300).returncode == 0, (
            f"trial {trial}: rerun failed (lock left: {lock.exists()})"
        )
        result = verify_store(store)
        assert result.ok, (trial, result.problems)
        m = Manifests(store / "manifests")
        for table in TABLES:
            assert _as_released(m, table), (trial, table)
    print(f"{interrupted} of {trials} kills left a journal behind")
    assert interrupted >= 5, f"only {interrupted} of {trials // 2} kills aimed inside the migration landed there"
