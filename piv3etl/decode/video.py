"""MOV/MP4 video → a stream of (index, pts_s, RGB frame), with the bundled ffmpeg of imageio-ffmpeg.

The bundle has no ffprobe, so ``probe`` parses ``ffmpeg -i`` and ``VideoReader`` runs one decoder process whose
stdout carries raw RGB frames and whose stderr carries one ``showinfo`` line per frame (container timestamp,
size after rotation, checksum). Timestamps are the container's (edit lists and variable frame rates included),
never fps × index. Memory does not grow with video length: one frame is in flight at a time. Every subprocess has
a stall timeout and is always reaped.
"""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from typing import IO

import numpy as np

from piv3etl.errors import CorruptInputError, EmptyInputError, UnsupportedFormatError, guarded_parser

_DURATION = re.compile(r"Duration: (\d+):(\d+):(\d+(?:\.\d+)?)")
_STREAM = re.compile(r"Stream #0:(\d+)[^:]*: (Video|Audio): (\w+)(.*)")
_SIZE = re.compile(r", (\d{2,5})x(\d{2,5})[ ,\[]")
_FPS = re.compile(r"([\d.]+) fps")
_ROTATION = re.compile(r"rotation of (-?[\d.]+) degrees", re.IGNORECASE)
_AUDIO_RATE = re.compile(r"(\d+) Hz")
_CREATION = re.compile(r"^\s*creation_time\s*:\s*(\d{4}-\d\d-\d\d[T ]\d\d:\d\d:\d\d(?:\.\d+)?)", re.MULTILINE)
_SHOWINFO = re.compile(r"\] n:\s*(\d+) pts:\s*(-?\d+) pts_time:(-?[\d.e+-]+).*? s:(\d+)x(\d+).*? checksum:([0-9A-F]+)")
_DECODE_ERROR = re.compile(r"error while decoding|Invalid NAL|corrupt|concealing|missing picture", re.IGNORECASE)


def ffmpeg_exe() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


@dataclass(frozen=True)
class VideoInfo:
    """What the container says (``width``/``height`` are the displayed size, after rotation)."""

    codec: str
    width: int
    height: int
    coded_width: int
    coded_height: int
    rotation: float
    fps: float | None
    duration_s: float | None
    has_audio: bool
    audio_codec: str | None
    audio_rate: int | None
    video_streams: int
    # The container's creation_time as written (recorders disagree on UTC vs local time; no zone is applied).
    creation_time: datetime | None = None


def reap(proc: subprocess.Popen[bytes] | None) -> None:
    """Stop a decoder subprocess (if still running), wait for it and close its pipes: never leave a zombie."""
    if proc is None:
        return
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream:
            stream.close()


class DecoderProcess:
    """A reader that owns one decoder subprocess (``_proc``): ``close()``, or leaving ``with``, reaps it."""

    _proc: subprocess.Popen[bytes] | None = None

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        proc, self._proc = self._proc, None
        reap(proc)


