"""SVO2 (MCAP) recordings without the vendor SDK: H.264 and H.265 round trips with exact nanosecond stamps,
damaged and foreign files, SVO v1, and a ZED recording inside ingest (left/right arrays, alignment cue)."""

import numpy as np
import pytest

from piv3etl.config import IngestConfig
from piv3etl.decode.svo2 import Svo2Reader, probe_svo2
from piv3etl.errors import CorruptInputError
from piv3etl.pipeline import run_serial
from piv3etl.sample.stereo import make_spec, render_pair
from piv3etl.sample.svo2 import write_svo2
from piv3etl.store.manifest import Manifests

SIZE = (320, 180)


@pytest.fixture(scope="module")
def pairs():
    return [render_pair(make_spec(k, size=SIZE, focal_px=170.0))[:2] for k in range(24)]


def _psnr(a, b):
    """Of the luma: the recording is 4:2:0, so chroma of a random texture is halved by design."""
    import cv2

    a, b = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64) for x in (a, b))
    return 10 * np.log10(255 ** 2 / np.mean((a - b) ** 2))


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
    run_serial(tmp_path / "cap", tmp_path / "store",
               IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}))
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
