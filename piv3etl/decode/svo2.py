"""ZED SVO2 recordings without the vendor SDK: an MCAP container, read with the ``mcap`` package, whose
``Camera_SN<serial>/side_by_side`` messages are H.264/H.265 access units of the left|right image, decoded with the
bundled ffmpeg.

Layout (as publicly documented by the RadarML/open-svo2 project's reverse engineering):

- topic ``svo_header``: one JSON message; its ``header`` field is base64 of a binary block starting with
  u32 width (side-by-side, both eyes), u32 height, u32 serial number, u32 fps (little endian);
- each video message: u32 total size (excluding these 8 bytes), u32 payload size, the Annex-B access unit
  (``payload size`` bytes), then a 56-byte footer: u32 width, u32 height, …, u64 timestamp in ns at 0x18, u32 frame
  size at 0x20, i32 frame type at 0x24, i32 frame index at 0x30.

SVO v1 (``.svo``) is proprietary: only the vendor's ``pyzed`` (CUDA) reads it; ``SvoV1Unsupported`` says how to
convert it (ZED Explorer / ``ZED_SVO_Export`` to SVO2 or side-by-side MP4).
"""

from __future__ import annotations

import base64
import json
import re
import struct
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from piv3etl.decode.video import DecoderProcess, ffmpeg_exe
from piv3etl.errors import CorruptInputError, SvoV1Unsupported, guarded_parser

VIDEO_TOPIC = re.compile(r"^Camera_SN(\d+)/side_by_side$")
FOOTER_BYTES = 56


@dataclass(frozen=True)
class SvoInfo:
    serial: int
    width: int  # per eye
    height: int
    fps: float
    codec: str  # "h264" | "hevc"
    frames: int | None  # messages in the video topic, when the file has a summary


@dataclass(frozen=True)
class StereoFrame:
    index: int  # frame index from the footer
    timestamp_ns: int
    left: np.ndarray  # (H, W, 3) uint8
    right: np.ndarray


@dataclass(frozen=True)
class _Packet:
    data: bytes
    timestamp_ns: int
    index: int
    width: int
    height: int


def _reader(stream: BinaryIO) -> Any:
    from mcap.reader import NonSeekingReader

    return NonSeekingReader(stream, validate_crcs=True)


def _parse_message(data: bytes, where: str) -> _Packet:
    if len(data) < 8 + FOOTER_BYTES:
        raise CorruptInputError(f"{where}: video message of {len(data)} bytes is too short")
    total, size = struct.unpack_from("<II", data, 0)
    if total != len(data) - 8 or size + FOOTER_BYTES != total:
        raise CorruptInputError(
            f"{where}: video message sizes disagree (total {total}, payload {size}, message {len(data)} bytes)"
        )
    footer = data[8 + size :]
    width, height = struct.unpack_from("<II", footer, 0)
    (timestamp,) = struct.unpack_from("<Q", footer, 0x18)
    (index,) = struct.unpack_from("<i", footer, 0x30)
    return _Packet(data[8 : 8 + size], timestamp, index, width, height)


def _codec_of(access_unit: bytes) -> str:
    """From the first NAL unit after a start code: H.265 VPS/SPS/AUD or H.264 SPS/AUD."""
    at = access_unit.find(b"\x00\x00\x01")
    if at < 0:
        raise CorruptInputError("video message holds no Annex-B start code")
    nal = access_unit[at + 3]
    if ((nal >> 1) & 0x3F) in (32, 33, 34, 35):
        return "hevc"
    if (nal & 0x1F) in (7, 8, 9):
        return "h264"
    raise CorruptInputError(f"cannot tell H.264 from H.265 by its first NAL unit (0x{nal:02x})")


