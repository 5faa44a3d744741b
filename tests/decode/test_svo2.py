"""SVO2 (MCAP) recordings without the vendor SDK: H.264 and H.265 round trips with exact nanosecond stamps,
damaged and foreign files, SVO v1, and a ZED recording inside ingest (left/right arrays, alignment cue)."""

import numpy as np
import pytest

from piv3etl.config import IngestConfig
from piv3etl.decode.svo2 import Svo2Reader, probe_svo2
from piv3etl.errors import CorruptInputError
from piv3etl.ingest.run import ingest_in_process
from piv3etl.sample.stereo import make_spec, render_pair
from piv3etl.sample.svo2 import write_svo2
from piv3etl.store.manifest import Manifests

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

SIZE = (320, 180)


@pytest.fixture(scope="module")
def pairs():
    return [render_pair(make_spec(k, size=SIZE, focal_px=170.0))[:2] for k in range(24)]


def _psnr(a, b):
    """Of the luma: the recording is 4:2:0, so chroma of a random texture is halved by design."""
    import cv2

    a, b = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64) for x in (a, b))
    return 10 * np.log10(255**2 / np.mean((a - b) ** 2))


@pytest.mark.parametrize("codec", ["hevc", "h264"])
def test_round_trip(tmp_path, pairs, codec):
    path = tmp_path / "rec.svo2"
    stamps = write_svo2(path, pairs, size=SIZE, fps=30, serial=4242, codec=codec)
    info = probe_svo2(path)
    assert (info.serial, info.width, info.height, info.fps, info.codec) == (4242, 320, 180, 30.0, codec)
    with Svo2Reader(path) as reader:
        frames = list(reader.frames())
    assert reader.error is None and len(frames) == len(pairs)
    assert [f.timestamp_ns for f in frames] == stamps and [f.index for f in frames] == list(range(len(pairs)))
    for frame, (left, right) in zip(frames[::7], pairs[::7]):
        assert frame.left.shape == (180, 320, 3) and _psnr(frame.left, left) > 30 and _psnr(frame.right, right) > 30


def test_damaged_and_foreign_files(tmp_path, pairs):
    path = tmp_path / "rec.svo2"
    write_svo2(path, pairs, size=SIZE)
    data = path.read_bytes()
    cut = tmp_path / "cut.svo2"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with Svo2Reader(cut) as reader:
        frames = list(reader.frames())
    assert 0 < len(frames) < len(pairs) and "damaged after the frames read so far" in str(reader.error)
    from mcap.writer import Writer

    foreign = tmp_path / "other.mcap"
    with open(foreign, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.add_message(w.register_channel("/imu", "json", 0), 1, b"{}", 1)
        w.finish()
    with pytest.raises(CorruptInputError, match="without an svo_header"):
        probe_svo2(foreign)


def test_zed_recordings_in_ingest(tmp_path, pairs):
    folder = tmp_path / "cap" / "VIDEO_DATA" / "RAW" / "set01"
    folder.mkdir(parents=True)
    write_svo2(folder / "ZED_01.svo2", pairs, size=SIZE)
    (folder / "ZED_02.svo").write_bytes(np.random.default_rng(0).bytes(4096))  # SVO v1: no public signature
    ingest_in_process(
        tmp_path / "cap",
        tmp_path / "store",
        IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}),
    )
    m = Manifests(tmp_path / "store" / "manifests")
    (video,) = m.read("videos").to_pylist()
    assert (video["camera"], video["frame_count"], video["width"], video["fps"]) == ("zed", 24, 320, 30.0)
    assert "not rectified" in video["decoder_warnings"][0], "no calibration: said, not hidden"
    arrays = {r["path"].rsplit("/", 1)[1]: r for r in m.read("arrays").to_pylist()}
    assert arrays["frames"]["shape"] == arrays["right"]["shape"] == [24, 180, 320, 3]
    frames = m.read("frames").to_pylist()
    assert [round(f["pts_s"] * 30, 6) for f in sorted(frames, key=lambda f: f["frame_index"])] == list(range(24))
    (failure,) = m.read("failures").to_pylist()
    assert failure["path"].endswith("ZED_02.svo") and "ZED SDK" in failure["message"]


