"""Streaming video decode: timestamps from the container, timing faults, damaged and odd inputs."""

import subprocess

import numpy as np
import pytest

from piv3etl.decode.video import VideoReader, count_frames, ffmpeg_exe, output_size, probe
from piv3etl.derive.frame_timing import FLAG_DUPLICATE, FLAG_GAP, dropped_before, timing_flags
from piv3etl.errors import CorruptInputError, EmptyInputError, UnsupportedFormatError
from tests.helpers_video import distinct_frames, encode


def decode_all(path, **kw):
    with VideoReader(path, **kw) as r:
        frames = list(r.frames())
    return r, frames


def test_lossless_round_trip_with_exact_timestamps(tmp_path):
    src = distinct_frames(12)
    path = encode(src, tmp_path / "a.mp4", fps="30000/1001")
    r, frames = decode_all(path)
    assert [f.index for f in frames] == list(range(12))
    assert np.allclose([f.pts_s for f in frames], np.arange(12) * 1001 / 30000, atol=1e-3)
    assert all(np.abs(f.image.astype(int) - s.astype(int)).max() <= 2 for f, s in zip(frames, src))
    assert r.info.fps == pytest.approx(29.97, abs=0.01) and (r.info.width, r.info.height) == (96, 64)
    assert r.error is None and not r.info.has_audio


def test_dropped_and_duplicated_frames_are_flagged_where_they_are(tmp_path):
    src = distinct_frames(30)
    src[21] = src[20]  # the recorder wrote frame 20 twice
    path = encode(src, tmp_path / "faults.mp4", vf="select='not(eq(n\\,10))'")  # and lost frame 10
    _, frames = decode_all(path)
    assert len(frames) == 29
    flags = timing_flags([f.pts_s for f in frames], [f.checksum for f in frames])
    assert [i for i, f in enumerate(flags) if FLAG_GAP in f] == [10]
    assert [i for i, f in enumerate(flags) if FLAG_DUPLICATE in f] == [20]  # frame 21 before the drop
    assert dropped_before([f.pts_s for f in frames])[10] == 1


def test_timing_flags_on_mis_stamped_sequences():
    pts = [i / 30 for i in range(12)]
    pts[4] = pts[3]  # stamped twice
    pts[6] = pts[5] - 0.01  # stamped backwards
    del pts[9]  # one frame lost before the new index 9
    flags = timing_flags(pts, [str(i) for i in range(len(pts))], fps=30)
    assert {i: f for i, f in enumerate(flags) if f} == {4: ["non_monotonic"], 6: ["non_monotonic"], 9: ["gap_before"]}
    assert dropped_before(pts, fps=30)[9] == 1 and sum(dropped_before(pts, fps=30)) == 1


def test_downscale_keeps_even_sizes(tmp_path):
    path = encode(distinct_frames(3, 64, 96), tmp_path / "s.mp4")
    r, frames = decode_all(path, max_side=50)
    assert frames[0].image.shape == (34, 50, 3) and output_size(r.info, 50) == (50, 34)


def test_hevc_and_audio(tmp_path):
    path = encode(distinct_frames(8), tmp_path / "h.mp4", codec="libx265", extra=["-tag:v", "hvc1"], audio=True)
    r, frames = decode_all(path)
    assert r.info.codec == "hevc" and r.info.has_audio and r.info.audio_rate == 16000 and len(frames) == 8


def test_truncated_recordings(tmp_path):
    path = encode(distinct_frames(40), tmp_path / "full.mp4")
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CorruptInputError, match="moov"):
        probe(cut)  # the index is written last: a cut recording has none
    fast = encode(distinct_frames(40), tmp_path / "fast.mp4", extra=["-movflags", "+faststart"])
    cut_fast = tmp_path / "cut_fast.mp4"
    cut_fast.write_bytes(fast.read_bytes()[: fast.stat().st_size * 2 // 3])
    r, frames = decode_all(cut_fast)
    assert 0 < len(frames) < 40, "frames before the damage are kept"
    assert np.all(np.diff([f.pts_s for f in frames]) > 0)
    assert r.error is not None or r.warnings, "and the damage is recorded"


def test_audio_only_and_empty_files(tmp_path):
    audio = tmp_path / "audio.mp4"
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
            str(audio),
        ],
        check=True,
        timeout=60,
    )
    with pytest.raises(UnsupportedFormatError, match="no video stream"):
        probe(audio)
    empty = tmp_path / "empty.mov"
    empty.write_bytes(b"")
    with pytest.raises(EmptyInputError):
        probe(empty)


