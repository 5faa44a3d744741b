"""Lossless codecs for 8-bit RGB video frames on real footage: stored bytes and one-thread encode and decode CPU per
frame, chunk by chunk as our store cuts frames, against the original workflow's PNG export of the same frames.

    python bench/frame_codecs.py [--clips A.mp4,B.MOV] [--frames 60] [--small]

By default the real camera clips of the shared corpus (phones, a drone, an action camera; H.264 and HEVC, 480p to
4K) and one 4K H.265 clip made from the corpus's real 4K clip with libx265 (what the P20 records). Per clip:

- reference: ``ffmpeg -i clip -pix_fmt rgb24 out/%06d.png`` (the original workflow), its bytes, and its encode
  CPU = the export's CPU − a bare decode's CPU of the same frames (both user + system of the ffmpeg process);
- each candidate encodes the same decoded frames, cut into the frame tiles the store writes (``frame_layout``:
  ~256² tiles), one thread, and decodes them back (checked bit-exact; a codec that is not lossless here fails the run).

Goals from the issue (the default codec): ≤ 1.0× the PNG export's bytes, and our ingest ≥ 3× the PNG export's
speed (that one is end to end: ``bench/video_ingest.py --codecs``). Decode CPU is what a training loader pays.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _measure import children_cpu  # noqa: E402

CORPUS = REPO.parent / "shared" / "corpus" / "video"
# Camera output of the corpus (MANIFEST.md): the re-encoded and synthetic clips are left out.
REAL_CLIPS = (
    "pixel7_videoOnly_cleaned.mp4",  # Pixel 7, H.264 1080p
    "sample_edit_list.mp4",  # Apple, HEVC Main10 1080p
    "karma.mp4",  # GoPro Karma drone, H.264 480p
    "max-heromode.mp4",  # GoPro Max, H.264 480p
    "with-gps.mov",  # iPhone 6, H.264 568×320
    "portrait_4k60.mp4",  # phone, H.264 3840×2160
)


def ffmpeg_cpu(args: list[str]) -> float:
    """CPU seconds (user + system) of one ffmpeg run."""
    before = children_cpu()
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return children_cpu() - before


def decode_frames(ff: str, clip: Path, frames: int) -> np.ndarray:
    from piv3etl.decode.video import probe

    info = probe(clip)
    w, h = info.width, info.height
    raw = subprocess.run(
        [ff, "-v", "error", "-i", str(clip), "-frames:v", str(frames), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
        check=True,
        capture_output=True,
    ).stdout
    n = len(raw) // (w * h * 3)
    return np.frombuffer(raw[: n * w * h * 3], np.uint8).reshape(n, h, w, 3)


def tiles(frame: np.ndarray, chunks: tuple[int, ...]) -> list[np.ndarray]:
    """The frame cut as zarr cuts it into chunks: edge chunks padded with the fill value (0)."""
    th, tw = chunks[0], chunks[1]
    out = []
    for y in range(0, frame.shape[0], th):
        for x in range(0, frame.shape[1], tw):
            tile = frame[y : y + th, x : x + tw]
            if tile.shape[:2] != (th, tw):
                padded = np.zeros((th, tw, 3), np.uint8)
                padded[: tile.shape[0], : tile.shape[1]] = tile
                tile = padded
            out.append(np.ascontiguousarray(tile))
    return out


Codec = tuple[Callable[[np.ndarray], bytes], Callable[[bytes, np.ndarray], np.ndarray], bool]

# The encoder our codec used before 2026-12-24: its speed is worth comparing, but it is not lossless on all content
# (piv3etl.store.codecs), so its wrong chunks are counted instead of failing the run.
IMAGECODECS_EFFORT_1 = "JPEG-XL effort 1, imagecodecs 0.11"


def candidates() -> dict[str, Codec]:
    """name → (encode one chunk, decode it back, whole frames as chunks). One thread each, as our workers run them."""
    import imagecodecs as ic
    from numcodecs import Zstd

    zstd1 = Zstd(level=1)

    def delta(t: np.ndarray) -> np.ndarray:  # PNG's "Sub" filter: each byte minus the same channel to its left
        d = t.copy()
        d[:, 1:] -= t[:, :-1]
        return d

    def undelta(d: np.ndarray) -> np.ndarray:
        return np.cumsum(d, axis=1, dtype=np.uint8)

    def from_bytes(b: bytes, like: np.ndarray) -> np.ndarray:
        return np.frombuffer(zstd1.decode(b), np.uint8).reshape(like.shape)

    from piv3etl.store.codecs import encode_lossless

    def jxl(effort: int) -> tuple[Callable[[np.ndarray], bytes], Callable[[bytes, np.ndarray], np.ndarray]]:
        """Our codec's lossless path: libjxl 0.12 encodes (pillow-jxl-plugin), imagecodecs decodes."""
        return (lambda t: encode_lossless(t, effort), lambda b, t: ic.jpegxl_decode(b, numthreads=1))

    return {
        "Zstandard 1 (rgb_codec = blosc)": (lambda t: zstd1.encode(t), from_bytes, False),
        "left delta + Zstandard 1": (lambda t: zstd1.encode(delta(t)), lambda b, t: undelta(from_bytes(b, t)), False),
        "JPEG-XL lossless, effort 1 (ours)": (*jxl(1), False),
        "JPEG-XL lossless, effort 1, frames": (*jxl(1), True),
        IMAGECODECS_EFFORT_1: (
            lambda t: ic.jpegxl_encode(t, lossless=True, effort=1, numthreads=1),
            lambda b, t: ic.jpegxl_decode(b, numthreads=1),
            False,
        ),
        "JPEG-XL lossless, effort 2": (*jxl(2), False),
        "JPEG-LS (CharLS), lossless": (lambda t: ic.jpegls_encode(t, level=0), lambda b, t: ic.jpegls_decode(b), False),
        "HTJ2K (OpenJPH), lossless": (lambda t: ic.htj2k_encode(t, level=0), lambda b, t: ic.htj2k_decode(b), False),
        "QOI": (lambda t: ic.qoi_encode(t), lambda b, t: ic.qoi_decode(b), False),
        "PNG per chunk (libpng, level 1)": (lambda t: ic.png_encode(t, level=1), lambda b, t: ic.png_decode(b), False),
        "WebP lossless, method 0": (
            lambda t: ic.webp_encode(t, lossless=True, method=0, level=0, numthreads=1),
            lambda b, t: ic.webp_decode(b),
            False,
        ),
    }


