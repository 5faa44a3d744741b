"""nerfstudio and LeRobot v3 exports, loaded by the tools' own readers (the readers' venv, tests/export/readers/),
compared frame by frame with the store; the pose conversion against a rendered scene; what a bad request, a
foreign folder and a killed export do."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from piv3etl.cli import app
from piv3etl.data.selection import StoreSelection
from piv3etl.export import lerobot as lerobot_export
from piv3etl.export.lerobot import LeRobotOptions, export_lerobot, rotation_to_quaternion
from piv3etl.export.nerfstudio import NerfstudioOptions, depth_in_other_view, export_nerfstudio, opencv_to_nerfstudio
from tests.export.readers import run_reader
from tests.helpers_video import psnr

pytestmark = pytest.mark.slow
runner = CliRunner(env={"COLUMNS": "400"})


@pytest.fixture(scope="module")
def zed(small_store):
    selection = StoreSelection(small_store)
    return selection, selection.zed_recording("set01"), zarr.open_group(small_store / "data.zarr", mode="r")


def test_nerfstudios_own_dataparser_and_depth_dataset_read_the_stores_frames_depth_and_poses(
    small_store, zed, tmp_path
):
    selection, rec, data = zed
    out = tmp_path / "ns"
    export_nerfstudio(small_store, out, options=NerfstudioOptions(val_every=4, masks=True))
    transforms = json.loads((out / "set01" / "transforms.json").read_text())
    by_file = {f["file_path"]: f for f in transforms["frames"]}
    tracked = [f for f in rec.frames if rec.poses[f["frame_index"]] is not None]
    assert len(by_file) == 2 * len(tracked)  # both eyes of every tracked frame
    samples = [0, 5, len(tracked) // 2]
    read = run_reader("nerfstudio_reader.py", out / "set01", tmp_path / "ns.npz", *samples)

    # The split as written: every 4th instant, both eyes, in val; nothing else, nothing twice.
    assert set(read["val_files"]) == set(transforms["val_filenames"]) and len(read["val_files"]) > 0
    assert set(read["train_files"]) | set(read["val_files"]) == set(by_file)
    assert not set(read["train_files"]) & set(read["val_files"])
    assert int(read["default_train_count"]) == len(read["train_files"])  # the default settings load it too

    frame_shape = data[rec.left].shape
    centre = rec.right_centre_mm
    for i, name in enumerate(read["train_files"]):
        f = by_file[name]
        pose = rec.poses[f["piv3etl_frame_index"]]
        if f["piv3etl_eye"] == "right":
            offset = np.eye(4)
            offset[:3, 3] = centre
            pose = pose @ offset
        np.testing.assert_allclose(read["train_c2w"][i], opencv_to_nerfstudio(pose)[:3], atol=1e-5)
        K = rec.K_left if f["piv3etl_eye"] == "left" else rec.K_right
        np.testing.assert_allclose(read["train_K"][i], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-6)
        assert tuple(read["train_wh"][i]) == (frame_shape[2], frame_shape[1])
    for i in samples:
        f = by_file[read["train_files"][i]]
        row = next(r for r in rec.frames if r["frame_index"] == f["piv3etl_frame_index"])
        eye = rec.left if f["piv3etl_eye"] == "left" else rec.right
        assert np.array_equal(read[f"image_{i}"], data[eye][row["array_index"]])  # lossless
        depth_mm = data[rec.depth][row["array_index"]]
        if f["piv3etl_eye"] == "right":
            depth_mm = depth_in_other_view(depth_mm, rec.K_left, rec.K_right, centre)
        # nerfstudio's depth in metres: our mm times its depth_unit_scale_factor (1e-3) and the dataparser's scale.
        np.testing.assert_allclose(read[f"depth_{i}"], depth_mm * 1e-3 * float(read["dataparser_scale"]), rtol=1e-6)


def test_a_photo_scenes_zed_pair_is_a_two_view_dataset_with_both_measured_depths(small_store, tmp_path):
    selection = StoreSelection(small_store)
    (scene,) = selection.photo_scenes
    (pair,) = selection.zed_pairs(scene)
    out = tmp_path / "ns"
    report = export_nerfstudio(small_store, out, scenes=[scene], options=NerfstudioOptions(masks=True))
    assert set(report.written) == {f"photo-{scene}"}  # --scene alone: no video set
    read = run_reader("nerfstudio_reader.py", out / f"photo-{scene}", tmp_path / "pair.npz", 0, 1)
    data = zarr.open_group(small_store / "data.zarr", mode="r")
    assert list(read["train_files"]) == [f"images/left_{pair.pair_index}.png", f"images/right_{pair.pair_index}.png"]
    np.testing.assert_allclose(read["train_c2w"][0], np.eye(4)[:3], atol=1e-12)  # the left camera is the world
    np.testing.assert_allclose(read["train_c2w"][1][:, 3], opencv_to_nerfstudio(np.eye(4))[:3, 3] + [0.12, 0, 0])
    for i, (image, depth, valid) in enumerate(
        ((pair.left, pair.depth_left, pair.valid_left), (pair.right, pair.depth_right, pair.valid_right))
    ):
        assert np.array_equal(read[f"image_{i}"], data[image][...])
        np.testing.assert_allclose(read[f"depth_{i}"], data[depth][...] * 1e-3 * float(read["dataparser_scale"]))
        mask = cv2.imread(str(out / f"photo-{scene}" / "masks" / Path(read["train_files"][i]).name), -1)
        assert np.array_equal(mask > 0, data[valid][...] > 0)


def test_lerobots_own_dataset_reads_the_stores_frames_depth_state_and_timestamps(small_store, zed, tmp_path):
    selection, rec, data = zed
    out = tmp_path / "lr"
    export_lerobot(small_store, out)
    video_set = selection.video_set("set01")
    n = video_set.grid_frames
    samples = [0, 1, n // 2, n - 1]
    read = run_reader("lerobot_reader.py", out, tmp_path / "lr.npz", *samples)
    assert int(read["num_episodes"]) == 1 and int(read["num_frames"]) == n
    fps = int(read["fps"])
    assert fps == round(video_set.grid_fps)
    assert set(read["video_keys"]) == set(lerobot_export.VIDEO_KEYS)
    assert "observation.depth.zed_left" in set(read["camera_keys"]) and "observation.state" in set(read["stats_keys"])
    rows = {c: video_set.tracks[c].rows() for c in ("canon", "p20", "zed")}
    first_tracked = next(rec.poses[r["frame_index"]] for r in rows["zed"] if rec.poses[r["frame_index"]] is not None)
    for i in samples:
        assert read[f"{i}/frame_index"] == i and read[f"{i}/index"] == i and str(read[f"{i}/task"]) == "set01"
        assert abs(float(read[f"{i}/timestamp"]) - i / fps) < 1e-6
        for key, (camera, name) in lerobot_export.VIDEO_KEYS.items():
            row = rows[camera][i]
            array = row["array"] if name == "frames" else row["array"].rsplit("/", 1)[0] + "/" + name
            truth = data[array][row["array_index"]]
            got = np.round(read[f"{i}/{key}"].transpose(1, 2, 0) * 255).astype(np.uint8)
            assert got.shape == truth.shape and psnr(got, truth) >= 40.0, (key, i, psnr(got, truth))
        depth = read[f"{i}/observation.depth.zed_left"][0].astype(np.uint16)
        assert np.array_equal(depth, data[rec.depth][rows["zed"][i]["array_index"]])  # lossless
        np.testing.assert_allclose(
            read[f"{i}/source.pts_s"], [rows[c][i]["pts_s"] for c in ("canon", "p20", "zed")], atol=1e-5
        )
        assert list(read[f"{i}/source.frame_index"]) == [rows[c][i]["frame_index"] for c in ("canon", "p20", "zed")]
        pose = rec.poses[rows["zed"][i]["frame_index"]]
        if pose is not None:
            rel = np.linalg.inv(first_tracked) @ pose
            state = read[f"{i}/observation.state"]
            np.testing.assert_allclose(state[:3], rel[:3, 3] / 1000, atol=1e-5)
            q = rotation_to_quaternion(rel[:3, :3])
            assert min(np.abs(state[3:] - q).max(), np.abs(state[3:] + q).max()) < 1e-5


def _look_at(centre: np.ndarray, target: np.ndarray, down: np.ndarray) -> np.ndarray:
    """Our camera-to-world (x right, y down, z forward) at ``centre`` looking at ``target``."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = centre
    return pose


