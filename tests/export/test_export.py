"""PIV3CAMS export (aligned, trimmed frames as PNG; photos as JPEG) and re-alignment of a set after a changed
override: only the set is redone, frames rows are replaced (not duplicated), the export follows."""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr

from piv3etl.config import IngestConfig
from piv3etl.data.selection import grid_choice
from piv3etl.decode.zed_calib import read_calibration
from piv3etl.errors import ExportSelectionError
from piv3etl.export.lerobot import export_lerobot
from piv3etl.export.nerfstudio import NerfstudioOptions, export_nerfstudio
from piv3etl.export.piv3cams import export_piv3cams
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.manifest import Manifests
from piv3etl.store.query import connect
from piv3etl.store.verify import verify_store
from tests.export.readers import run_reader

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

NO_LIMITS = {"min_clip_s": None, "max_clip_s": None}


@pytest.fixture(scope="module")
def aligned_store(tmp_path_factory):
    from piv3etl.sample import make_sample

    root = tmp_path_factory.mktemp("export")
    truth = make_sample(root / "capture", scenes=2, seed=3, video_sets=2)
    ingest_in_process(root / "capture", root / "store", IngestConfig.from_dict({"align": NO_LIMITS}))
    return root, truth


def test_export_layout_and_content(aligned_store, tmp_path):
    root, truth = aligned_store
    out = tmp_path / "out"
    report = export_piv3cams(root / "store", out)
    m = Manifests(root / "store" / "manifests")
    alignment = {(r["scene"], r["camera"]): r for r in m.read("alignment").to_pylist()}
    frames = m.read("frames").to_pylist()
    data = zarr.open_group(root / "store" / "data.zarr", mode="r")
    for video_set in truth["videos"]:
        scene = video_set["set"]
        grid_frames = alignment[(scene, "canon")]["grid_frames"]
        for cam, sub in (("canon", "canon_frames"), ("p20", "p20_frames"), ("zed", "zed_frames/left")):
            folder = out / "VIDEO_DATA" / "Frames" / scene / sub
            pngs = sorted(folder.glob("*.png"))
            assert [p.name for p in pngs[:2]] == ["000001.png", "000002.png"]
            assert len(pngs) == grid_frames == report.written[f"VIDEO_DATA/Frames/{scene}/{sub}"]
            info = json.loads((folder / "export.json").read_text())
            a = alignment[(scene, cam)]
            rows = {f["frame_index"]: f for f in frames if f["scene"] == scene and f["camera"] == cam}
            # File n shows the frame nearest grid point n − 1 on the common timeline…
            for n in (0, grid_frames // 2, grid_frames - 1):
                row = rows[info["frame_index"][n]]
                t = row["pts_s"] + a["offset_s"] - (a["overlap_start_s"] + n / a["grid_fps"])
                assert abs(t) <= 1.0 / a["grid_fps"], (cam, n, t)
            # …losslessly.
            n = grid_frames // 3
            row = rows[info["frame_index"][n]]
            png = cv2.cvtColor(cv2.imread(str(pngs[n])), cv2.COLOR_BGR2RGB)
            assert np.array_equal(png, data[row["array"]][row["array_index"]])
    compressed = out / "IMAGE_DATA" / "Compressed"
    photos = {p.relative_to(out).as_posix() for folder in ("Canon", "P20") for p in (compressed / folder).iterdir()}
    expected = {
        f"IMAGE_DATA/Compressed/Canon/Canon_{r['pair_index']}.JPG"
        if r["camera"] == "canon"
        else f"IMAGE_DATA/Compressed/P20/P20_{r['pair_index']}.jpg"
        for r in m.read("images").to_pylist()
        if r["camera"] != "zed"
    }
    assert photos == expected
    zed_files = {p.relative_to(out).as_posix() for p in (compressed / "ZED").rglob("*.png")}
    assert len(zed_files) == 5 * len(truth["stereo"]) and (out / "IMAGE_DATA" / "RAW" / "calib.txt").exists()
    video_folders = {k for k in report.written if k.startswith("VIDEO_DATA")}
    again = export_piv3cams(root / "store", out)
    assert again.written == {}
    assert set(again.skipped_existing) == video_folders | photos | zed_files | {"IMAGE_DATA/RAW/calib.txt"}
    with pytest.raises(ExportSelectionError, match="no video set set99 .*its sets: set01, set02"):
        export_piv3cams(root / "store", out, sets=["set99"])


def test_grid_choice_fills_gaps_with_the_nearest_frame():
    pts = np.array([0.0, 1 / 30, 3 / 30, 4 / 30])  # frame for grid point 2 was dropped
    chosen, filled = grid_choice(pts, [0, 1, 3, 4], 0.0, 0.0, 30.0, 5)
    assert filled == 1 and chosen.tolist()[:2] == [0, 1] and chosen[3] == 2 and chosen[2] in (1, 2)


def test_changed_override_realigns_only_that_set(aligned_store, tmp_path):
    import shutil

    root, truth = aligned_store
    store = tmp_path / "store"
    shutil.copytree(root / "store", store)
    out = tmp_path / "out"
    export_piv3cams(store, out)
    export_lerobot(store, tmp_path / "lerobot")
    export_nerfstudio(store, tmp_path / "nerfstudio", options=NerfstudioOptions(every=4))
    videos_before = _inodes(tmp_path / "lerobot" / "videos")
    before = Manifests(store / "manifests").read("frames").to_pylist()
    first = truth["videos"][0]["set"]
    cfg = IngestConfig.from_dict({"align": {**NO_LIMITS, "offsets": {first: {"p20": 0.1}}}})
    summary = ingest_in_process(root / "capture", store, cfg)
    assert summary["counts"]["videos_written"] == 0 and summary["counts"]["sets_aligned"] == 1
    m = Manifests(store / "manifests")
    after = m.read("frames").to_pylist()
    assert len(after) == len(before), "re-aligned rows replace the old ones"
    con = connect(store)
    assert con.execute("SELECT count(*) FROM frames").fetchone()[0] == len(after)
    n_videos = sum(len(v["paths"]) for v in truth["videos"])
    assert con.execute("SELECT count(*) FROM alignment").fetchone()[0] == m.read("alignment").num_rows == n_videos
    p20 = con.execute("SELECT method, offset_s FROM alignment WHERE scene = ? AND camera = 'p20'", [first]).fetchone()
    assert p20 == ("override", 0.1)
    changed = {
        (f["scene"], f["camera"])
        for f, g in zip(
            sorted(before, key=lambda f: (f["cache_key"], f["frame_index"])),
            sorted(after, key=lambda f: (f["cache_key"], f["frame_index"])),
        )
        if f["aligned_index"] != g["aligned_index"]
    }
    assert changed and {scene for scene, _ in changed} == {first}
    assert ingest_in_process(root / "capture", store, cfg)["counts"]["sets_aligned"] == 0, "nothing left to do"
    report = export_piv3cams(store, out)
    assert set(report.written) == {
        f"VIDEO_DATA/Frames/{first}/{folder}"
        for folder in ("canon_frames", "p20_frames", "zed_frames/left", "zed_frames/depth", "zed_frames/pose.txt")
    }
    assert verify_store(store).ok

    # LeRobot: only the re-aligned set's episode is encoded again (its 4 videos and its data file); the other's
    # videos are the same files (renamed at most, were its position to move), its rows at most re-indexed.
    again = export_lerobot(store, tmp_path / "lerobot")
    second = truth["videos"][1]["set"]
    assert again.written.get(first) == 5 and set(again.written) <= {first, f"{second} (re-indexed)"}
    videos_after = _inodes(tmp_path / "lerobot" / "videos")
    episode = json.loads((tmp_path / "lerobot" / "piv3etl.json").read_text())["episodes"]
    assert [e["set"] for e in episode] == [first, second]
    kept = {i for p, i in videos_before.items() if "file-001" in p}
    assert kept == {i for p, i in videos_after.items() if "file-001" in p}, "the other set's MP4s were not re-encoded"
    assert not {i for p, i in videos_before.items() if "file-000" in p} & set(videos_after.values())
    read = run_reader("lerobot_reader.py", tmp_path / "lerobot", tmp_path / "lr.npz", 0, episode[1]["from_index"])
    assert int(read["num_episodes"]) == 2 and int(read["num_frames"]) == sum(e["length"] for e in episode)
    assert read[f"{episode[1]['from_index']}/episode_index"] == 1
    assert str(read[f"{episode[1]['from_index']}/task"]) == second
    # nerfstudio reads only the ZED recording (its frames and poses), which re-alignment does not change.
    assert export_nerfstudio(store, tmp_path / "nerfstudio", options=NerfstudioOptions(every=4)).written == {}


def _inodes(folder: Path) -> dict[str, int]:
    return {p.relative_to(folder).as_posix(): p.stat().st_ino for p in folder.rglob("*.mp4")}


def _documented_layout() -> set[str]:
    text = (Path(__file__).resolve().parents[2] / "docs" / "export.md").read_text()
    block = text.split("<!-- export-layout -->", 1)[1].split("```text\n", 1)[1].split("```", 1)[0]
    return {line.strip() for line in block.splitlines() if line.strip()}


def test_the_layout_docs_export_md_lists_is_exactly_what_the_exporter_writes(aligned_store, tmp_path):
    root, _ = aligned_store
    out = tmp_path / "out"
    export_piv3cams(root / "store", out)
    written = {
        re.sub(r"set\d+", "setNN", re.sub(r"\d{6}", "NNNNNN", p.relative_to(out).as_posix()))
        for p in out.rglob("*")
        if p.is_file()
    }
    assert written == _documented_layout()


def test_pose_txt_is_the_poses_table_rebased_to_the_first_exported_frame(aligned_store, tmp_path):
    """docs/export.md: pose_table(n) = pose_table(first) @ pose_txt(n), first = export.json's frame_index[0]."""
    root, truth = aligned_store
    out = tmp_path / "out"
    export_piv3cams(root / "store", out)
    m = Manifests(root / "store" / "manifests")
    scene = truth["videos"][0]["set"]
    (key,) = [a["cache_key"] for a in m.read("alignment").to_pylist() if (a["scene"], a["camera"]) == (scene, "zed")]
    # frame_index counts per recording: the poses of this set's ZED recording only
    poses = {
        r["frame_index"]: np.reshape(r["pose"], (4, 4)) for r in m.read("poses").to_pylist() if r["cache_key"] == key
    }
    zed = out / "VIDEO_DATA" / "Frames" / scene / "zed_frames"
    frame_index = json.loads((zed / "left" / "export.json").read_text())["frame_index"]
    lines = (zed / "pose.txt").read_text().splitlines()
    assert len(lines) == len(frame_index) and read_calibration(zed / "calib.txt")  # `piv3etl calib` reads it
    assert frame_index[0] > 0  # the clip is trimmed: the two worlds differ, so the relation is tested
    first = poses[frame_index[0]]
    for n in (0, len(lines) // 2, len(lines) - 1):
        number, *values = lines[n].split()
        pose_txt = np.vstack([np.reshape([float(v) for v in values], (3, 4)), [0, 0, 0, 1]])
        assert number == f"{n + 1:06d}"
        np.testing.assert_allclose(first @ pose_txt, poses[frame_index[n]], atol=1e-3)
