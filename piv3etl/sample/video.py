"""Encode synthetic recordings with the bundled ffmpeg (frames streamed on stdin, audio from a temporary WAV)."""

from __future__ import annotations

import subprocess
import tempfile
import wave
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path

import numpy as np

from piv3etl.decode.video import ffmpeg_exe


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
