"""The sample's VIDEO_DATA set: ingested with the right metadata, and its exact start offset is recoverable from
what the store holds (frames + container timestamps) and from the audio tracks."""

import numpy as np
import pytest
import zarr

from piv3etl.decode.video import read_audio
from piv3etl.derive.align import LOW_CONFIDENCE, align_motion, gcc_phat, motion_signal
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.manifest import Manifests

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast


def test_sample_video_set(sample_capture, tmp_path):
    capture, truth = sample_capture
    (video_set,) = truth["videos"]
    store = tmp_path / "store"
    ingest_in_process(capture, store)
    m = Manifests(store / "manifests")
    videos = {r["camera"]: r for r in m.read("videos").to_pylist()}
    assert {v["scene"] for v in videos.values()} == {video_set["set"]}
    assert (videos["canon"]["codec"], videos["p20"]["codec"]) == ("h264", "hevc")
    assert videos["canon"]["audio_codec"] == "pcm_s16le" and videos["p20"]["has_audio"]
    for cam in ("canon", "p20"):
        assert videos[cam]["frame_count"] == video_set["frames"][cam]
        assert abs(videos[cam]["fps"] - video_set["fps"][cam]) < 0.01

    root = zarr.open_group(store / "data.zarr", mode="r", use_consolidated=True)
    frames = m.read("frames").to_pylist()
    signals = {}
    for cam in ("canon", "p20"):
        rows = sorted((r for r in frames if r["camera"] == cam), key=lambda r: r["array_index"])
        array = root[videos[cam]["array"]]
        signals[cam] = motion_signal((r["pts_s"], array[r["array_index"]]) for r in rows)
    found = align_motion(signals["canon"], signals["p20"])
    fps = video_set["fps"]["canon"]
    assert abs(found.offset_s - video_set["offset_s"]["p20"]) * fps <= 1.0 and found.confidence > LOW_CONFIDENCE

    rate = 16000
    canon_audio = read_audio(capture / video_set["paths"]["canon"], rate=rate)
    p20_audio = read_audio(capture / video_set["paths"]["p20"], rate=rate)
    heard = gcc_phat(canon_audio, p20_audio, rate)
    assert abs(heard.offset_s - video_set["offset_s"]["p20"]) < 0.002, (heard, video_set["offset_s"])
    assert np.isfinite(heard.confidence) and heard.confidence > 0.5


def test_sample_set_is_aligned_by_the_ingest(sample_capture, tmp_path):
    """The store's own alignment table: audio (sample-exact) and motion agree with the ground truth."""
    from piv3etl.config import IngestConfig

    capture, truth = sample_capture
    (video_set,) = truth["videos"]
    store = tmp_path / "store"
    ingest_in_process(capture, store, IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}))
    rows = {r["camera"]: r for r in Manifests(store / "manifests").read("alignment").to_pylist()}
    assert rows["canon"]["method"] == "reference" and rows["canon"]["reference_path"] == video_set["paths"]["canon"]
    p20 = rows["p20"]
    assert (p20["status"], p20["method"]) == ("ok", "audio+motion")
    assert abs(p20["audio_offset_s"] - video_set["offset_s"]["p20"]) < 0.001
    assert abs(p20["motion_offset_s"] - video_set["offset_s"]["p20"]) * video_set["fps"]["canon"] <= 1.0
    assert round(p20["offset_frames"]) == video_set["offset_frames"]["p20"]

    # With the dataset's 25–50 s limits, the 8 s sample is flagged too short, kept, and gets no aligned_index.
    limited = tmp_path / "limited"
    summary = ingest_in_process(capture, limited)
    rows = Manifests(limited / "manifests").read("alignment").to_pylist()
    assert {r["status"] for r in rows} == {"too_short"}
    assert summary["counts"]["videos_not_aligned"] == len(video_set["paths"])
    frames = Manifests(limited / "manifests").read("frames").to_pylist()
    assert len(frames) == sum(video_set["frames"].values()) and all(f["aligned_index"] is None for f in frames)