def measure(frames: np.ndarray, chunks: tuple[int, ...]) -> dict[str, tuple[int, float, float]]:
    """codec → (bytes, encode CPU s, decode CPU s) over all frames; chunks as our store cuts frames, or whole
    frames where the codec asks for them (the lossy JPEG-XL frames are stored so)."""
    out = {}
    wrong: dict[str, int] = {}
    cut = [tiles(f, chunks) for f in frames]
    for name, (encode, decode, whole) in candidates().items():
        nbytes, enc, dec = 0, 0.0, 0.0
        for frame_tiles in [[np.ascontiguousarray(f)] for f in frames] if whole else cut:
            for tile in frame_tiles:
                t = time.process_time()
                data = encode(tile)
                enc += time.process_time() - t
                t = time.process_time()
                try:
                    back = np.asarray(decode(bytes(data), tile)).reshape(tile.shape)
                except Exception:  # the old encoder's bug also writes streams that do not decode
                    if name != IMAGECODECS_EFFORT_1:
                        raise
                    back = None
                dec += time.process_time() - t
                if back is None or not np.array_equal(back, tile):
                    if name != IMAGECODECS_EFFORT_1:
                        raise SystemExit(f"{name} is not lossless on these frames")
                    wrong[name] = wrong.get(name, 0) + 1
                nbytes += len(data)
        out[name] = (nbytes, enc, dec)
    for name, count in wrong.items():
        print(f"  {name}: {count} of {sum(map(len, cut))} chunks came back different")
    return out


def make_4k_h265(ff: str, source: Path, out: Path) -> Path:
    if not out.exists():
        subprocess.run(
            [ff, "-v", "error", "-y", "-i", str(source), "-an", "-c:v", "libx265", "-preset", "veryfast",
             "-x265-params", "log-level=error", "-pix_fmt", "yuv420p", str(out)],
            check=True,
        )  # fmt: skip
    return out


