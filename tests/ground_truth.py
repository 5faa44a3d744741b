"""Assertions of a store against a sample capture's ground_truth.json (shared by pipeline and flow tests)."""

from __future__ import annotations

from datetime import datetime

from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store


def assert_store_matches_truth(store, truth: dict, *, aligned: bool = False) -> None:
    """``aligned``: the run had the clip limits off, so every sample set must be aligned exactly."""
    m = Manifests(store / "manifests")
    all_images = m.read("images").to_pylist()
    images = {r["source_path"]: r for r in all_images if r["camera"] != "zed"}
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
    expected_videos = {
        p: (s["frames"][cam], s["set"]) for s in truth.get("videos", []) for cam, p in s["paths"].items()
    }
    assert {p: (v["frame_count"], v["scene"]) for p, v in videos.items()} == expected_videos
    alignment = {(r["scene"], r["camera"]): r for r in m.read("alignment").to_pylist()}
    for video_set in truth.get("videos", []):
        for cam, k in video_set["offset_frames"].items():
            row = alignment[(video_set["set"], cam)]
            if aligned:
                assert row["status"] == "ok" and round(row["offset_frames"]) == k, row
            else:  # the dataset's 25–50 s limits: the 8 s sample is flagged, not numbered
                assert row["status"] == "too_short", row
    assert_stereo_matches_truth(store, truth, all_images)
    report = verify_store(store)
    assert report.ok, report.problems
    assert report.checked["checksums"] == report.checked["arrays"] > 0


def assert_stereo_matches_truth(store, truth: dict, images: list[dict]) -> None:
    """Every ZED pair: one image row (left, right as companion) and depth within 2 % of the rendered truth."""
    import numpy as np
    import zarr

    from piv3etl.sample.stereo import render_pair

    m = Manifests(store / "manifests")
    zed = {r["source_path"]: r for r in images if r["camera"] == "zed"}
    assert set(zed) == {p["left"] for p in truth.get("stereo", [])}
    depth = {(r["index"], r["kind"]): r for r in m.read("depth").to_pylist()}
    root = zarr.open_group(store / "data.zarr", mode="r", use_consolidated=True)
    for pair in truth.get("stereo", []):
        assert zed[pair["left"]]["companion_path"] == pair["right"]
        _, _, expected = render_pair(pair["spec"])
        got = root[depth[(pair["pair_index"], "depth_left")]["array"]][...].astype(np.float64)
        valid = got > 0
        assert valid.mean() > 0.7, valid.mean()
        rel = np.abs(got[valid] - expected[valid]) / expected[valid]
        fb = pair["spec"]["focal_px"] * pair["spec"]["baseline_mm"]
        disparity_error = np.abs(fb / got[valid] - fb / expected[valid])
        print(
            f"stereo pair {pair['pair_index']}: median |rel. depth error| {np.median(rel):.4f}, median |disparity "
            f"error| {np.median(disparity_error):.3f} px, {valid.mean():.0%} of pixels with depth"
        )
        # SGBM's sub-pixel step locks towards whole pixels: ~0.2 px, i.e. 1–2 % at this VGA geometry
        assert np.median(rel) < 0.02 and np.median(disparity_error) < 0.3, (np.median(rel), np.median(disparity_error))
        conf = root[depth[(pair["pair_index"], "confidence")]["array"]][...]
        assert conf.min() >= 1 and conf.max() <= 100 and np.all(conf[~valid] == 100)