def test_calibrated_recording_gets_per_frame_depth_and_exports_it(tmp_path, pairs):
    import cv2
    import zarr

    from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration, write_calib_txt
    from piv3etl.export.piv3cams import export_piv3cams

    folder = tmp_path / "cap" / "VIDEO_DATA" / "RAW" / "set01"
    folder.mkdir(parents=True)
    write_svo2(folder / "ZED_01.svo2", pairs, size=SIZE)
    eye = Intrinsics(170.0, 170.0, SIZE[0] / 2, SIZE[1] / 2)  # the renderer's pinhole: already rectified
    (folder / "calib.txt").write_text(
        write_calib_txt(StereoCalibration("320x180", *SIZE, eye, eye, 120.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
    )
    cfg = IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}})
    ingest_in_process(tmp_path / "cap", tmp_path / "store", cfg)
    m = Manifests(tmp_path / "store" / "manifests")
    (video,) = m.read("videos").to_pylist()
    assert video["decoder_warnings"] == []
    depth = {r["kind"]: r for r in m.read("depth").to_pylist()}
    assert set(depth) == {"depth_left", "confidence"} and depth["depth_left"]["index"] is None
    stored = zarr.open_group(tmp_path / "store" / "data.zarr", mode="r")[depth["depth_left"]["array"]]
    assert stored.shape == (24, 180, 320) and stored.dtype == np.uint16
    for k in (0, 11, 23):  # frame k is the rendered scene k: compare with its exact depth
        truth = render_pair(make_spec(k, size=SIZE, focal_px=170.0))[2]
        got = stored[k].astype(np.float64)
        valid = got > 0
        assert valid.mean() > 0.6 and np.median(np.abs(got[valid] - truth[valid]) / truth[valid]) < 0.05
    export_piv3cams(tmp_path / "store", tmp_path / "out")
    png = cv2.imread(str(tmp_path / "out/VIDEO_DATA/Frames/set01/zed_frames/depth/000001.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and np.array_equal(png, stored[0])


def test_recording_poses_and_pose_txt(tmp_path):
    """A ZED recording moving sideways through a rendered scene: poses per frame, exported as pose.txt."""
    from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration, write_calib_txt
    from piv3etl.export.piv3cams import export_piv3cams

    spec = make_spec(3, size=SIZE, focal_px=170.0)
    step_mm = 20.0
    pairs = []
    for k in range(12):  # the rig moves 20 mm to the right per frame
        pairs.append(render_pair({**spec, "camera_x_mm": step_mm * k})[:2])
    folder = tmp_path / "cap" / "VIDEO_DATA" / "RAW" / "set01"
    folder.mkdir(parents=True)
    write_svo2(folder / "ZED_01.svo2", pairs, size=SIZE)
    eye = Intrinsics(170.0, 170.0, SIZE[0] / 2, SIZE[1] / 2)
    (folder / "calib.txt").write_text(
        write_calib_txt(StereoCalibration("320x180", *SIZE, eye, eye, 120.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
    )
    ingest_in_process(
        tmp_path / "cap",
        tmp_path / "store",
        IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}),
    )
    poses = sorted(
        Manifests(tmp_path / "store" / "manifests").read("poses").to_pylist(), key=lambda r: r["frame_index"]
    )
    assert len(poses) == 12 and all(p["tracked"] for p in poses)
    last = np.asarray(poses[-1]["pose"]).reshape(4, 4)
    assert np.allclose(np.asarray(poses[0]["pose"]).reshape(4, 4), np.eye(4))
    # moved 220 mm along +x (right-handed, y down: x to the right), little elsewhere
    assert abs(last[0, 3] - 11 * step_mm) < 0.1 * 11 * step_mm and abs(last[1, 3]) < 15 and abs(last[2, 3]) < 40
    export_piv3cams(tmp_path / "store", tmp_path / "out")
    lines = (tmp_path / "out/VIDEO_DATA/Frames/set01/zed_frames/pose.txt").read_text().splitlines()
    assert len(lines) == len(list((tmp_path / "out/VIDEO_DATA/Frames/set01/zed_frames/left").glob("*.png")))
    first = [float(v) for v in lines[0].split()[1:]]
    assert lines[0].startswith("000001 ") and np.allclose(first, np.eye(4)[:3].ravel(), atol=1e-6)


def test_side_by_side_mp4_from_open_tools_is_a_zed_recording(tmp_path):
    """A left|right 1344×376 MP4 (two VGA eyes) named for the ZED: split, timed by its container, aligned."""
    from piv3etl.sample.video import encode_video

    folder = tmp_path / "cap" / "VIDEO_DATA" / "RAW" / "set01"
    folder.mkdir(parents=True)
    frames = []
    for k in range(15):
        left, right, _ = render_pair(make_spec(k, size=(672, 376), focal_px=350.0))
        frames.append(np.concatenate([left, right], axis=1))
    encode_video(iter(frames), folder / "ZED_01.mp4", size=(1344, 376), fps="30")
    ingest_in_process(
        tmp_path / "cap",
        tmp_path / "store",
        IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}),
    )
    m = Manifests(tmp_path / "store" / "manifests")
    (video,) = m.read("videos").to_pylist()
    assert (video["camera"], video["width"], video["height"], video["frame_count"]) == ("zed", 672, 376, 15)
    shapes = {r["path"].rsplit("/", 1)[1]: r["shape"] for r in m.read("arrays").to_pylist()}
    assert shapes["frames"] == shapes["right"] == [15, 376, 672, 3]


