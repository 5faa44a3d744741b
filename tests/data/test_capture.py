"""``Capture.sample``: one call gives what a user otherwise assembles from five tables, and it equals those tables
and arrays; the rectified cameras are in the store (``cameras``), and a store written before that table reads the
same cameras derived from its calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from piv3etl.data import Capture
from piv3etl.data.selection import StoreSelection
from piv3etl.decode.zed_calib import StereoCalibration
from piv3etl.derive.stereo import rectification, rectified_cameras
from piv3etl.errors import ExportSelectionError, WindowError
from piv3etl.store.manifest import Manifests
from piv3etl.store.zarr_store import ArrayStore


def test_a_sample_is_each_cameras_frame_on_the_grid_with_the_zeds_depth_intrinsics_and_pose(small_store):
    capture = Capture(small_store)
    scene = capture.sets[0]
    selection = StoreSelection(small_store)
    vs = selection.video_set(scene)
    store = ArrayStore(small_store)
    index = vs.grid_frames // 2
    sample = capture.sample(scene, index)
    assert set(sample.cameras) == set(vs.tracks) == {"canon", "p20", "zed"}
    assert sample.time_s == pytest.approx(vs.overlap_start_s + index / vs.grid_fps)
    for camera, frame in sample.cameras.items():
        row = vs.tracks[camera].frames[int(vs.tracks[camera].chosen[index])]
        assert row["aligned_index"] == index or frame.gap_filled
        assert (frame.frame_index, frame.pts_s, frame.array) == (row["frame_index"], row["pts_s"], row["array"])
        assert np.array_equal(frame.rgb, store.open_array(row["array"])[row["array_index"]])

    rec = selection.zed_recording(scene)
    zed = sample.zed
    assert zed is not None and zed.frame_index == sample.cameras["zed"].frame_index
    depth_mm = np.asarray(store.open_array(rec.depth)[sample.cameras["zed"].array_index])
    assert zed.depth_m.dtype == np.float32 and np.array_equal(zed.depth_m, depth_mm.astype(np.float32) / 1000)
    assert np.array_equal(zed.confidence, store.open_array(rec.confidence)[sample.cameras["zed"].array_index])
    pose_mm = rec.poses[zed.frame_index]
    assert pose_mm is not None and zed.T_c2w is not None
    assert np.allclose(zed.T_c2w[:3, :3], pose_mm[:3, :3]) and np.allclose(zed.T_c2w[:3, 3] * 1000, pose_mm[:3, 3])
    cameras = [
        r
        for r in Manifests(small_store / "manifests").read("cameras").to_pylist()
        if r["cache_key"] == rec.frames[0]["cache_key"]
    ]
    left = next(r for r in cameras if r["eye"] == "left")
    assert np.array_equal(zed.K, np.asarray(left["K"]).reshape(3, 3))
    assert zed.baseline_m == pytest.approx(left["baseline_mm"] / 1000)
    for reg in sample.registration:  # the ok homographies of the set, at the sampled grid point nearest to index
        assert reg.matrix.shape == (3, 3) and reg.matrix[2, 2] == pytest.approx(1.0)


def test_a_window_cuts_every_view_and_shifts_the_intrinsics(small_store):
    capture = Capture(small_store)
    scene = capture.sets[0]
    whole, cut = capture.sample(scene, 3), capture.sample(scene, 3, window=(10, 74, 20, 100))
    for camera in whole.cameras:
        assert np.array_equal(cut.cameras[camera].rgb, whole.cameras[camera].rgb[10:74, 20:100])
    assert np.array_equal(cut.zed.depth_m, whole.zed.depth_m[10:74, 20:100])
    assert cut.zed.K[0, 2] == whole.zed.K[0, 2] - 20 and cut.zed.K[1, 2] == whole.zed.K[1, 2] - 10


def test_outside_the_grid_or_the_frame_and_an_unknown_set_are_clear_errors(small_store):
    capture = Capture(small_store)
    scene = capture.sets[0]
    with pytest.raises(WindowError, match="grid point"):
        capture.sample(scene, capture.grid_frames(scene))
    with pytest.raises(WindowError, match=r"not inside a frame of \d+×\d+"):
        capture.sample(scene, 0, window=(0, 10_000, 0, 10))
    with pytest.raises(ExportSelectionError, match="its sets"):
        capture.sample("no-such-set", 0)


def test_every_zed_pair_and_recording_has_its_rectified_cameras_in_the_store(small_store):
    rows = Manifests(small_store / "manifests").read("cameras").to_pylist()
    depth = {
        (r["cache_key"], r["index"]): r
        for r in Manifests(small_store / "manifests").read("depth").to_pylist()
        if r["kind"] == "depth_left"
    }
    assert {(r["cache_key"], r["index"]) for r in rows} == set(depth), "one model per pair and per recording"
    assert sum(r["index"] is None for r in rows) == 2 and sum(r["index"] is not None for r in rows) == 2
    store = ArrayStore(small_store)
    for r in rows:
        calib = StereoCalibration.from_dict(json.loads(depth[(r["cache_key"], r["index"])]["calibration"]))
        K_left, K_right, centre = rectified_cameras(calib, width=r["width"], height=r["height"])
        rect = rectification(calib)
        K, R = (K_left, rect.R1) if r["eye"] == "left" else (K_right, rect.R2)
        assert np.allclose(np.asarray(r["K"]).reshape(3, 3), K)
        assert (r["fx"], r["fy"], r["cx"], r["cy"]) == (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        assert np.allclose(r["centre_mm"], centre if r["eye"] == "right" else 0)
        assert np.allclose(np.asarray(r["rectifying_rotation"]).reshape(3, 3), R)
        shape = store.open_array(r["array"]).shape
        assert (r["height"], r["width"]) == tuple(shape[-3:-1]), "the model is for the stored size"


def test_a_store_written_before_the_cameras_table_reads_the_same_cameras(small_store, monkeypatch):
    with_table = StoreSelection(small_store).zed_recording(StoreSelection(small_store).sets[0])
    selection = StoreSelection(small_store)
    selection._tables["cameras"] = []  # as read from an older store: the table is empty there
    derived = selection.zed_recording(selection.sets[0])
    assert np.allclose(derived.K_left, with_table.K_left) and np.allclose(derived.K_right, with_table.K_right)
    assert np.allclose(derived.right_centre_mm, with_table.right_centre_mm)
