"""The ingest pipeline in-process (no Prefect): exact ground truth, reruns, incremental work, verify."""

import shutil

import numpy as np
import pytest

from piv3etl.config import IngestConfig
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from tests.ground_truth import assert_store_matches_truth
from tests.helpers import tiny_dng

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast


@pytest.fixture(scope="module")
def ingested_once(sample_capture, tmp_path_factory):
    capture, truth = sample_capture
    store = tmp_path_factory.mktemp("pipeline") / "store"
    return truth, store, ingest_in_process(capture, store)


@pytest.fixture
def ingested(ingested_once, sample_copy, tmp_path):
    """A private copy of the sample capture and of the store ingested from it once for this module (the store
    keeps input paths relative to the input root, so the copy is the same capture to it)."""
    truth, src, summary = ingested_once
    capture, _ = sample_copy
    store = tmp_path / "store"
    shutil.copytree(src, store)
    return capture, truth, store, summary


def test_sample_ingest_matches_ground_truth(ingested):
    capture, truth, store, summary = ingested
    assert summary["status"] == "completed_with_failures"
    assert summary["counts"]["images_written"] == truth["counts"]["images"]
    assert_store_matches_truth(store, truth)


def test_rerun_recomputes_nothing_and_adds_no_rows(ingested):
    capture, truth, store, _ = ingested
    m = Manifests(store / "manifests")
    before = {t: m.read(t).num_rows for t in ("inputs", "images", "arrays", "failures")}
    again = ingest_in_process(capture, store)
    assert again["counts"]["units"] == 0 and again["counts"]["images_written"] == 0
    assert again["counts"]["skipped_done"] == truth["counts"]["images"] + truth["counts"]["videos"]
    assert again["counts"]["skipped_failed_before"] == 0 and again["counts"]["failures_new"] == 0
    assert {t: m.read(t).num_rows for t in before} == before
    assert m.read("runs").num_rows == 2


def test_new_file_is_the_only_work_and_changed_param_redoes_all(ingested):
    capture, truth, store, _ = ingested
    tiny_dng(capture / "IMAGE_DATA" / "RAW" / "Canon" / "Canon_000050.dng")
    added = ingest_in_process(capture, store)
    assert added["counts"]["images_written"] == 1 and added["counts"]["new_inputs"] == 1
    changed = ingest_in_process(capture, store, IngestConfig.from_dict({"raw": {"linear16": True}}))
    assert changed["counts"]["images_written"] == truth["counts"]["images"] + 1
    rows = Manifests(store / "manifests").read("images").to_pylist()
    assert sum(1 for r in rows if r["linear16_array"]) == len(truth["images"])  # the raws (+ the new one)
    assert verify_store(store).ok