def test_a_rendered_trajectory_projects_to_the_same_pixels_in_nerfstudios_convention():
    """Cameras circling a scene (our world: y down, mm). Each scene point is rendered by our pinhole model and by
    nerfstudio's (OpenGL: the camera looks along −z, image v grows downwards as y falls), with the pose converted:
    the pixels agree, and the camera centre and viewing direction are the truth in nerfstudio's frame (y up)."""
    rng = np.random.default_rng(0)
    target = np.array([0.0, 200.0, 3000.0])
    points = target + rng.uniform(-500, 500, (50, 3))
    fx, fy, cx, cy = 700.0, 710.0, 320.0, 240.0
    for angle in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        centre = target + np.array([2000 * np.sin(angle), -400.0, -2000 * np.cos(angle)])
        ours = _look_at(centre, target, np.array([0.0, 1.0, 0.0]))
        cam = (np.linalg.inv(ours) @ np.c_[points, np.ones(len(points))].T)[:3]
        u_ours, v_ours = fx * cam[0] / cam[2] + cx, fy * cam[1] / cam[2] + cy

        ns = opencv_to_nerfstudio(ours)
        world_ns = np.c_[points[:, 0], -points[:, 1], -points[:, 2]] / 1000.0  # the same points, y up, metres
        cam_ns = (np.linalg.inv(ns) @ np.c_[world_ns, np.ones(len(points))].T)[:3]
        assert (cam_ns[2] < 0).all()  # in front of an OpenGL camera is −z
        u_ns, v_ns = fx * cam_ns[0] / -cam_ns[2] + cx, -fy * cam_ns[1] / -cam_ns[2] + cy
        np.testing.assert_allclose(u_ns, u_ours, atol=1e-6)
        np.testing.assert_allclose(v_ns, v_ours, atol=1e-6)

        np.testing.assert_allclose(ns[:3, 3], [centre[0] / 1000, -centre[1] / 1000, -centre[2] / 1000], atol=1e-12)
        look = (target - centre) / np.linalg.norm(target - centre)
        np.testing.assert_allclose(-ns[:3, 2], [look[0], -look[1], -look[2]], atol=1e-12)
        assert ns[:3, 1] @ np.array([0.0, 1.0, 0.0]) > 0.9  # the camera's up is the world's up (level cameras)


