"""Encode synthetic recordings with the bundled ffmpeg (frames streamed on stdin, audio from a temporary WAV)."""

from __future__ import annotations

import functools
import subprocess
import tempfile
import wave
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path

import numpy as np

from piv3etl.decode.video import ffmpeg_exe


def x264_params(*params: str) -> list[str]:
    """``-x264-params`` for ffmpeg's libx264, capped below AVX-512 on a CPU that has it.

    Why: x264's AVX-512 kernels do not produce the same bitstream as its AVX2/SSE ones (seen on the sample's
    Canon clip: every byte differed, while ``asm=AVX2`` and ``asm=SSE4.2`` agreed with an AVX2-only machine), so
    without the cap the sample capture, and every checksum of it, depends on the machine that rendered it.
    """
    if _has_avx512():
        params = (*params, "asm=AVX2")
    return ["-x264-params", ":".join(params)] if params else []


@functools.cache  # read once per process, not once per encoded clip
def _has_avx512() -> bool:
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: x264 picks its own kernels and the bytes may differ from Linux machines
        return False
    return any(line.startswith("flags") and " avx512f" in line for line in cpuinfo.splitlines())


def _write_wav(path: Path, samples: np.ndarray, rate: int) -> None:
    pcm = (np.clip(samples, -1, 1) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())


def encode_video(
    frames: Iterable[np.ndarray],
    path: str | Path,
    *,
    size: tuple[int, int],
    fps: str,
    codec: str = "libx264",
    lossless: bool = False,
    vf: str | None = None,
    audio: tuple[np.ndarray, int] | None = None,
    audio_codec: str = "aac",
    extra: Iterable[str] = (),
    creation_time: datetime | None = None,
    timeout_s: float = 600,
) -> Path:
    """Encode (H, W, 3) uint8 frames of ``size`` = (W, H) at ``fps`` (e.g. "30000/1001"). Returns ``path``."""
    path = Path(path)
    w, h = size
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            ffmpeg_exe(),
            "-hide_banner",
            "-loglevel",
            "error",
            "-y",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
            f"{w}x{h}",
            "-r",
            fps,
            "-i",
            "pipe:0",
        ]
        if audio is not None:
            wav = Path(tmp) / "audio.wav"
            _write_wav(wav, *audio)
            args += ["-i", str(wav), "-c:a", audio_codec, "-shortest"]
        if vf:
            args += ["-vf", vf, "-fps_mode", "passthrough"]
        if codec == "libx264":
            quality = ["-qp", "0", "-pix_fmt", "yuv444p"] if lossless else ["-crf", "18", "-pix_fmt", "yuv420p"]
            quality += x264_params()
        else:
            quality = [
                "-x265-params",
                ("lossless=1:" if lossless else "crf=20:") + "log-level=error",
                "-pix_fmt",
                "yuv420p",
                "-tag:v",
                "hvc1",
            ]
        if creation_time is not None:  # what cameras write: the container's creation_time tag
            args += ["-metadata", f"creation_time={creation_time.isoformat(timespec='microseconds')}Z"]
        args += ["-c:v", codec, *quality, *extra, str(path)]
        proc = subprocess.Popen(args, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        assert proc.stdin is not None and proc.stderr is not None  # both are pipes
        try:
            for frame in frames:
                proc.stdin.write(np.ascontiguousarray(frame, dtype=np.uint8).tobytes())
            proc.stdin.close()
            proc.wait(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if proc.returncode != 0:
            raise RuntimeError(f"ffmpeg failed encoding {path}: {proc.stderr.read().decode()[-500:]}")
    return path
