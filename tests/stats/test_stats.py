"""Statistics on a store of exactly known content: every figure is checked to the count."""

from __future__ import annotations

from datetime import datetime

import numpy as np
import pyarrow.parquet as pq
import pytest

from piv3etl.config import DetectConfig, StatsConfig
from piv3etl.stats.run import plan_stats, stats_in_process
from piv3etl.stats.summary import read_summary
from piv3etl.store.manifest import Manifests
from piv3etl.store.query import connect
from piv3etl.store.verify import verify_store
from tests.known_store import KnownImage, KnownVideo, build_store
from tests.onnx_detector import write_known_detector

RED, GREEN, BLUE, YELLOW = (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)


def solid(h: int, w: int, rgb: tuple[int, int, int]) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (h, w, 3)).copy()


def known_content():
    canon1 = solid(40, 60, RED)
    canon1[30:] = BLUE  # 1800 red + 600 blue pixels; mean red 0.75
    depth_left = np.zeros((20, 20), np.uint16)
    depth_left.flat[:100] = 1000  # 100 valid at 1.0 m: depth bin (1000 − 500) // 250 = 2
    depth_right = np.zeros((20, 20), np.uint16)
    depth_right.flat[::2] = 1999  # 200 valid at 1.999 m: bin 5
    images = [
        KnownImage("000001", "canon", canon1, datetime(2019, 7, 12, 10, 15), ("blur",)),
        KnownImage("000001", "p20", solid(40, 60, (100, 100, 100)), datetime(2019, 7, 12, 10, 16)),
        KnownImage("000002", "canon", solid(30, 30, GREEN), datetime(2019, 7, 12, 14, 5), ("blur", "color_cast")),
        KnownImage("000003", "zed", solid(20, 20, YELLOW), None, (), (depth_left, depth_right)),
    ]
    t = 25
    red_ramp = np.zeros((t, 16, 24, 3), np.uint8)
    red_ramp[..., 0] = (np.arange(t) * 10).astype(np.uint8)[:, None, None]  # frame k: red = 10·k
    zed_depth = np.zeros((t, 16, 24), np.uint16)
    for k in range(t):
        zed_depth[k].flat[: 10 * k] = 3000  # frame k: 10·k valid pixels of 384
    flags = [("duplicate",) if k == 3 else () for k in range(t)]
    videos = [
        KnownVideo("set01", "canon", red_ramp, datetime(2019, 7, 12, 9, 30), flags),
        KnownVideo(
            "set01", "zed", np.full((t, 16, 24, 3), 50, np.uint8), datetime(2019, 7, 12, 9, 29), depth=zed_depth
        ),
    ]
    return images, videos


@pytest.fixture
def known_store(tmp_path):
    root = tmp_path / "store"
    images, videos = known_content()
    build_store(root, images, videos)
    return root


@pytest.fixture
def detect_cfg(tmp_path):
    return DetectConfig(model_path=str(write_known_detector(tmp_path / "known.onnx")), input_size=32)


def rows(root, table, **where):
    return [r for r in read_summary(root, table).to_pylist() if all(r[k] == v for k, v in where.items())]


def counts_of(root, camera, media, statistic):
    return {
        r["bin"]: r["count"]
        for r in rows(root, "colour", camera=camera, media=media, statistic=statistic)
        if r["count"]
    }