def test_right_eye_depth_is_the_left_depth_seen_from_the_baseline():
    K = np.array([[500.0, 0, 100], [0, 500.0, 50], [0, 0, 1]])
    left = np.zeros((100, 200), np.uint16)
    left[:, 100:] = 2000  # a wall 2 m away on the right half…
    left[40:60, 120:140] = 1000  # …and a closer box in front of it
    right = depth_in_other_view(left, K, K, np.array([100.0, 0, 0]))
    # Disparity f·B/Z: 25 px for the wall, 50 px for the box. Where both land the box, nearer, wins; the wall the
    # box hid from the left eye has no depth in the right view (0), however visible it is there.
    expected = np.zeros(200, np.uint16)
    expected[75:175] = 2000
    assert np.array_equal(right[10], expected)
    expected[70:90] = 1000
    expected[95:115] = 0
    assert np.array_equal(right[50], expected)


def test_quaternions_are_unit_and_rebuild_the_rotation():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x, y, z, w = q
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        got = rotation_to_quaternion(R)
        assert abs(np.linalg.norm(got) - 1) < 1e-12 and got[3] >= 0
        np.testing.assert_allclose(got, q if w >= 0 else -q, atol=1e-9)


def test_an_unknown_set_a_set_without_zed_and_a_foreign_folder_exit_2_naming_what_to_do(small_store, tmp_path):
    res = runner.invoke(
        app, ["export", str(small_store), str(tmp_path / "a"), "--layout", "nerfstudio", "--set", "set7"]
    )
    assert res.exit_code == 2 and "no video set set7" in res.output and "its sets: set01" in res.output
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    for layout in ("nerfstudio", "lerobot", "piv3cams"):
        res = runner.invoke(app, ["export", str(small_store), str(foreign), "--layout", layout])
        assert (
            res.exit_code == 2 and "not a " + layout + " export of ours" in res.output and "--overwrite" in res.output
        )
    assert (foreign / "notes.txt").read_text() == "keep me"
    res = runner.invoke(app, ["export", str(small_store), str(foreign), "--layout", "lerobot", "--overwrite"])
    assert res.exit_code == 0, res.output
    assert not (foreign / "notes.txt").exists() and (foreign / "meta" / "info.json").is_file()
    # A lerobot export is not a nerfstudio one: refused the same way.
    res = runner.invoke(app, ["export", str(small_store), str(foreign), "--layout", "nerfstudio"])
    assert res.exit_code == 2 and "holds a lerobot export" in res.output


