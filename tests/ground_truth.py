"""Assertions of a store against a sample capture's ground_truth.json (shared by pipeline and flow tests)."""

from __future__ import annotations

from datetime import datetime

from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store


def assert_store_matches_truth(store, truth: dict, *, aligned: bool = False) -> None:
    """``aligned``: the run had the clip limits off, so every sample set must be aligned exactly."""
    m = Manifests(store / "manifests")
    images = {r["source_path"]: r for r in m.read("images").to_pylist()}
    expected = {i["source_path"]: i for i in truth["images"]}
    assert set(images) == set(expected), "every good image ingested, nothing else"
    for path, want in expected.items():
        got = images[path]
        assert got["flags"] == want["flags"], path
        assert (got["camera"], got["scene"], got["pair_index"]) == (want["camera"], want["scene"], want["pair_index"])
        assert (got["height"], got["width"]) == (want["height"], want["width"])
        assert got["companion_path"] == want["companion_path"]
        assert got["capture_time"] == datetime.fromisoformat(want["exif_time"]) and got["capture_time_source"] == "exif"
        assert got["time_txt_time"] == datetime.fromisoformat(truth["time_txt"][want["pair_index"]])
        if want["companion_path"]:
            assert got["mosaic_array"] and got["companion_array"] and got["cfa_pattern"] in ("RGGB", "GRBG")
    failures = {r["path"]: r for r in m.read("failures").to_pylist()}
    assert set(failures) == {f["path"] for f in truth["failures"]}
    for want in truth["failures"]:
        got = failures[want["path"]]
        assert (got["error_type"], got["stage"]) == (want["error_type"], want["stage"]), want["path"]
        assert want["message_contains"] in got["message"] and want["path"].split("/")[-1] in got["message"]
    inputs = {r["path"]: r for r in m.read("inputs").to_pylist()}
    for path in truth["ignored"]:
        assert inputs[path]["status"] == "ignored"
    assert inputs["IMAGE_DATA/RAW/notes.bin"]["format"] == "unknown"
    videos = {r["source_path"]: r for r in m.read("videos").to_pylist()}
    expected_videos = {p: (s["frames"][cam], s["set"]) for s in truth.get("videos", []) for cam, p in s["paths"].items()}
    assert {p: (v["frame_count"], v["scene"]) for p, v in videos.items()} == expected_videos
    alignment = {(r["scene"], r["camera"]): r for r in m.read("alignment").to_pylist()}
    for video_set in truth.get("videos", []):
        for cam, k in video_set["offset_frames"].items():
            row = alignment[(video_set["set"], cam)]
            if aligned:
                assert row["status"] == "ok" and round(row["offset_frames"]) == k, row
            else:  # the dataset's 25–50 s limits: the 8 s sample is flagged, not numbered
                assert row["status"] == "too_short", row
    report = verify_store(store)
    assert report.ok, report.problems
    assert report.checked["checksums"] == report.checked["arrays"] > 0