@guarded_parser("SVO2/MCAP reader")
def probe_svo2(path: str | Path) -> SvoInfo:
    """Header of an SVO2 file (raises ``CorruptInputError`` when there is none)."""
    from mcap.exceptions import McapError
    from zstandard import ZstdError

    where = str(path)
    header = codec = None
    with open(path, "rb") as fh:
        try:
            for _schema, channel, message in _reader(fh).iter_messages(log_time_order=False):
                if channel.topic == "svo_header" and header is None:
                    raw = base64.b64decode(json.loads(message.data)["header"])
                    header = struct.unpack_from("<IIII", raw, 0)
                elif codec is None and VIDEO_TOPIC.match(channel.topic):
                    codec = _codec_of(_parse_message(message.data, where).data)
                if header is not None and codec is not None:
                    break
        except CorruptInputError:
            raise
        except (McapError, struct.error, KeyError, ValueError, EOFError, OverflowError, IndexError, TypeError) as exc:
            # the mcap library's own parsing meets an absurd record length or a cut record
            raise CorruptInputError(f"{where}: unreadable SVO2 (MCAP) record ({type(exc).__name__}: {exc})") from None
        except MemoryError:  # a damaged chunk header claims an absurd uncompressed size
            raise CorruptInputError(
                f"{where}: an MCAP chunk header claims an impossible uncompressed size; the recording is damaged"
            ) from None
        except (ZstdError, RuntimeError) as exc:  # zstandard's and lz4's errors for a damaged compressed chunk
            raise CorruptInputError(
                f"{where}: an MCAP chunk does not decompress ({type(exc).__name__}: {exc}); the recording is damaged"
            ) from None
    if header is None:
        raise CorruptInputError(f"{where}: MCAP file without an svo_header message: not an SVO2 recording")
    if codec is None:
        raise CorruptInputError(f"{where}: no Camera_SN<serial>/side_by_side video messages")
    width, height, serial, fps = header
    if width % 2:
        raise CorruptInputError(f"{where}: side-by-side width {width} is odd")
    return SvoInfo(serial=serial, width=width // 2, height=height, fps=float(fps), codec=codec, frames=None)


class Svo2Reader(DecoderProcess):
    """``with Svo2Reader(path) as r: for frame in r.frames(): ...``; damage ends the stream and is in ``error``
    (the frames before it are kept)."""

    def __init__(self, path: str | Path, *, timeout_s: float = 60.0):
        self.path = str(path)
        self.timeout_s = timeout_s
        self.info = probe_svo2(path)
        self.error: CorruptInputError | None = None
        self._proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Svo2Reader:
        return self

    def _packets(self) -> Iterator[_Packet]:
        from mcap.exceptions import McapError

        with open(self.path, "rb") as fh:
            try:
                for _schema, channel, message in _reader(fh).iter_messages(log_time_order=False):
                    if VIDEO_TOPIC.match(channel.topic):
                        yield _parse_message(message.data, self.path)
            except (McapError, struct.error, EOFError, ValueError) as exc:
                self.error = (
                    exc
                    if isinstance(exc, CorruptInputError)
                    else CorruptInputError(
                        f"{self.path}: recording damaged after the frames read so far ({type(exc).__name__}: {exc})"
                    )
                )

    def frames(self) -> Iterator[StereoFrame]:
        w, h = self.info.width, self.info.height
        args = [
            ffmpeg_exe(),
            "-hide_banner",
            "-nostdin",
            "-loglevel",
            "error",
            "-f",
            self.info.codec,
            "-i",
            "pipe:0",
            "-fps_mode",
            "passthrough",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "pipe:1",
        ]
        proc = self._proc = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
        )
        stdin, stdout, stderr = proc.stdin, proc.stdout, proc.stderr
        assert stdin is not None and stdout is not None and stderr is not None  # all three are pipes
        stamps: list[tuple[int, int]] = []
        lock = threading.Lock()

        def feed() -> None:
            try:
                for packet in self._packets():
                    if (packet.width, packet.height) != (2 * w, h):
                        self.error = CorruptInputError(
                            f"{self.path}: frame {packet.index} is {packet.width}×"
                            f"{packet.height}, the header says {2 * w}×{h}"
                        )
                        break
                    with lock:
                        stamps.append((packet.index, packet.timestamp_ns))
                    stdin.write(packet.data)
            except (BrokenPipeError, OSError, AttributeError):
                pass
            finally:
                try:
                    stdin.close()
                except (OSError, AttributeError):
                    pass

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        frame_bytes = 2 * w * h * 3
        n = 0
        try:
            while True:
                buf = bytearray(frame_bytes)
                view, got = memoryview(buf), 0
                while got < frame_bytes:
                    k = stdout.readinto(view[got:])  # type: ignore[attr-defined]  # a raw FileIO: bufsize=0
                    if not k:
                        break
                    got += k
                if got < frame_bytes:
                    break
                image = np.frombuffer(buf, np.uint8).reshape(h, 2 * w, 3)
                with lock:
                    index, stamp = stamps[n] if n < len(stamps) else (n, -1)
                # Decode order is presentation order: the ZED encodes without B-frames.
                yield StereoFrame(index, stamp, image[:, :w], image[:, w:])
                n += 1
            feeder.join(self.timeout_s)
            code = proc.wait(timeout=self.timeout_s)
            if code != 0 and self.error is None:
                message = stderr.read().decode("utf-8", "replace").strip().splitlines()
                self.error = CorruptInputError(
                    f"{self.path}: decoding stopped after {n} frames "
                    f"({message[-1] if message else f'ffmpeg exit {code}'})"
                )
        except subprocess.TimeoutExpired:
            self.error = CorruptInputError(f"{self.path}: decoder stalled after {n} frames and was stopped")
        finally:
            self.close()
        if n == 0 and self.error is None:
            self.error = CorruptInputError(f"{self.path}: no video frames decoded")


def svo_v1_error(path: str | Path) -> SvoV1Unsupported:
    return SvoV1Unsupported(
        f"{path}: SVO v1 recordings can only be read by the ZED SDK (pyzed, needs CUDA), which is not installed; "
        "convert it to SVO2 (ZED Explorer, SDK ≥ 4) or export left|right side-by-side MP4 with the SDK's "
        "ZED_SVO_Export sample, then ingest that"
    )


class SideBySideReader:
    """A left|right side-by-side video from open capture tools (MP4/MOV, e.g. 2560×720 for two HD eyes), with the
    ``Svo2Reader`` interface: ``info`` per eye, ``frames()`` of ``StereoFrame``, ``error``."""

    def __init__(self, path: str | Path, *, timeout_s: float = 60.0):
        from piv3etl.decode.video import VideoReader

        self.path = str(path)
        self._video = VideoReader(self.path, stall_timeout_s=timeout_s).__enter__()
        v = self._video.info
        assert v is not None  # probed on entering
        self.info = SvoInfo(serial=0, width=v.width // 2, height=v.height, fps=v.fps or 0.0, codec=v.codec, frames=None)
        self.error: CorruptInputError | None = None

    def __enter__(self) -> SideBySideReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self._video.close()

    def frames(self) -> Iterator[StereoFrame]:
        w = self.info.width
        for frame in self._video.frames():
            yield StereoFrame(frame.index, round(frame.pts_s * 1e9), frame.image[:, :w], frame.image[:, w : 2 * w])
        self.error = self._video.error


def is_side_by_side(width: int, height: int) -> bool:
    """Two ZED eyes next to each other: 2 × a ZED resolution (4416×1242, 3840×1080, 2560×720, 1344×376)."""
    from piv3etl.decode.zed_calib import RESOLUTIONS

    return any((2 * w, h) == (width, height) for w, h in RESOLUTIONS.values())
