"""ZED stereo pairs inside `ingest`: pairing by side and index, calibration found next to the capture, depth
tables; a missing or mismatched calibration and mismatched images are failure rows and lose no image."""

import shutil

import cv2
import pytest

from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration, write_calib_txt
from piv3etl.ingest.run import ingest_in_process
from piv3etl.sample.stereo import make_spec, render_pair
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store


def _capture(root, pairs=2, calib=True, size=(672, 376)):
    color = root / "IMAGE_DATA" / "Compressed" / "ZED" / "color"
    specs = []
    for n in range(1, pairs + 1):
        spec = make_spec(40 + n, size=size)
        left, right, _ = render_pair(spec)
        for side, image in (("left", left), ("right", right)):
            (color / side).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(color / side / f"ZED_{side}_{n:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        specs.append(spec)
    if calib:
        w, h = size
        eye = Intrinsics(350.0, 350.0, w / 2, h / 2)
        (root / "IMAGE_DATA" / "RAW").mkdir(parents=True, exist_ok=True)
        (root / "IMAGE_DATA" / "RAW" / "calib.txt").write_text(
            write_calib_txt(StereoCalibration("VGA", w, h, eye, eye, 120.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
        )
    return specs


def test_pairs_get_depth_and_a_rerun_does_nothing(tmp_path):
    _capture(tmp_path / "cap")
    summary = ingest_in_process(tmp_path / "cap", tmp_path / "store")
    assert summary["status"] == "completed" and summary["counts"]["depth_maps_written"] == 4
    m = Manifests(tmp_path / "store" / "manifests")
    images = m.read("images").to_pylist()
    assert len(images) == 2 and all(
        r["companion_path"].endswith(".png") and "right" in r["companion_path"] for r in images
    )
    kinds = sorted(r["kind"] for r in m.read("depth").to_pylist())
    assert kinds == sorted(["depth_left", "depth_right", "confidence", "validity_left", "validity_right"] * 2)
    assert {r["calibration_path"] for r in m.read("depth").to_pylist()} == {"IMAGE_DATA/RAW/calib.txt"}
    assert verify_store(tmp_path / "store").ok
    again = ingest_in_process(tmp_path / "cap", tmp_path / "store")
    assert again["counts"]["units"] == 0 and again["counts"]["depth_maps_written"] == 0


def test_missing_calibration_keeps_both_images_and_says_what_to_do(tmp_path):
    _capture(tmp_path / "cap", pairs=1, calib=False)
    summary = ingest_in_process(tmp_path / "cap", tmp_path / "store")
    assert summary["status"] == "completed_with_failures"
    m = Manifests(tmp_path / "store" / "manifests")
    (failure,) = m.read("failures").to_pylist()
    assert failure["stage"] == "depth" and "calib.txt or SN<serial>.conf" in failure["message"]
    assert sorted(r["source_path"].split("/")[-1] for r in m.read("images").to_pylist()) == [
        "ZED_left_000001.png",
        "ZED_right_000001.png",
    ]
    assert m.read("depth").num_rows == 0


def test_mismatched_images_and_calibration_are_failures(tmp_path):
    _capture(tmp_path / "cap", pairs=2)
    right = tmp_path / "cap" / "IMAGE_DATA" / "Compressed" / "ZED" / "color" / "right" / "ZED_right_000002.png"
    image = cv2.imread(str(right))
    cv2.imwrite(str(right), cv2.resize(image, (640, 360)))
    ingest_in_process(tmp_path / "cap", tmp_path / "store")
    failures = Manifests(tmp_path / "store" / "manifests").read("failures").to_pylist()
    assert [f["stage"] for f in failures] == ["depth"] and "not a stereo pair" in failures[0]["message"]

    other = tmp_path / "hd"
    _capture(other, pairs=1, size=(640, 360))  # calib.txt says 640×360 …
    shutil.copy(tmp_path / "cap" / "IMAGE_DATA" / "RAW" / "calib.txt", other / "IMAGE_DATA" / "RAW" / "calib.txt")
    ingest_in_process(other, tmp_path / "store-hd")  # … replaced by the 672×376 one
    (failure,) = Manifests(tmp_path / "store-hd" / "manifests").read("failures").to_pylist()
    assert "no calibration for 640×360 images" in failure["message"]


@pytest.mark.slow
def test_zed_export_round_trips_through_ingest(tmp_path):
    import numpy as np
    import zarr

    from piv3etl.decode.zed_calib import read_calib_txt
    from piv3etl.export.piv3cams import export_piv3cams

    _capture(tmp_path / "cap")
    ingest_in_process(tmp_path / "cap", tmp_path / "store")
    report = export_piv3cams(tmp_path / "store", tmp_path / "out")
    zed = tmp_path / "out" / "IMAGE_DATA" / "Compressed" / "ZED"
    assert report.written["IMAGE_DATA/Compressed/ZED/depth/left"] == 2
    depth = {
        r["index"]: r
        for r in Manifests(tmp_path / "store" / "manifests").read("depth").to_pylist()
        if r["kind"] == "depth_left"
    }
    stored = zarr.open_group(tmp_path / "store" / "data.zarr", mode="r")[depth["000001"]["array"]][...]
    png = cv2.imread(str(zed / "depth" / "left" / "ZED_depth_left_000001.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and np.array_equal(png, stored), "16-bit depth PNGs are exact"
    conf = cv2.imread(str(zed / "confidence" / "ZED_confidence_000001.png"), cv2.IMREAD_UNCHANGED)
    assert conf.dtype == np.uint8 and conf.max() <= 100
    exported = read_calib_txt(tmp_path / "out" / "IMAGE_DATA" / "RAW" / "calib.txt")
    original = read_calib_txt(tmp_path / "cap" / "IMAGE_DATA" / "RAW" / "calib.txt")
    assert exported.left == original.left and exported.baseline_mm == original.baseline_mm
    # The exported layout is a capture again: its pairs get the same depth.
    summary = ingest_in_process(tmp_path / "out", tmp_path / "store2")
    assert summary["counts"]["failures_new"] == 0, "exported depth/confidence PNGs are listed, not ingested"
    roles = {r["path"]: r["role"] for r in Manifests(tmp_path / "store2" / "manifests").read("inputs").to_pylist()}
    assert roles["IMAGE_DATA/Compressed/ZED/depth/left/ZED_depth_left_000001.png"] == "zed_map"
    again = {
        r["index"]: r
        for r in Manifests(tmp_path / "store2" / "manifests").read("depth").to_pylist()
        if r["kind"] == "depth_left"
    }
    back = zarr.open_group(tmp_path / "store2" / "data.zarr", mode="r")[again["000001"]["array"]][...]
    assert np.array_equal(back, stored)


def test_calibration_table_and_a_broken_conf(tmp_path):
    _capture(tmp_path / "cap", pairs=1)
    (tmp_path / "cap" / "IMAGE_DATA" / "RAW" / "ZED").mkdir()
    (tmp_path / "cap" / "IMAGE_DATA" / "RAW" / "ZED" / "SN77.conf").write_text(
        "[LEFT_CAM_HD]\nfx=1\nfy=1\ncx=1\n[RIGHT_CAM_HD]\nfx=1\nfy=1\ncx=1\ncy=1\n[STEREO]\nBaseline=120\n"
    )
    ingest_in_process(tmp_path / "cap", tmp_path / "store")
    m = Manifests(tmp_path / "store" / "manifests")
    (row,) = m.read("calibration").to_pylist()
    assert (row["path"], row["resolution"], row["width"], row["baseline_mm"]) == (
        "IMAGE_DATA/RAW/calib.txt",
        "VGA",
        672,
        120.0,
    )
    assert row["rectified_focal_px"] == 350.0 and row["translation_mm"] == [-120.0, 0.0, 0.0]
    (failure,) = [f for f in m.read("failures").to_pylist() if f["path"].endswith("SN77.conf")]
    assert failure["stage"] == "inspect" and "[LEFT_CAM_HD] has no cy" in failure["message"]
    again = ingest_in_process(tmp_path / "cap", tmp_path / "store")
    assert m.read("calibration").num_rows == 1 and again["counts"]["failures_new"] == 0