def synthetic_clip(out: Path) -> Path:
    """For --small without the corpus: a short clip of the sample rig (not a figure)."""
    from piv3etl.sample.rig import Rig
    from piv3etl.sample.video import encode_video

    if not out.exists():
        rig = Rig.make(11, duration_s=2)
        encode_video((rig.view(1.0 + j / 30, (640, 360)) for j in range(8)), out, size=(640, 360), fps="30")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clips", help="comma-separated clip paths (default: the corpus's real camera clips + a 4K H.265)")
    ap.add_argument("--frames", type=int, default=60, help="frames per clip (the first N)")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "piv3etl-bench-frame-codecs")
    ap.add_argument("--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure")
    args = ap.parse_args()
    from piv3etl.config import StoreConfig
    from piv3etl.decode.video import ffmpeg_exe
    from piv3etl.store.chunking import frame_layout

    ff = ffmpeg_exe()
    args.workdir.mkdir(parents=True, exist_ok=True)
    if args.clips:
        clips = [Path(c) for c in args.clips.split(",")]
    elif args.small:
        real = CORPUS / REAL_CLIPS[0]
        clips = [real if real.exists() else synthetic_clip(args.workdir / "synthetic.mp4")]
        args.frames = 3
    else:
        if not CORPUS.is_dir():
            raise SystemExit(f"no corpus at {CORPUS}: pass --clips")
        clips = [CORPUS / c for c in REAL_CLIPS]
        clips.append(make_4k_h265(ff, CORPUS / "portrait_4k60.mp4", args.workdir / "portrait_4k60-h265.mp4"))

    totals: dict[str, list[float]] = {}
    png_total = [0.0, 0.0, 0.0]  # bytes, encode CPU, pixels
    for clip in clips:
        frames = decode_frames(ff, clip, args.frames)
        n, h, w = frames.shape[:3]
        png_dir = args.workdir / "png"
        shutil.rmtree(png_dir, ignore_errors=True)
        png_dir.mkdir()
        decode = ["-v", "error", "-i", str(clip), "-frames:v", str(n)]
        bare = ffmpeg_cpu([ff, *decode, "-f", "rawvideo", "-pix_fmt", "rgb24", "-y", "/dev/null"])
        # 8-bit RGB PNGs, what is stored: a 10-bit source would otherwise export 16-bit PNGs (3× the bytes).
        export = ffmpeg_cpu([ff, *decode, "-pix_fmt", "rgb24", str(png_dir / "%06d.png")])
        png_bytes = sum(p.stat().st_size for p in png_dir.iterdir())
        png_enc = max(export - bare, 1e-9)
        chunks, _ = frame_layout((h, w, 3), np.uint8, StoreConfig())  # the frame tiles the store writes
        print(f"\n{clip.name}: {n} frames of {w}×{h}, chunks {chunks[0]}×{chunks[1]}")
        per_frame = f"{png_bytes / n / 1024:.0f} KiB/frame, encode {png_enc / n * 1000:.1f} ms CPU/frame"
        print(f"  PNG export (ffmpeg): {per_frame}")
        print(f"  {'codec':34} {'KiB/frame':>9} {'× PNG':>6} {'enc ms':>7} {'× PNG speed':>11} {'dec ms':>7}")
        for name, (nbytes, enc, dec) in measure(frames, chunks).items():
            print(
                f"  {name:34} {nbytes / n / 1024:9.0f} {nbytes / png_bytes:6.2f} {enc / n * 1000:7.1f} "
                f"{png_enc / enc:10.2f}× {dec / n * 1000:7.1f}"
            )
            acc = totals.setdefault(name, [0.0, 0.0, 0.0])
            acc[0] += nbytes
            acc[1] += enc
            acc[2] += dec
        png_total[0] += png_bytes
        png_total[1] += png_enc
        png_total[2] += n * h * w
    mpx = png_total[2] / 1e6
    print(f"\nAll clips ({mpx:.0f} Mpx): PNG export {png_total[0] / 2**20:.1f} MiB, encode {png_total[1]:.2f} s CPU")
    print(f"  {'codec':34} {'× PNG bytes':>11} {'× PNG speed':>11} {'enc Mpx/s':>9} {'dec Mpx/s':>9}")
    for name, (nbytes, enc, dec) in totals.items():
        print(
            f"  {name:34} {nbytes / png_total[0]:11.2f} {png_total[1] / enc:10.2f}× {mpx / enc:9.1f} {mpx / dec:9.1f}"
        )


if __name__ == "__main__":
    main()
