"""Set alignment from frames rows: combination rules, overrides, trimming, clip limits, the common grid."""

import numpy as np
import pytest

from piv3etl.config import AlignConfig
from piv3etl.derive.align import MotionTracker, Offset
from piv3etl.errors import AlignmentError, ConfigError, InputError
from piv3etl.ingest.alignment import Grid, _combine, align_set, alignment_key, common_grid, grid_positions
from piv3etl.sample.rig import Rig

CANON_FPS, P20_FPS = 30000 / 1001, 29.76
NO_LIMITS = AlignConfig(min_clip_s=None, max_clip_s=None)


def _recording(rig, camera, start_s, fps, seconds=4.0, size=(160, 90), zoom=1.0, audio=False):
    tracker = MotionTracker()
    frames = []
    for i, (t, image) in enumerate(rig.record(start_s=start_s, fps=fps, seconds=seconds, size=size, zoom=zoom)):
        shift = tracker.update(t, image)
        frames.append(
            {
                "frame_index": i,
                "pts_s": t,
                "flags": [],
                "motion_x": shift and shift[0],
                "motion_y": shift and shift[1],
                "cache_key": camera,
            }
        )
    video = {
        "camera": camera,
        "source_path": f"{camera}.mp4",
        "source_sha256": "0" * 64,
        "cache_key": camera,
        "fps": fps,
        "has_audio": audio,
    }
    return video, frames


def _set(rig, offsets, **kw):
    videos, frames = [], {}
    for camera, (k, fps) in offsets.items():
        v, f = _recording(rig, camera, 1.0 + k / CANON_FPS, fps, **kw)
        videos.append(v)
        frames[camera] = f
    return videos, frames


def test_three_cameras_aligned_and_trimmed_to_the_common_overlap():
    rig = Rig.make(11, duration_s=8)
    videos, frames = _set(rig, {"p20": (6, P20_FPS), "canon": (0, CANON_FPS), "zed": (-9, 30.0)})
    rows, new = align_set("set01", videos, frames, NO_LIMITS, "k", "run")
    by_cam = {r["camera"]: r for r in rows}
    assert by_cam["canon"]["method"] == "reference" and by_cam["canon"]["offset_s"] == 0
    for cam, k in (("p20", 6), ("zed", -9)):
        r = by_cam[cam]
        assert r["status"] == "ok" and r["method"] == "motion", r
        assert abs(r["offset_frames"] - k) <= 1.0, r
    # The overlap starts when the last camera (the P20, 6 frames late) starts and ends with the first to stop.
    grid = by_cam["canon"]
    assert abs(grid["overlap_start_s"] - 6 / CANON_FPS) < 1.5 / CANON_FPS
    assert {r["grid_frames"] for r in rows} == {grid["grid_frames"]}
    for rows_of in new.values():
        idx = [f["aligned_index"] for f in rows_of if f["aligned_index"] is not None]
        assert len(idx) == len(set(idx)) and min(idx) >= 0 and max(idx) < grid["grid_frames"]
        assert idx == sorted(idx), "aligned_index follows time"
        assert all(f["run_id"] == "run" for f in rows_of)
    # The Canon is the grid's own rate: it fills every grid point; the 29.76 fps P20 misses about 1 in 140.
    assert by_cam["canon"]["grid_gaps"] == 0 and by_cam["p20"]["grid_gaps"] <= 2


def test_unrelated_video_is_flagged_and_not_aligned():
    videos, frames = _set(Rig.make(1, duration_s=8), {"canon": (0, CANON_FPS)})
    other, other_frames = _recording(Rig.make(101, duration_s=8), "p20", 1.0, P20_FPS, size=(128, 96))
    rows, new = align_set("set01", videos + [other], {**frames, "p20": other_frames}, NO_LIMITS, "k", "run")
    p20 = next(r for r in rows if r["camera"] == "p20")
    assert p20["status"] == "low_confidence" and "low_confidence" in p20["flags"]
    assert p20["confidence"] < NO_LIMITS.min_confidence and "align.offsets" in p20["message"]
    assert all(f["aligned_index"] is None for f in new["p20"])
    assert any(f["aligned_index"] is not None for f in new["canon"]), "the reference keeps its grid"


def test_override_replaces_the_estimate_and_changes_the_key():
    rig = Rig.make(2, duration_s=8)
    videos, frames = _set(rig, {"canon": (0, CANON_FPS), "p20": (4, P20_FPS)})
    cfg = NO_LIMITS.with_offset("set01", "p20", 0.5)
    rows, _ = align_set("set01", videos, frames, cfg, "k", "run")
    p20 = next(r for r in rows if r["camera"] == "p20")
    assert (p20["method"], p20["offset_s"], p20["status"]) == ("override", 0.5, "ok")
    assert alignment_key("set01", ["a", "b"], cfg) != alignment_key("set01", ["a", "b"], NO_LIMITS)
    # another set's override does not touch this set's key
    assert alignment_key("set02", ["a"], cfg) == alignment_key("set02", ["a"], NO_LIMITS)
    assert alignment_key("set01", ["b", "a"], NO_LIMITS) == alignment_key("set01", ["a", "b"], NO_LIMITS)


