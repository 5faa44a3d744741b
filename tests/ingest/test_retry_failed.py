"""A file that fails for its content is not retried until it changes; ``retry_failed`` forces the retry."""

import pytest

from piv3etl.config import IngestConfig
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from tests.helpers import tiny_dng

pytestmark = pytest.mark.slow  # four ingests (~4 s): not in make test-fast

# The DNG's Compression entry (tag 259, SHORT, count 1) as little-endian bytes, value 1 (uncompressed).
UNCOMPRESSED = b"\x03\x01\x03\x00\x01\x00\x00\x00\x01\x00"
DEFLATE = b"\x03\x01\x03\x00\x01\x00\x00\x00\x08\x00"


def test_a_decode_failure_waits_for_the_file_to_change_unless_retry_failed(tmp_path):
    raw = tmp_path / "capture" / "IMAGE_DATA" / "RAW" / "Canon"
    raw.mkdir(parents=True)
    tiny_dng(raw / "Canon_000001.dng")
    tiny_dng(raw / "Canon_000002.dng")
    good = (raw / "Canon_000002.dng").read_bytes()
    assert good.count(UNCOMPRESSED) == 1
    # Headers and sizes stay valid, so the file passes inspection; LibRaw then cannot inflate the strip.
    (raw / "Canon_000002.dng").write_bytes(good.replace(UNCOMPRESSED, DEFLATE))
    capture, store = tmp_path / "capture", tmp_path / "store"
    manifests = Manifests(store / "manifests")

    first = ingest_in_process(capture, store)
    assert first["status"] == "completed_with_failures" and first["counts"]["images_written"] == 1
    failures = manifests.read("failures").to_pylist()
    assert [(r["path"], r["stage"], r["error_type"]) for r in failures] == [
        ("IMAGE_DATA/RAW/Canon/Canon_000002.dng", "decode_raw", "CorruptInputError")
    ]
    assert failures[0]["cache_key"], "a decode failure names its unit, so the planner can skip that unit"

    again = ingest_in_process(capture, store)
    assert (again["counts"]["units"], again["counts"]["skipped_failed_before"], again["counts"]["failures_new"]) == (
        0,
        1,
        0,
    ), again["counts"]
    assert again["status"] == "completed_with_failures", "a skipped failure still shows in the run's status"

    forced = ingest_in_process(capture, store, IngestConfig(retry_failed=True))
    assert (forced["counts"]["units"], forced["counts"]["skipped_failed_before"], forced["counts"]["failures_new"]) == (
        1,
        0,
        1,
    ), forced["counts"]
    recorded_by = sorted(r["run_id"] for r in manifests.read("failures").to_pylist())
    assert recorded_by == sorted([first["run_id"], forced["run_id"]]), "the retry's failure is a row of its own"

    (raw / "Canon_000002.dng").write_bytes(good)  # the file is replaced: new content, new unit
    fixed = ingest_in_process(capture, store)
    assert (fixed["counts"]["images_written"], fixed["counts"]["skipped_failed_before"]) == (1, 0), fixed["counts"]
    assert fixed["status"] == "completed"
    assert {r["source_path"] for r in manifests.read("images").to_pylist()} == {
        "IMAGE_DATA/RAW/Canon/Canon_000001.dng",
        "IMAGE_DATA/RAW/Canon/Canon_000002.dng",
    }
    assert verify_store(store).ok
