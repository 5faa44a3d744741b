"""Each shared row builder fills exactly the columns of its table's JSON schema, with values the schema accepts."""

from __future__ import annotations

import inspect
from datetime import datetime

import pytest

from piv3etl.config import StereoConfig
from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration, read_calibration, write_calib_txt
from piv3etl.derive.quality import QualityScores
from piv3etl.ingest.discovery import InputFile
from piv3etl.ingest.rows import DepthMap, camera_rows, depth_rows, frame_rows, image_row, video_row
from piv3etl.ingest.units import Group, Unit
from piv3etl.store.schema import json_schema, to_table
from piv3etl.store.zarr_store import ArrayInfo


def _file(path: str, role: str) -> InputFile:
    return InputFile(
        path=path,
        sha256="0" * 64,
        size_bytes=1,
        mtime_ns=1,
        format="jpeg",
        camera="zed",
        camera_source="path",
        scene="000001",
        pair_index="000001",
        role=role,
        status="ok",
    )


def _info(path: str) -> ArrayInfo:
    return ArrayInfo(
        path=path,
        kind="image",
        dtype="uint8",
        shape=[2, 2, 3],
        chunks=[2, 2, 3],
        shards=None,
        codec="zstd",
        sha256="0" * 64,
        nbytes=12,
        stored_bytes=10,
        lossy=False,
        checksum_of="values",
    )


@pytest.fixture
def unit(tmp_path):
    calib_path = tmp_path / "calib.txt"
    eye = Intrinsics(fx=700.0, fy=700.0, cx=336.0, cy=188.0)
    calib_path.write_text(
        write_calib_txt(StereoCalibration("672x376", 672, 376, eye, eye, 120.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
    )
    calib = _file("calib.txt", "calibration")
    return Unit(
        _file("ZED_left_000001.png", "png"),
        _file("ZED_right_000001.png", "png"),
        "k" * 64,
        stereo=True,
        calibration=calib,
    ), read_calibration(calib_path)


def _columns(table: str) -> set[str]:
    return set(json_schema(table)["properties"])


def test_video_row_has_a_keyword_for_every_column_it_does_not_take_from_the_unit(unit):
    u, _ = unit
    taken_from_unit = {"scene", "camera", "source_path", "source_sha256", "cache_key"}
    params = set(inspect.signature(video_row).parameters) - {"unit", "group"}
    assert params | taken_from_unit == _columns("videos")
    row = video_row(
        u,
        Group("000001", "zed", (u,)),
        codec="h264",
        width=2,
        height=2,
        source_width=4,
        source_height=2,
        rotation=0.0,
        fps=30.0,
        duration_s=1.0,
        frame_count=30,
        has_audio=False,
        audio_codec=None,
        audio_rate=None,
        array="videos/zed/000001/x-kkkkkkkkkk/frames",
        max_side=None,
        scale=None,
        decode_error=None,
        decoder_warnings=[],
        recorded_at=datetime(2026, 1, 1),
        recorded_at_source="svo2",
        run_id="r",
    )
    assert set(row) == _columns("videos") and to_table("videos", [row]).num_rows == 1


def test_frame_image_depth_and_camera_rows_fill_their_schemas(unit):
    u, calib = unit
    group = Group("000001", "zed", (u,))
    frames = frame_rows(
        u,
        group,
        pts=[0.0, 1 / 30],
        checksums=["a", "b"],
        shifts=[None, (0.5, 0.0)],
        fps=30.0,
        array="videos/zed/000001/x-kkkkkkkkkk/frames",
        run_id="r",
    )
    assert all(set(r) == _columns("frames") for r in frames) and to_table("frames", frames).num_rows == 2
    scores = QualityScores(sharpness=1.0, clipped_fraction=0.0, color_cast=0.0, mean_luma=0.5)
    image = image_row(
        u,
        group,
        height=2,
        width=2,
        scores=scores,
        flags=[],
        arrays={"image": _info("a/image")},
        meta=None,
        develop=None,
        run_id="r",
        tolerance_s=2.0,
        companion_ok=True,
    )
    assert set(image) == _columns("images") and to_table("images", [image]).num_rows == 1
    calibration = next(iter(calib.values()))
    depth = depth_rows(
        u,
        group,
        index="000001",
        source_left=u.primary.path,
        source_right=u.companion.path,
        calibration=calibration,
        focal_px=700.0,
        baseline_mm=120.0,
        num_disparities=128,
        inputs_rectified=False,
        stereo=StereoConfig(),
        run_id="r",
        maps=[DepthMap("depth_left", "a/depth_left", 0.9, 3000.0), DepthMap("confidence", "a/c", 0.9)],
    )
    assert all(set(r) == _columns("depth") for r in depth) and to_table("depth", depth).num_rows == 2
    cameras = camera_rows(
        u,
        group,
        index="000001",
        arrays={"left": "a/image", "right": "a/right"},
        calibration=calibration,
        width=calibration.width,
        height=calibration.height,
        run_id="r",
    )
    assert [r["eye"] for r in cameras] == ["left", "right"]
    assert all(set(r) == _columns("cameras") for r in cameras) and to_table("cameras", cameras).num_rows == 2
