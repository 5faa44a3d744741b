"""Video ingest through the pipeline: frames array, videos/frames rows, timing flags, damage, reruns."""

import subprocess

import numpy as np
import zarr

from piv3etl.config import IngestConfig
from piv3etl.decode.video import ffmpeg_exe
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from tests.helpers_video import distinct_frames, encode


def make_capture(root):
    raw = root / "VIDEO_DATA" / "RAW" / "set01"
    raw.mkdir(parents=True)
    canon = distinct_frames(40, 72, 128, seed=1)
    canon[31] = canon[30]
    encode(canon, raw / "Canon_01.MOV", fps="30000/1001", vf="select='not(eq(n\\,12))'", audio=True)
    p20 = distinct_frames(24, 96, 128, seed=2)
    encode(p20, raw / "P20_01.mp4", fps="29.76", codec="libx265", extra=["-tag:v", "hvc1"])
    return canon, p20


def test_videos_are_stored_with_timestamps_and_timing_flags(tmp_path):
    canon, p20 = make_capture(tmp_path / "cap")
    store = tmp_path / "store"
    summary = ingest_in_process(tmp_path / "cap", store)
    assert (summary["counts"]["videos_written"], summary["counts"]["frames_written"]) == (2, 39 + 24)
    m = Manifests(store / "manifests")
    videos = {r["camera"]: r for r in m.read("videos").to_pylist()}
    assert set(videos) == {"canon", "p20"} and {v["scene"] for v in videos.values()} == {"set01"}
    c = videos["canon"]
    assert (c["codec"], c["frame_count"], c["has_audio"], c["width"], c["height"]) == ("h264", 39, True, 128, 72)
    assert videos["p20"]["codec"] == "hevc" and videos["p20"]["fps"] == 29.76
    frames = [r for r in m.read("frames").to_pylist() if r["camera"] == "canon"]
    frames.sort(key=lambda r: r["frame_index"])
    assert [r["frame_index"] for r in frames if "gap_before" in r["flags"]] == [12]
    assert [r["frame_index"] for r in frames if "duplicate" in r["flags"]] == [30]  # source frame 31 → index 30
    assert np.all(np.diff([r["pts_s"] for r in frames]) > 0)
    stored = zarr.open_group(store / "data.zarr", mode="r", use_consolidated=True)[c["array"]]
    expected = np.delete(canon, 12, axis=0)
    assert stored.shape == (39, 72, 128, 3) and np.abs(stored[...].astype(int) - expected.astype(int)).max() <= 2
    assert verify_store(store).ok
    again = ingest_in_process(tmp_path / "cap", store)
    assert (again["counts"]["units"], again["counts"]["frames_written"]) == (0, 0)


def test_damaged_and_audio_only_videos(tmp_path):
    cap = tmp_path / "cap"
    cap.mkdir()
    fast = encode(distinct_frames(60, 64, 96), tmp_path / "fast.mp4", extra=["-movflags", "+faststart"])
    (cap / "Canon_02.MOV").write_bytes(fast.read_bytes()[: fast.stat().st_size * 2 // 3])
    subprocess.run(
        [
            ffmpeg_exe(),
            "-hide_banner",
            "-loglevel",
            "error",
            "-f",
            "lavfi",
            "-i",
            "sine=frequency=300:duration=1",
            "-c:a",
            "aac",
            str(cap / "P20_03.mp4"),
        ],
        check=True,
        timeout=60,
    )
    store = tmp_path / "store"
    ingest_in_process(cap, store, IngestConfig.from_dict({"video": {"max_side": 48}}))
    m = Manifests(store / "manifests")
    videos = m.read("videos").to_pylist()
    assert len(videos) == 1 and 0 < videos[0]["frame_count"] < 60, "frames before the damage are kept"
    assert (videos[0]["width"], videos[0]["height"]) == (48, 32)
    assert videos[0]["decode_error"] or videos[0]["decoder_warnings"]
    failures = {r["path"]: r for r in m.read("failures").to_pylist()}
    assert failures["P20_03.mp4"]["error_type"] == "UnsupportedFormatError"
    assert "no video stream" in failures["P20_03.mp4"]["message"]
    report = verify_store(store)
    assert report.ok and not [w for w in report.warnings if "array group" in w], report.warnings