def test_audio_and_motion_combined_and_their_disagreement_flagged():
    cfg = AlignConfig()
    audio, motion = Offset(0.1001, 0.9, "audio"), Offset(0.1, 0.8, "motion")
    both = _combine(motion, audio, [], cfg, 30.0)
    assert (both.method, both.offset_s, both.status) == ("audio+motion", 0.1001, "ok")
    apart = _combine(Offset(0.3, 0.8, "motion"), audio, [], cfg, 30.0)
    assert apart.status == "low_confidence" and "methods_disagree" in apart.flags and "disagree" in apart.message
    weak_audio = _combine(motion, Offset(0.4, 0.2, "audio"), [], cfg, 30.0)
    assert (weak_audio.method, weak_audio.status) == ("motion", "ok")
    nothing = _combine(None, None, ["motion: too few frames"], cfg, 30.0)
    assert nothing.status == "unaligned" and nothing.offset_s is None and "too few" in nothing.message


def test_audio_used_when_present():
    rig = Rig.make(3, duration_s=8)
    videos, frames = _set(rig, {"canon": (0, CANON_FPS), "p20": (-7, P20_FPS)}, audio=True)
    rate = 16000
    rng = np.random.default_rng(0)
    field = rng.normal(size=rate * 12).astype(np.float32)
    starts = {"canon": 1.0, "p20": 1.0 - 7 / CANON_FPS}

    def sound(video):
        a = int(starts[video["camera"]] * rate)
        return field[a : a + 4 * rate]

    rows, _ = align_set("set01", videos, frames, NO_LIMITS, "k", "run", audio=sound)
    p20 = next(r for r in rows if r["camera"] == "p20")
    assert p20["method"] == "audio+motion" and abs(p20["audio_offset_s"] - (-7 / CANON_FPS)) < 1 / rate

    def broken(video):
        raise InputError(f"{video['source_path']}: no decodable audio track")

    rows, _ = align_set("set01", videos, frames, NO_LIMITS, "k", "run", audio=broken)
    p20 = next(r for r in rows if r["camera"] == "p20")
    assert p20["method"] == "motion" and p20["audio_offset_s"] is None and "no decodable audio" in p20["message"]


def test_clip_limits():
    limits = AlignConfig(min_clip_s=25.0, max_clip_s=50.0)
    short = common_grid([(0.0, 10.0), (0.2, 12.0)], 30.0, limits)
    assert short.frames == 0 and short.flags == ("clip_too_short",) and short.seconds == pytest.approx(9.8)
    long = common_grid([(0.0, 80.0), (1.0, 90.0)], 30.0, limits)
    assert long.flags == ("clip_capped",) and long.seconds == 50.0 and long.frames == 50 * 30 + 1
    assert common_grid([(0.0, 1.0), (2.0, 3.0)], 30.0, limits).flags == ("no_overlap",)
    videos, frames = _set(Rig.make(4, duration_s=8), {"canon": (0, CANON_FPS), "p20": (3, P20_FPS)})
    rows, new = align_set("set01", videos, frames, limits, "k", "run")
    assert {r["status"] for r in rows} == {"too_short"} and "min_clip_s" in rows[0]["message"]
    assert "--no-clip-limits" in rows[0]["message"]  # the message says how to align short clips
    assert all(f["aligned_index"] is None for fs in new.values() for f in fs)
    with pytest.raises(ConfigError):
        AlignConfig(min_clip_s=60, max_clip_s=50)


def test_grid_positions_nearest_frame_keeps_a_shared_grid_point():
    grid = Grid(start_s=0.0, seconds=1.0, frames=31, flags=())
    pts = np.array([0.0, 0.010, 0.034, 0.5, 2.0, -0.1])  # two frames round to grid point 0; two outside
    idx = grid_positions(pts, 0.0, grid, 30.0)
    assert idx.tolist() == [0, -2, 1, 15, -1, -1]


def test_bad_inputs_of_the_set():
    with pytest.raises(AlignmentError):
        align_set("set01", [], {}, NO_LIMITS, "k", "run")
    with pytest.raises(ConfigError):
        AlignConfig(offsets={"set01": {"gopro": 0.1}})
    with pytest.raises(ConfigError):
        AlignConfig(reference_cameras=("nikon",))