@pytest.fixture
def standin_sdk(monkeypatch):
    """``pyzed`` importable for one test (the stand-in), and gone again afterwards (also from sys.modules)."""
    import sys
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "zed_sdk_standin"))
    yield
    for name in [n for n in sys.modules if n == "pyzed" or n.startswith("pyzed.")]:
        del sys.modules[name]


def test_svo_v1_through_the_zed_sdk_api_when_it_is_installed(tmp_path, pairs, standin_sdk):
    """With ``pyzed`` importable (here: a stand-in of its documented API), .svo files are ingested like SVO2:
    unrectified frames rectified with the calibration, nanosecond stamps, depth; a mid-file SDK error keeps the
    frames before it."""
    from pyzed.sl import write_standin_svo

    from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration, write_calib_txt

    folder = tmp_path / "cap" / "VIDEO_DATA" / "RAW" / "set01"
    folder.mkdir(parents=True)
    stamps = write_standin_svo(folder / "ZED_01.svo", pairs, serial=777)
    write_standin_svo(folder / "ZED_02.svo", pairs[:10], fail_at=6)
    eye = Intrinsics(170.0, 170.0, SIZE[0] / 2, SIZE[1] / 2)
    (folder / "calib.txt").write_text(
        write_calib_txt(StereoCalibration("320x180", *SIZE, eye, eye, 120.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
    )
    ingest_in_process(
        tmp_path / "cap",
        tmp_path / "store",
        IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}),
    )
    m = Manifests(tmp_path / "store" / "manifests")
    videos = {v["source_path"].rsplit("/", 1)[1]: v for v in m.read("videos").to_pylist()}
    good, cut = videos["ZED_01.svo"], videos["ZED_02.svo"]
    assert (good["codec"], good["frame_count"], good["width"], good["decoder_warnings"]) == ("svo1", 24, 320, [])
    assert good["recorded_at_source"] == "svo" and good["recorded_at"].year == 2019
    frames = sorted(
        (f for f in m.read("frames").to_pylist() if f["source_path"].endswith("ZED_01.svo")),
        key=lambda f: f["frame_index"],
    )
    assert [round(f["pts_s"] * 1e9) + stamps[0] for f in frames] == stamps
    assert cut["frame_count"] == 6 and "stopped at frame 6" in cut["decode_error"]
    import zarr

    depth = next(
        r for r in m.read("depth").to_pylist() if r["source_left"].endswith("ZED_01.svo") and r["kind"] == "depth_left"
    )
    stored = zarr.open_group(tmp_path / "store" / "data.zarr", mode="r")[depth["array"]]
    for k in (0, 11, 23):  # the same scenes and bound as the SVO2 test
        truth = render_pair(make_spec(k, size=SIZE, focal_px=170.0))[2]
        got = stored[k].astype(np.float64)
        valid = got > 0
        assert valid.mean() > 0.6 and np.median(np.abs(got[valid] - truth[valid]) / truth[valid]) < 0.05