def _run(args: list[str], timeout_s: float) -> subprocess.CompletedProcess[bytes]:
    try:
        return subprocess.run(args, stdin=subprocess.DEVNULL, capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as exc:  # subprocess.run kills and reaps the child
        raise CorruptInputError(f"{args[-1]}: ffmpeg did not answer within {timeout_s:.0f} s") from exc


@guarded_parser("ffmpeg stream summary parser")
def probe(path: str | os.PathLike[str], *, timeout_s: float = 60.0) -> VideoInfo:
    """Stream summary of ``path``'s first video track. Raises an ``InputError`` subclass for unusable files."""
    path = str(path)
    if os.path.getsize(path) == 0:
        raise EmptyInputError(f"{path}: file is empty (0 bytes)")
    text = _run([ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", path], timeout_s).stderr.decode("utf-8", "replace")
    if "moov atom not found" in text:
        raise CorruptInputError(
            f"{path}: truncated or unfinished recording (no moov atom: the index the camera "
            "writes last is missing); try `untrunc` with a good file from the same camera"
        )
    if "Invalid data found when processing input" in text or "Input #0" not in text:
        raise CorruptInputError(f"{path}: ffmpeg cannot read this container ({_last_line(text)})")
    video, audio, rotation = None, None, 0.0
    n_video = 0
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = _STREAM.search(line)
        if not m:
            continue
        kind, codec, rest = m.group(2), m.group(3), m.group(4)
        if kind == "Video" and "attached pic" not in rest:
            n_video += 1
            if video is None:
                video = (codec, rest)
                for follow in lines[i + 1 : i + 12]:
                    if _STREAM.search(follow):
                        break
                    r = _ROTATION.search(follow)
                    if r:
                        rotation = float(r.group(1))
        elif kind == "Audio" and audio is None:
            audio = (codec, rest)
    if video is None:
        raise UnsupportedFormatError(f"{path}: no video stream (audio or data only)")
    codec, rest = video
    size = _SIZE.search(rest + " ")
    if not size:
        raise CorruptInputError(f"{path}: video stream without a frame size ({rest.strip()[:80]})")
    cw, ch = int(size.group(1)), int(size.group(2))
    quarter_turn = round(rotation / 90) % 2 == 1
    fps = _FPS.search(rest)
    dur = _DURATION.search(text)
    rate = _AUDIO_RATE.search(audio[1]) if audio else None
    return VideoInfo(
        codec=codec,
        width=ch if quarter_turn else cw,
        height=cw if quarter_turn else ch,
        coded_width=cw,
        coded_height=ch,
        rotation=rotation,
        fps=float(fps.group(1)) if fps else None,
        duration_s=int(dur.group(1)) * 3600 + int(dur.group(2)) * 60 + float(dur.group(3)) if dur else None,
        has_audio=audio is not None,
        audio_codec=audio[0] if audio else None,
        audio_rate=int(rate.group(1)) if rate else None,
        video_streams=n_video,
        creation_time=_creation_time(text),
    )


def _creation_time(text: str) -> datetime | None:
    m = _CREATION.search(text.split("Stream #0")[0])  # the container's tag, not a stream's
    if not m:
        return None
    try:
        when = datetime.fromisoformat(m.group(1).replace(" ", "T"))
    except ValueError:
        return None
    return None if when.year < 1971 else when  # 1970/1904 epochs: the recorder had no clock set


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1][:200] if lines else "no output"


def output_size(info: VideoInfo, max_side: int | None, scale: float | None = None) -> tuple[int, int]:
    """(width, height) of decoded frames: the displayed size, times ``scale`` and/or downscaled so the long side
    is at most ``max_side`` (both kept even when they change)."""
    w, h = info.width, info.height
    factor = scale if scale and scale != 1.0 else 1.0
    if max_side and max(w, h) * factor > max_side:
        factor = max_side / max(w, h)
    if factor != 1.0:
        w, h = max(2, round(w * factor / 2) * 2), max(2, round(h * factor / 2) * 2)
    return w, h


@dataclass(frozen=True)
class Frame:
    index: int  # decode-output order, 0-based
    pts_s: float  # presentation time from the container, seconds
    checksum: str  # ffmpeg's adler32 of the decoded frame (identical content ⇒ identical checksum)
    image: np.ndarray  # (H, W, 3) uint8 RGB


@dataclass
class VideoReader(DecoderProcess):
    """``with VideoReader(path) as r: for frame in r.frames(): ...`` then ``r.warnings`` / ``r.error``.

    Frames decoded before damage are yielded; the damage itself is in ``error`` (raised by ``frames()`` when
    ``strict``) and decoder complaints about single packets are in ``warnings``.
    """

    path: str
    max_side: int | None = None
    scale: float | None = None
    # ffmpeg decoder threads (None: ffmpeg's choice, one per core plus one)
    decoder_threads: int | None = None
    stall_timeout_s: float = 60.0
    info: VideoInfo | None = None
    warnings: list[str] = field(default_factory=list)
    error: CorruptInputError | None = None
    _proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> VideoReader:
        self.path = str(self.path)
        self.info = self.info or probe(self.path, timeout_s=self.stall_timeout_s)
        return self

    def frames(self, *, strict: bool = False, buffer: Callable[[], np.ndarray] | None = None) -> Iterator[Frame]:
        """Decoded frames in order. ``buffer`` returns a writable (H, W, 3) uint8 array to decode the next frame
        into (e.g. the next slot of a shard being filled; a frame's image is valid until the next is asked for);
        without it, every frame gets a new array."""
        info = self.info or probe(self.path, timeout_s=self.stall_timeout_s)
        width, height = output_size(info, self.max_side, self.scale)
        vf = "showinfo" + (
            f",scale={width}:{height}:flags=area" if (width, height) != (info.width, info.height) else ""
        )
        threads = ["-threads", str(self.decoder_threads)] if self.decoder_threads else []
        args = [
            ffmpeg_exe(),
            "-hide_banner",
            "-nostdin",
            "-loglevel",
            "info",
            *threads,
            "-i",
            self.path,
            "-map",
            "0:v:0",
            "-an",
            "-sn",
            "-dn",
            "-vf",
            vf,
            "-fps_mode",
            "passthrough",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "pipe:1",
        ]
        proc = self._proc = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
        )
        stdout, stderr = proc.stdout, proc.stderr
        assert stdout is not None and stderr is not None  # both are pipes
        _widen_pipe(stdout)
        stamps: deque[tuple[int, float, str]] = deque()
        tail: deque[str] = deque(maxlen=20)
        ready = threading.Condition()
        done = threading.Event()

        def read_stderr() -> None:
            for raw in iter(stderr.readline, b""):
                line = raw.decode("utf-8", "replace").rstrip()
                m = _SHOWINFO.search(line)
                with ready:
                    if m:
                        stamps.append((int(m.group(1)), float(m.group(3)), m.group(6)))
                        ready.notify_all()
                    else:
                        tail.append(line)
                        if _DECODE_ERROR.search(line) and len(self.warnings) < 100:
                            self.warnings.append(line.strip()[:200])
            with ready:
                done.set()
                ready.notify_all()

        reader = threading.Thread(target=read_stderr, daemon=True)
        reader.start()
        frame_bytes = width * height * 3
        watchdog = _Watchdog(proc, self.stall_timeout_s)
        index = 0
        unstamped = False
        try:
            while True:
                image = buffer() if buffer is not None else np.empty((height, width, 3), np.uint8)
                if image.shape != (height, width, 3) or not image.flags.c_contiguous:
                    raise ValueError(f"frame buffer is {image.shape}, expected a C-contiguous {(height, width, 3)}")
                watchdog.waiting()
                # numpy arrays are buffers; its stubs do not say so to memoryview
                if _read_into(stdout, memoryview(image).cast("B")) < frame_bytes:  # type: ignore[arg-type]
                    break
                with ready:
                    ready.wait_for(lambda: stamps or done.is_set(), timeout=self.stall_timeout_s)
                    watchdog.served()
                    if not stamps:
                        # On damaged input the decoder's own messages can cut into a showinfo line: this frame's
                        # timestamp is lost, so it and the rest are not trusted (the frames before are kept).
                        unstamped = True
                        break
                    n, pts, checksum = stamps.popleft()
                yield Frame(index=index, pts_s=pts, checksum=checksum, image=image)
                index += 1
            if unstamped:
                reap(proc)  # stop the decoder first: it may be blocked writing the next frame
            returncode = proc.wait(timeout=self.stall_timeout_s)
            reader.join(self.stall_timeout_s)
        except subprocess.TimeoutExpired:
            returncode = None
        finally:
            watchdog.stop()
            self.close()
        if unstamped:
            self.error = CorruptInputError(
                f"{self.path}: frame {index} arrived without a timestamp (damaged "
                f"stream); the {index} frames before it are kept"
            )
        elif returncode is None or returncode < 0:
            self.error = CorruptInputError(
                f"{self.path}: decoder stalled for {self.stall_timeout_s:.0f} s after {index} frames and was stopped"
            )
        elif returncode != 0:
            self.error = CorruptInputError(
                f"{self.path}: decoding stopped after {index} frames ({_last_line(chr(10).join(tail))})"
            )
        elif index == 0:
            self.error = CorruptInputError(f"{self.path}: the video stream decoded to no frames")
        if self.error is not None and strict:
            raise self.error


class _Watchdog:
    """Kills ``proc`` when one wait for its output lasts longer than ``timeout_s``. Only the time spent waiting
    for the decoder counts, not the time the caller takes per frame; one thread per decoder."""

    def __init__(self, proc: subprocess.Popen[bytes], timeout_s: float):
        self._proc, self._timeout_s = proc, timeout_s
        self._waiting_since: float | None = None
        self._stopped = threading.Event()
        threading.Thread(target=self._watch, daemon=True, name="piv3etl-decoder-watchdog").start()

    def waiting(self) -> None:
        self._waiting_since = time.monotonic()

    def served(self) -> None:
        self._waiting_since = None

    def stop(self) -> None:
        self._stopped.set()

    def _watch(self) -> None:
        while not self._stopped.wait(min(1.0, self._timeout_s / 4)):
            since = self._waiting_since
            if since is not None and time.monotonic() - since > self._timeout_s:
                self._proc.kill()  # the reader then sees the pipe close; reaping stays with the reader
                return


def _widen_pipe(stream: IO[bytes]) -> None:
    """Ask Linux for a 1 MiB pipe (default 64 KiB): a 1080p frame then takes ~6 reads instead of ~95, and
    the decoder blocks (and context-switches) that much less. Elsewhere, or when refused, nothing changes."""
    try:
        import fcntl  # POSIX only

        fcntl.fcntl(stream.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
    except (ImportError, OSError, ValueError):
        pass


def _read_into(stream: IO[bytes], view: memoryview) -> int:
    """Fill ``view`` from an unbuffered pipe (no intermediate bytes objects); returns the bytes read."""
    got, n = 0, len(view)
    while got < n:
        k = stream.readinto(view[got:])  # type: ignore[attr-defined]  # a raw FileIO: bufsize=0
        if not k:
            break
        got += k
    return got


def count_frames(path: str | os.PathLike[str], *, timeout_s: float = 300.0) -> int:
    """ffmpeg's own count of decoded frames of the first video track (an independent check)."""
    res = _run(
        [
            ffmpeg_exe(),
            "-hide_banner",
            "-nostdin",
            "-i",
            str(path),
            "-map",
            "0:v:0",
            "-fps_mode",
            "passthrough",
            "-f",
            "null",
            "-",
        ],
        timeout_s,
    )
    found = re.findall(r"frame=\s*(\d+)", res.stderr.decode("utf-8", "replace"))
    if not found:
        raise CorruptInputError(f"{path}: ffmpeg reported no frame count")
    return int(found[-1])


def read_audio(path: str | os.PathLike[str], *, rate: int = 16000, timeout_s: float = 300.0) -> np.ndarray:
    """The first audio track, mixed to mono float32 at ``rate`` Hz (container start offsets respected)."""
    res = _run(
        [
            ffmpeg_exe(),
            "-hide_banner",
            "-nostdin",
            "-loglevel",
            "error",
            "-i",
            str(path),
            "-map",
            "0:a:0",
            "-ac",
            "1",
            "-ar",
            str(rate),
            "-f",
            "f32le",
            "pipe:1",
        ],
        timeout_s,
    )
    if res.returncode != 0:
        reason = _last_line(res.stderr.decode("utf-8", "replace"))
        raise CorruptInputError(f"{path}: no decodable audio track ({reason})")
    return np.frombuffer(res.stdout, dtype="<f4").copy()
