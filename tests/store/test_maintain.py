"""``piv3etl maintain``: compaction, checkpoints and vacuum keep the live rows; orphaned array groups go once
they are older than the grace period, referenced ones never."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import deltalake
import pytest

from piv3etl.config import IngestConfig
from piv3etl.errors import StoreLayoutError
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.maintain import maintain_store
from piv3etl.store.manifest import Manifests
from piv3etl.store.query import connect
from piv3etl.store.verify import verify_store
from piv3etl.store.zarr_store import ArrayStore
from tests.conftest import SMALL_INGEST

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast


def _live(store) -> dict[str, list]:
    m = Manifests(store / "manifests")
    return {t: sorted(map(repr, m.read(t).to_pylist())) for t in ("frames", "alignment", "images", "arrays")}


def test_maintain_compacts_vacuums_and_keeps_every_live_row(small_store, small_capture, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    for offset in (0.1, 0.2):  # two re-alignments: superseded frames files for vacuum to remove
        ingest_in_process(
            small_capture,
            store,
            IngestConfig.from_dict({"align": {**SMALL_INGEST["align"], "offsets": {"set01": {"p20": offset}}}}),
        )
    frames_dir = store / "manifests" / "frames"
    before_files = len(list(frames_dir.glob("*.parquet")))
    live = _live(store)
    old_version = Manifests(store / "manifests").tables.version("frames") - 1
    report = maintain_store(store, vacuum_hours=0)
    assert _live(store) == live
    assert sum(report.files_vacuumed.values()) > 0
    assert len(list(frames_dir.glob("*.parquet"))) < before_files
    assert list((frames_dir / "_delta_log").glob("*.checkpoint.parquet")), "a checkpoint was written"
    assert verify_store(store).ok
    # The glob over data files now reads only live rows too (the superseded files are gone).
    con = connect(store)
    live_frames = con.execute("SELECT count(*) FROM frames").fetchone()[0]
    assert con.execute(f"SELECT count(*) FROM read_parquet('{frames_dir}/*.parquet')").fetchone()[0] == live_frames
    # Versions whose files were vacuumed say so instead of returning wrong rows.
    with pytest.raises(StoreLayoutError, match="vacuumed|cannot be read"):
        Manifests(store / "manifests").read("frames", version=old_version)


def test_orphaned_groups_go_after_the_grace_period_referenced_ones_stay(small_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    arrays = ArrayStore(store)
    groups = arrays.committed_groups()
    orphan = store / "data.zarr" / "images" / "canon" / "000001" / "Orphan_000001-0123456789"
    shutil.copytree(store / "data.zarr" / groups[0], orphan)
    assert maintain_store(store, grace_hours=1).orphan_groups == [], "too young: a running job may own it"
    old = time.time() - 2 * 3600
    for path in [orphan, *orphan.rglob("*")]:
        os.utime(path, (old, old))
    report = maintain_store(store, grace_hours=1)
    assert report.orphan_groups == ["images/canon/000001/Orphan_000001-0123456789"]
    assert not orphan.exists() and arrays.committed_groups() == groups
    result = verify_store(store)
    assert result.ok and not result.warnings, (result.problems, result.warnings)


def test_maintain_command(small_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    done = subprocess.run(
        [sys.executable, "-m", "piv3etl.cli", "maintain", str(store)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    said = " ".join(done.stdout.split())  # rich wraps long lines at the terminal width
    assert "compacted" in said and "orphaned array group" in said, said
    assert deltalake.DeltaTable(str(store / "manifests" / "runs")).version() >= 1