@pytest.mark.slow
def test_colour_time_depth_and_flags_are_exact(known_store, detect_cfg):
    summary = stats_in_process(known_store, StatsConfig(detect=detect_cfg, plots=False))
    assert summary["counts"]["failures"] == 0
    assert counts_of(known_store, "canon", "image", "red") == {255: 1800, 0: 600 + 900}
    assert counts_of(known_store, "canon", "image", "green") == {0: 2400, 255: 900}
    assert counts_of(known_store, "canon", "image", "hue") == {0: 1800, 24: 600, 12: 900}  # 0°, 240°, 120°
    assert counts_of(known_store, "canon", "image", "saturation") == {31: 3300}
    assert counts_of(known_store, "p20", "image", "hue") == {}  # grey has no hue
    assert counts_of(known_store, "p20", "image", "saturation") == {0: 2400}
    assert counts_of(known_store, "p20", "image", "value") == {100 * 32 // 255: 2400}
    assert counts_of(known_store, "zed", "image", "hue") == {6: 400}  # yellow, 60°
    # Video colour uses every 10th frame: 0, 10, 20 (red 0, 100, 200), 384 pixels each.
    assert counts_of(known_store, "canon", "video", "red") == {0: 384, 100: 384, 200: 384}

    hours = {(r["media"], r["hour"]): r["scenes"] for r in rows(known_store, "time_of_day") if r["scenes"]}
    assert hours == {("image", 10): 1, ("image", 14): 1, ("video", 9): 1}
    times = {(r["media"], r["scene"]): r["time"] for r in rows(known_store, "scene_times")}
    assert times[("image", "000001")] == datetime(2019, 7, 12, 10, 15)  # earliest camera of the scene
    assert times[("image", "000003")] is None
    assert times[("video", "set01")] == datetime(2019, 7, 12, 9, 29)

    pair = rows(known_store, "depth_density_scene", scene="000003")[0]
    assert (pair["maps"], pair["valid_fraction"]) == (2, 300 / 800)
    assert (pair["min_valid_fraction"], pair["max_valid_fraction"]) == (0.25, 0.5)
    recording = rows(known_store, "depth_density_scene", scene="set01")[0]
    assert recording["maps"] == 25 and recording["valid_fraction"] == pytest.approx(3000 / (25 * 384), abs=0)
    per_frame = (
        connect(known_store)
        .sql("SELECT index, valid_pixels FROM depth_density WHERE media = 'video' ORDER BY index")
        .fetchall()
    )
    assert per_frame == [(k, 10 * k) for k in range(25)]
    hist = {
        (r["media"], r["bin"]): r["count"] for r in rows(known_store, "depth_histogram", camera="zed") if r["count"]
    }
    assert hist == {("image", 2): 100, ("image", 5): 200, ("video", 10): 3000}
    assert rows(known_store, "depth_histogram")[0]["lo_mm"] == 500

    flags = {(r["source"], r["camera"], r["flag"]): (r["count"], r["total"]) for r in rows(known_store, "flag_counts")}
    assert flags == {
        ("images", "canon", "blur"): (2, 2),
        ("images", "canon", "color_cast"): (1, 2),
        ("frames", "canon", "duplicate"): (1, 25),
    }
    assert verify_store(known_store).ok


def test_objects_are_counted_per_scene_class_and_media(known_store, detect_cfg):
    stats_in_process(known_store, StatsConfig(detect=detect_cfg, plots=False))
    # Per analysed image: a cat (its duplicate "dog" removed by class-agnostic NMS, the bird below threshold),
    # plus a person where the mean red is ≥ 0.5: canon 000001 (0.75), the yellow ZED image, canon video frame 20.
    per_scene = {
        (r["media"], r["scene"]): (r["images_analysed"], r["instances"]) for r in rows(known_store, "objects_per_scene")
    }
    assert per_scene == {
        ("image", "000001"): (2, 3),
        ("image", "000002"): (1, 1),
        ("image", "000003"): (1, 2),
        ("video", "set01"): (6, 7),
    }
    classes = {(r["media"], r["class"]): (r["instances"], r["rank"]) for r in rows(known_store, "class_counts")}
    assert classes == {
        ("image", "cat"): (4, 1),
        ("image", "person"): (2, 2),
        ("video", "cat"): (6, 1),
        ("video", "person"): (1, 2),
    }
    summary = {r["media"]: r for r in rows(known_store, "summary")}
    assert summary["image"]["instances_per_scene"] == 2.0 and summary["video"]["instances_per_scene"] == 7.0
    assert summary["image"]["model"] == "known" and len(summary["image"]["model_sha256"]) == 64
    dets = (
        connect(known_store)
        .sql("SELECT class, index, x0, y0, x1, y1, model FROM detections WHERE media = 'video' AND class = 'person'")
        .fetchall()
    )
    assert len(dets) == 1 and dets[0][1] == 20 and dets[0][6] == "known"
    assert dets[0][2:6] == pytest.approx((0.2 * 24, 0.2 * 16, 0.6 * 24, 0.6 * 16), abs=1e-4)  # pixels of the frame


def test_top_k_marks_only_the_most_frequent(known_store, detect_cfg):
    stats_in_process(known_store, StatsConfig(detect=detect_cfg, top_k=1, plots=False))
    top = {(r["media"], r["class"]) for r in rows(known_store, "class_counts") if r["top"]}
    assert top == {("image", "cat"), ("video", "cat")}


def test_rerun_computes_nothing_and_new_data_only_itself(known_store, detect_cfg):
    cfg = StatsConfig(detect=detect_cfg, plots=False)
    first = stats_in_process(known_store, cfg)
    assert first["counts"]["units_planned"] == 12  # 6 arrays × (measure, detect)
    units = Manifests(known_store / "manifests").read("stats_units").num_rows
    again = stats_in_process(known_store, cfg)
    assert again["counts"]["units_planned"] == 0 and again["counts"]["units_skipped_done"] == 12
    assert Manifests(known_store / "manifests").read("stats_units").num_rows == units
    # A new scene arrives: only its units run.
    build_store(known_store, [KnownImage("000004", "canon", solid(10, 10, RED), datetime(2019, 7, 12, 18, 0))], tag="b")
    third = stats_in_process(known_store, cfg)
    assert third["counts"]["units_planned"] == 2
    hours = {(r["media"], r["hour"]): r["scenes"] for r in rows(known_store, "time_of_day") if r["scenes"]}
    assert hours[("image", 18)] == 1
    # A bin count changes: the colour partials are recomputed, the detections are not.
    fourth = stats_in_process(known_store, StatsConfig(detect=detect_cfg, hue_bins=12, plots=False))
    assert (fourth["counts"]["measure_units"], fourth["counts"]["detect_units"]) == (7, 0)
    assert counts_of(known_store, "canon", "image", "hue") == {0: 1800 + 100, 8: 600, 4: 900}


@pytest.mark.slow
def test_incremental_runs_equal_one_run_over_everything(tmp_path, detect_cfg):
    """Partials merged over runs give the same summary tables as computing everything at once."""
    images, videos = known_content()
    cfg = StatsConfig(detect=detect_cfg, plots=False)
    split, whole = tmp_path / "split", tmp_path / "whole"
    build_store(split, images[:2], videos[:1])
    stats_in_process(split, cfg)
    build_store(split, images[2:], videos[1:], tag="late")
    stats_in_process(split, cfg)
    build_store(whole, images, videos)
    stats_in_process(whole, cfg)
    for table in (
        "time_of_day",
        "colour",
        "depth_histogram",
        "depth_density_scene",
        "flag_counts",
        "objects_per_scene",
        "class_counts",
        "summary",
    ):
        a = sorted(map(repr, read_summary(split, table).to_pylist()))
        b = sorted(map(repr, read_summary(whole, table).to_pylist()))
        assert a == b, table


def test_objects_are_skipped_with_a_reason_and_the_rest_still_runs(known_store, tmp_path):
    cfg = StatsConfig(detect=DetectConfig(model_path=str(tmp_path / "missing.onnx")), plots=False)
    summary = stats_in_process(known_store, cfg)
    assert "no such file" in summary["objects_skipped"]
    assert summary["counts"]["detect_units"] == 0 and summary["counts"]["measure_units"] == 6
    assert counts_of(known_store, "canon", "image", "red")[255] == 1800
    assert all(r["model"] is None and r["instances_per_scene"] is None for r in rows(known_store, "summary"))
    off = stats_in_process(known_store, StatsConfig(detect=DetectConfig(enabled=False), plots=False))
    assert "switched off" in off["objects_skipped"]


def test_a_damaged_array_is_a_failure_row_and_the_run_goes_on(known_store, detect_cfg):
    plan = plan_stats(known_store, StatsConfig(detect=detect_cfg, plots=False))
    victim = next(j for j in plan.jobs if j.camera == "p20")
    shard_dir = known_store / "data.zarr" / victim.array / "c"
    for chunk in shard_dir.rglob("*"):
        if chunk.is_file():
            chunk.write_bytes(b"\x00garbage")
    summary = stats_in_process(known_store, StatsConfig(detect=detect_cfg, plots=False))
    assert summary["counts"]["failures"] == 2  # its measure and detect units
    failures = Manifests(known_store / "manifests").read("failures").to_pylist()
    assert {(f["path"], f["stage"]) for f in failures} == {
        (victim.array, "stats_measure"),
        (victim.array, "stats_detect"),
    }
    assert all(f["error_type"] and f["message"] and f["sha256"] == victim.array_sha256 for f in failures)
    assert counts_of(known_store, "canon", "image", "red")[255] == 1800  # the others went on


@pytest.mark.slow
def test_summary_files_are_parquet_with_their_schema(known_store, detect_cfg):
    from piv3etl.store.schema import SUMMARY_TABLES, arrow_schema

    stats_in_process(known_store, StatsConfig(detect=detect_cfg))
    for table in SUMMARY_TABLES:
        stored = pq.read_schema(known_store / "stats" / f"{table}.parquet")
        assert stored.names == arrow_schema(table).names, table
    con = connect(known_store)
    assert con.execute("SELECT sum(scenes) FROM time_of_day WHERE media = 'image'").fetchall() == [(2,)]
    for plot in ("time_of_day", "colour", "depth", "classes_images", "classes_videos"):
        assert (known_store / "stats" / "plots" / f"{plot}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
