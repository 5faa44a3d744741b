"""Reruns on a 50-input capture recompute nothing (counted), and `status` says what is done/pending/failed."""

import json

import pytest
import zarr
from typer.testing import CliRunner

from piv3etl.cli import app
from piv3etl.ingest.run import ingest_in_process, store_status
from piv3etl.sample import make_sample
from piv3etl.store.manifest import Manifests

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast


def test_rerun_of_a_50_input_capture_recomputes_nothing(tmp_path):
    capture = tmp_path / "capture"
    truth = make_sample(capture, scenes=11, seed=4)
    files = sum(1 for p in capture.rglob("*") if p.is_file())
    assert files >= 50
    store = tmp_path / "store"
    first = ingest_in_process(capture, store)
    assert first["counts"]["images_written"] == truth["counts"]["images"]
    before = store_status(store, capture)
    assert (before["pending"], before["done"]) == (0, truth["counts"]["images"] + truth["counts"]["videos"])
    assert before["failed"] == truth["counts"]["failures"]
    rows = {t: Manifests(store / "manifests").read(t).num_rows for t in ("inputs", "images", "arrays", "failures")}
    arrays_before = {p: p.stat().st_mtime_ns for p in (store / "data.zarr").rglob("*") if p.is_file()}
    again = ingest_in_process(capture, store)
    c = again["counts"]
    assert (c["units"], c["images_written"], c["arrays_written"], c["failures_new"], c["new_inputs"]) == (0,) * 5
    assert {t: Manifests(store / "manifests").read(t).num_rows for t in rows} == rows
    arrays_after = {p: p.stat().st_mtime_ns for p in (store / "data.zarr").rglob("*") if p.is_file()}
    assert arrays_after == arrays_before, "an unchanged rerun wrote under data.zarr (the consolidated metadata?)"
    # ...and the consolidated metadata still opens every committed array.
    root = zarr.open_group(store / "data.zarr", mode="r", use_consolidated=True)
    for path in Manifests(store / "manifests").read("arrays", ["path"]).column("path").to_pylist():
        assert root[path].shape


def test_status_cli_reports_pending_after_new_files(tmp_path):
    capture = tmp_path / "capture"
    make_sample(capture, scenes=2, seed=5)
    store = tmp_path / "store"
    ingest_in_process(capture, store)
    extra = capture / "IMAGE_DATA" / "Compressed" / "P20" / "P20_000010.jpg"
    extra.write_bytes((capture / "IMAGE_DATA" / "Compressed" / "P20" / "P20_000001.jpg").read_bytes()[:-1] + b"\xd9")
    result = CliRunner().invoke(app, ["status", str(store), str(capture), "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["pending"] == 1 and info["pending_paths"] == ["IMAGE_DATA/Compressed/P20/P20_000010.jpg"]
    assert info["new_files"] == 1
    kinds = info["files_by_kind"]  # how the files add up, so no file goes unexplained (issue 41)
    assert sum(kinds.values()) == info["files"] and kinds["ignored"] == info["ignored"] and kinds["in units"] > 0
    missing = CliRunner().invoke(app, ["status", str(tmp_path / "nope")])
    assert missing.exit_code == 2 and "no such folder" in missing.output


def test_a_run_with_work_due_reads_each_new_input_once_though_it_plans_twice(tmp_path, monkeypatch):
    """``ingest_on_dask`` plans before starting a cluster, and the flow plans again under its own lease: a first
    ingest must not hash the whole capture twice. A file that changes in between is hashed again."""
    from piv3etl.config import IngestConfig
    from piv3etl.ingest import discovery
    from piv3etl.ingest.plan import plan_run
    from piv3etl.ingest.run import ingest_unless_work_due

    capture = tmp_path / "capture"
    make_sample(capture, scenes=2, seed=5)
    files = sorted(p for p in capture.rglob("*") if p.is_file())
    hashed: list[str] = []
    real = discovery.sha256_file
    monkeypatch.setattr(discovery, "sha256_file", lambda path: hashed.append(str(path)) or real(path))

    assert ingest_unless_work_due(capture, tmp_path / "store", IngestConfig(), run_id="run-first") is None
    assert sorted(hashed) == sorted(str(p) for p in files)
    hashed.clear()
    plan = plan_run(capture, tmp_path / "store", IngestConfig(), run_id="run-first")
    assert hashed == [] and plan.groups, "the second plan of the same run read the inputs again"

    changed = files[0]
    changed.write_bytes(changed.read_bytes() + b"\0")
    again = plan_run(capture, tmp_path / "store", IngestConfig(), run_id="run-first")
    assert hashed == [str(changed)]
    assert {f.path: f.sha256 for f in again.inputs}[changed.relative_to(capture).as_posix()] == real(changed)