def test_count_frames_agrees_with_the_stream(tmp_path):
    path = encode(distinct_frames(17), tmp_path / "c.mp4")
    assert count_frames(path) == len(decode_all(path)[1]) == 17


def test_output_size_scale_and_max_side():
    import dataclasses

    from piv3etl.decode.video import VideoInfo, output_size

    info = VideoInfo(
        codec="hevc",
        width=3840,
        height=2160,
        coded_width=3840,
        coded_height=2160,
        rotation=0.0,
        fps=29.76,
        duration_s=1.0,
        has_audio=False,
        audio_codec=None,
        audio_rate=None,
        video_streams=1,
    )
    assert output_size(info, None) == (3840, 2160)
    assert output_size(info, None, 0.5) == (1920, 1080)
    assert output_size(info, 1280, 0.5) == (1280, 720), "max_side caps the scaled size"
    assert output_size(info, 4000, None) == (3840, 2160), "never upscaled"
    odd = dataclasses.replace(info, width=1001, height=563)
    assert output_size(odd, None, 0.5) == (500, 282), "kept even"
    assert output_size(odd, None) == (1001, 563), "odd sizes are kept when nothing is resized"


@pytest.mark.slow
def test_a_stalled_decoder_is_stopped_and_the_frames_before_are_kept(tmp_path):
    """A source that stops delivering bytes without closing (a hung network mount, a recorder still writing)
    must not hang ingest: the watchdog kills the decoder and the frames decoded so far are kept."""
    import os
    import threading
    import time

    rng = np.random.default_rng(3)
    noise = rng.integers(0, 256, size=(60, 240, 320, 3), dtype=np.uint8)  # incompressible: bytes ≈ frames
    full = encode(noise, tmp_path / "full.ts")  # MPEG-TS plays from a pipe (no index needed)
    data = full.read_bytes()
    fifo = tmp_path / "stalling.ts"
    os.mkfifo(fifo)
    release = threading.Event()

    def feed() -> None:
        with open(fifo, "wb") as pipe:
            pipe.write(data[: len(data) * 2 // 3])
            pipe.flush()
            release.wait(120)  # keep the pipe open: the reader sees no end, only silence

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        t = time.monotonic()
        r, frames = decode_all(str(fifo), info=probe(full), stall_timeout_s=3.0)
        elapsed = time.monotonic() - t
    finally:
        release.set()
        feeder.join(10)
    assert 0 < len(frames) < 60, "frames before the stall are kept"
    for f in (frames[0], frames[-1]):  # in order, each the frame it claims to be (YUV 4:4:4 rounding: ≤ 2)
        assert np.abs(f.image.astype(int) - noise[f.index]).max() <= 2
    assert r.error is not None and "stalled" in str(r.error) and f"after {len(frames)} frames" in str(r.error)
    assert elapsed < 30, f"the stall was cut after the timeout, not waited out ({elapsed:.1f} s)"
    assert not _ffmpeg_children(), "the decoder was reaped"


def _ffmpeg_children() -> list[int]:
    """PIDs of this process's ffmpeg children, running or zombie (an unreaped child stays listed)."""
    import os
    import pathlib

    found = []
    for proc in pathlib.Path("/proc").glob("[0-9]*"):
        try:
            stat = (proc / "stat").read_text()
        except OSError:
            continue
        comm, rest = stat[stat.index("(") + 1 : stat.rindex(")")], stat[stat.rindex(")") + 2 :].split()
        if "ffmpeg" in comm and int(rest[1]) == os.getpid():
            found.append(int(proc.name))
    return found