def test_corrupt_raw_keeps_its_jpeg_companion(sample_copy, tmp_path):
    capture, truth = sample_copy
    raw = capture / "IMAGE_DATA" / "RAW" / "Canon" / "Canon_000001.dng"
    data = bytearray(raw.read_bytes())
    data[len(data) // 2 :] = bytes(len(data) - len(data) // 2)  # zeroed image data: LibRaw still reads it
    raw.write_bytes(bytes(data))
    store = tmp_path / "store"
    ingest_in_process(capture, store)
    rows = {r["source_path"]: r for r in Manifests(store / "manifests").read("images").to_pylist()}
    assert "IMAGE_DATA/RAW/Canon/Canon_000001.dng" in rows  # damaged content, structurally valid: ingested
    shutil.copy(
        capture / "IMAGE_DATA" / "Compressed" / "Canon" / "Canon_000002.JPG",
        capture / "IMAGE_DATA" / "RAW" / "Canon" / "Canon_000002.dng",
    )
    again = ingest_in_process(capture, store)
    assert again["counts"]["failures_new"] == 1
    failures = Manifests(store / "manifests").read("failures").to_pylist()
    assert any(f["path"].endswith("Canon_000002.dng") and f["error_type"] == "ExtensionMismatchError" for f in failures)


def test_verify_detects_corrupted_and_missing_arrays(ingested):
    _, _, store, _ = ingested
    chunks = sorted(p for p in (store / "data.zarr" / "images").rglob("*") if p.is_file() and "c" in p.parts)
    victim = max(chunks, key=lambda p: p.stat().st_size)
    blob = bytearray(victim.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    victim.write_bytes(bytes(blob))
    report = verify_store(store)
    damaged = [p for p in report.problems if "checksum differs" in p or "unreadable" in p]
    assert len(damaged) == 1, report.problems
    group = next(p for p in (store / "data.zarr" / "images" / "p20").glob("*/*") if p.is_dir())
    shutil.rmtree(group)
    report = verify_store(store, checksums=False)
    assert any("missing from data.zarr" in p for p in report.problems)


def test_store_arrays_read_back_with_plain_zarr(ingested):
    import zarr

    _, _, store, _ = ingested
    rows = Manifests(store / "manifests").read("images").to_pylist()
    root = zarr.open_group(store / "data.zarr", mode="r", use_consolidated=True)
    for r in rows:
        img = root[r["array"]]
        assert img.shape == (r["height"], r["width"], 3) and img.dtype == np.uint8
        crop = img[10:266, 20:276]
        assert crop.shape[2] == 3


def test_a_failed_group_becomes_failure_rows_that_fit_the_schema(sample_capture):
    from piv3etl.ingest.plan import plan_run
    from piv3etl.ingest.run import group_failure_rows
    from piv3etl.store.schema import to_table

    capture, _ = sample_capture
    plan = plan_run(capture, capture.parent / "unused-store", IngestConfig(), run_id="r1")
    group = next(g for g in plan.groups if g.units[0].primary.role == "raw")
    rows = group_failure_rows(group, RuntimeError("worker died"), "r1")
    assert len(rows) == len(group.units)
    table = to_table("failures", rows)
    assert table.column("error_type").to_pylist() == ["RuntimeError"] * len(rows)
    assert all("retries" in m and "worker died" in m for m in table.column("message").to_pylist())
    assert table.column("cache_key").to_pylist() == [None] * len(rows)  # retried by the next run


def test_symlinks_out_of_the_input_root_are_not_followed(sample_copy, tmp_path):
    from piv3etl.ingest.discovery import discover

    capture, truth = sample_copy
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.jpg").write_bytes((capture / truth["images"][0]["companion_path"]).read_bytes())
    (capture / "IMAGE_DATA" / "escape.jpg").symlink_to(outside / "secret.jpg")
    (capture / "IMAGE_DATA" / "escape_dir").symlink_to(outside, target_is_directory=True)
    inside = capture / "IMAGE_DATA" / "alias.jpg"
    inside.symlink_to(capture / truth["images"][0]["companion_path"])
    paths = {f.path for f in discover(capture)}
    assert "IMAGE_DATA/alias.jpg" in paths
    assert not any("escape" in p or "secret" in p for p in paths)


def test_unreadable_time_txt_is_a_failed_input_and_images_keep_exif_times(sample_copy, tmp_path):
    capture, truth = sample_copy
    (capture / "IMAGE_DATA" / "time.txt").write_text("this is not a time table\n")
    store = tmp_path / "store"
    ingest_in_process(capture, store)
    m = Manifests(store / "manifests")
    inputs = {r["path"]: r for r in m.read("inputs").to_pylist()}
    assert inputs["IMAGE_DATA/time.txt"]["status"] == "failed"
    failures = {r["path"]: r for r in m.read("failures").to_pylist()}
    assert failures["IMAGE_DATA/time.txt"]["error_type"] == "CorruptInputError"
    images = [r for r in m.read("images").to_pylist() if r["camera"] != "zed"]  # ZED PNGs carry no EXIF
    assert len(images) == len(truth["images"]) and all(r["capture_time_source"] == "exif" for r in images)
