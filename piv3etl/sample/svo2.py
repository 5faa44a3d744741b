"""Write SVO2-style recordings (the layout ``piv3etl.decode.svo2`` reads) from left/right frames, for the sample
capture and tests: no public SVO2 file exists to test against, so this writer follows the documented layout."""

from __future__ import annotations

import base64
import json
import struct
import subprocess
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from piv3etl.decode.svo2 import FOOTER_BYTES
from piv3etl.decode.video import ffmpeg_exe
from piv3etl.sample.video import x264_params

_AUD = {"h264": lambda nal: (nal & 0x1F) == 9, "hevc": lambda nal: ((nal >> 1) & 0x3F) == 35}


def _access_units(stream: bytes, codec: str) -> list[bytes]:
    """Split an Annex-B stream at its access-unit delimiters (the encoder was asked to emit them)."""
    starts = []
    i = stream.find(b"\x00\x00\x01")
    while i >= 0:
        begin = i - 1 if i > 0 and stream[i - 1] == 0 else i
        if i + 3 < len(stream) and _AUD[codec](stream[i + 3]):
            starts.append(begin)
        i = stream.find(b"\x00\x00\x01", i + 3)
    return [stream[a:b] for a, b in zip(starts, [*starts[1:], len(stream)])]


def encode_side_by_side(
    pairs: Iterable[tuple[np.ndarray, np.ndarray]], size: tuple[int, int], fps: int, codec: str = "hevc"
) -> list[bytes]:
    """Annex-B access units of the left|right frames (no B-frames, as the ZED records)."""
    w, h = size
    encoder = {
        "hevc": ["-c:v", "libx265", "-x265-params", "aud=1:bframes=0:log-level=error", "-f", "hevc"],
        "h264": ["-c:v", "libx264", "-bf", "0", *x264_params("aud=1"), "-f", "h264"],
    }[codec]
    args = [
        ffmpeg_exe(),
        "-hide_banner",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{2 * w}x{h}",
        "-r",
        str(fps),
        "-i",
        "pipe:0",
        "-pix_fmt",
        "yuv420p",
        "-crf",
        "18",
        *encoder,
        "pipe:1",
    ]
    raw = b"".join(np.ascontiguousarray(np.concatenate([left, right], axis=1)).tobytes() for left, right in pairs)
    out = subprocess.run(args, input=raw, capture_output=True, timeout=600, check=True).stdout
    return _access_units(out, codec)


def write_svo2(
    path: str | Path,
    pairs: Iterable[tuple[np.ndarray, np.ndarray]],
    *,
    size: tuple[int, int],
    fps: int = 30,
    serial: int = 12345678,
    codec: str = "hevc",
    start_ns: int = 1_560_000_000_000_000_000,
) -> list[int]:
    """Write the recording; returns the frame timestamps (ns) it holds."""
    from mcap.writer import Writer

    w, h = size
    units = encode_side_by_side(pairs, size, fps, codec)
    header = struct.pack("<IIII", 2 * w, h, serial, fps) + bytes(0x80 - 16)
    stamps = [start_ns + round(k * 1e9 / fps) for k in range(len(units))]
    with open(path, "wb") as fh:
        writer = Writer(fh, chunk_size=64 * 1024)  # several chunks, as long recordings have: damage loses one
        writer.start(profile="", library="piv3etl sample")
        meta = writer.register_channel("svo_header", "json", 0)
        video = writer.register_channel(f"Camera_SN{serial}/side_by_side", "", 0)
        end = writer.register_channel("svo_footer", "json", 0)
        writer.add_message(
            meta,
            stamps[0],
            json.dumps({"header": base64.b64encode(header).decode(), "zed_sdk_version": "piv3etl-sample"}).encode(),
            stamps[0],
        )
        for k, (unit, stamp) in enumerate(zip(units, stamps)):
            footer = bytearray(FOOTER_BYTES)
            struct.pack_into("<II", footer, 0, 2 * w, h)
            struct.pack_into("<Q", footer, 0x18, stamp)
            struct.pack_into("<Ii", footer, 0x20, len(unit), 0 if k == 0 else 3)
            struct.pack_into("<i", footer, 0x30, k)
            payload = struct.pack("<II", len(unit) + FOOTER_BYTES, len(unit)) + unit + bytes(footer)
            writer.add_message(video, stamp, payload, stamp, sequence=k)
        footer_json = {
            f"Camera_SN{serial}/side_by_side": base64.b64encode(
                np.asarray([s // 1_000_000 for s in stamps], "<u8").tobytes()
            ).decode()
        }
        writer.add_message(end, stamps[-1], json.dumps(footer_json).encode(), stamps[-1])
        writer.finish()
    return stamps