def test_a_set_without_poses_is_refused_by_name_and_skipped_otherwise(small_store, tmp_path, monkeypatch):
    from piv3etl.errors import ExportSelectionError

    monkeypatch.setattr(StoreSelection, "zed_recording", _without_poses(StoreSelection.zed_recording))
    with pytest.raises(ExportSelectionError, match="set set01: .*no tracked pose"):
        export_nerfstudio(small_store, tmp_path / "a", sets=["set01"])
    with pytest.raises(ExportSelectionError, match="no set of .* can be a LeRobot episode: set01: .*no tracked pose"):
        export_lerobot(small_store, tmp_path / "b")
    report = export_nerfstudio(small_store, tmp_path / "c")
    assert "no tracked pose" in report.skipped_sets["set01"] and "set01" not in report.written


def _without_poses(zed_recording):
    def wrapped(self, scene):
        self._tables = {**self._tables, "poses": []}
        return zed_recording(self, scene)

    return wrapped


def test_a_killed_export_leaves_the_previous_complete_one_and_the_rerun_completes(small_store, tmp_path, monkeypatch):
    out = tmp_path / "lr"
    export_lerobot(small_store, out, options=LeRobotOptions(crf=23))
    info_before = (out / "meta" / "info.json").read_text()
    calls = {"n": 0}
    real = lerobot_export.encode_video

    def dies_on_the_third_camera(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # as a kill would stop it: mid-encode
        return real(*args, **kwargs)

    monkeypatch.setattr(lerobot_export, "encode_video", dies_on_the_third_camera)
    with pytest.raises(KeyboardInterrupt):
        export_lerobot(small_store, out, options=LeRobotOptions(crf=15))
    # The previous export is whole: its info.json names files that are all there, nothing staged is visible.
    assert (out / "meta" / "info.json").read_text() == info_before
    assert not list(out.glob(".*.partial"))
    for rel in _named_files(out):
        assert (out / rel).is_file(), rel
    monkeypatch.setattr(lerobot_export, "encode_video", real)
    report = export_lerobot(small_store, out, options=LeRobotOptions(crf=15))
    assert report.written == {"set01": 5} and json.loads((out / "piv3etl.json").read_text())["options"]["crf"] == 15
    for rel in _named_files(out):
        assert (out / rel).is_file(), rel

    # nerfstudio: a set's folder is replaced whole or not at all.
    ns = tmp_path / "ns"
    export_nerfstudio(small_store, ns)
    before = (ns / "set01" / "transforms.json").read_text()
    monkeypatch.setattr("piv3etl.export.folders.write_png", _dies_after(40))
    with pytest.raises(KeyboardInterrupt):
        export_nerfstudio(small_store, ns, options=NerfstudioOptions(every=2))
    assert (ns / "set01" / "transforms.json").read_text() == before
    assert all((ns / "set01" / f["file_path"]).is_file() for f in json.loads(before)["frames"])


def _dies_after(n: int):
    from piv3etl.export.folders import write_png

    count = {"n": 0}

    def write(path, image, params=None):
        count["n"] += 1
        if count["n"] > n:
            raise KeyboardInterrupt
        write_png(path, image, params)

    return write


def _named_files(out: Path) -> list[str]:
    import pyarrow.parquet as pq

    info = json.loads((out / "meta" / "info.json").read_text())
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    names = []
    for ep in episodes:
        names.append(info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]))
        for key, ft in info["features"].items():
            if ft["dtype"] == "video":
                names.append(
                    info["video_path"].format(
                        video_key=key,
                        chunk_index=ep[f"videos/{key}/chunk_index"],
                        file_index=ep[f"videos/{key}/file_index"],
                    )
                )
    return names


def test_scaled_exports_scale_the_intrinsics_with_the_frames(small_store, zed, tmp_path):
    _, rec, _ = zed
    export_nerfstudio(small_store, tmp_path / "ns", options=NerfstudioOptions(max_side=160, every=10, right=False))
    t = json.loads((tmp_path / "ns" / "set01" / "transforms.json").read_text())
    s = t["w"] / rec.width
    assert t["w"] == 160 and abs(t["fl_x"] - rec.K_left[0, 0] * s) < 1e-9
    assert abs(t["cx"] - ((rec.K_left[0, 2] + 0.5) * s - 0.5)) < 1e-9
    assert {f["piv3etl_eye"] for f in t["frames"]} == {"left"}
    export_lerobot(small_store, tmp_path / "lr", options=LeRobotOptions(max_side=160))
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    assert all(max(ft["shape"][:2]) <= 160 for ft in info["features"].values() if ft["dtype"] in ("video", "image"))
    shutil.rmtree(tmp_path / "lr")
