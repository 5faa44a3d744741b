"""Video ingest throughput on one clip as the rig's cameras record it, in one run:

    python bench/video_ingest.py [--camera canon|p20] [--seconds 10] [--codecs jpegxl-lossless,zstd,lz4,jpegxl]
                                 [--repeat 3]

``--camera canon`` (default): 1920×1080 H.264 at 29.97 fps; ``--camera p20``: 3840×2160 H.265 at 29.76 fps.

- ours: ``piv3etl.ingest.run.ingest_in_process`` on a folder holding only the clip (decode → shard-aligned Zarr frames,
  timestamps, timing flags, ego-motion for alignment, manifests), in a subprocess so its peak RSS can be read;
- (a) bare ffmpeg decode to rawvideo → /dev/null;
- (b) bare decode piped into a bare Zarr write with the same chunks, shards and codec, no overlap (per codec),
  once with zarr's default array config and once with ``write_empty_chunks=True`` as ours uses (zarr otherwise
  compares every chunk with the fill value before writing it, which costs about as much as compressing it);
  the goal is measured against the faster of the two;
- (c) the original workflow: ffmpeg → one PNG per frame.

Goals from the issue: ours ≥ 1.0× (b), ≥ 3× (c); peak RSS for a 4× longer clip within 10 % of the short one.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _measure import children_cpu, run_child  # noqa: E402

ENV = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}

OURS = r"""
import json, resource, sys, time
from piv3etl.config import IngestConfig
from piv3etl.ingest.run import ingest_in_process
cfg = IngestConfig.from_dict(json.loads(sys.argv[3]))
t = time.perf_counter()
summary = ingest_in_process(sys.argv[1], sys.argv[2], cfg)
print(json.dumps({"seconds": time.perf_counter() - t, "frames": summary["counts"]["frames_written"],
                  "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

BARE_ZARR = r"""
import subprocess, sys, time, numpy as np, zarr
from piv3etl.config import IngestConfig
from piv3etl.decode.video import ffmpeg_exe
from piv3etl.store.chunking import array_codecs, frame_layout
path, out, w, h, config = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
array_config = {"write_empty_chunks": sys.argv[6] == "1"}
cfg = IngestConfig.from_dict(__import__("json").loads(config))
# the same chunks, shards and codec as ours (taken from our config helpers), written by zarr alone
per_shard = cfg.video.frames_per_shard(w * h * 3)
chunks, shards = frame_layout((h, w, 3), np.uint8, cfg.store)
codecs = array_codecs(np.uint8, (h, w, 3), cfg.store)
t = time.perf_counter()
proc = subprocess.Popen([ffmpeg_exe(), "-v", "error", "-i", path, "-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"],
                        stdout=subprocess.PIPE)
z = None
n = 0
while True:
    frames = []
    for _ in range(per_shard):
        data = proc.stdout.read(w * h * 3)
        if len(data) < w * h * 3:
            break
        frames.append(np.frombuffer(data, np.uint8).reshape(h, w, 3))
    if not frames:
        break
    block = np.stack(frames)
    if z is None:
        z = zarr.create_array(store=out, shape=block.shape, dtype=np.uint8, chunks=(1, *chunks),
                              shards=(per_shard, *(shards or (h, w, 3))), fill_value=0, **codecs.kwargs,
                              config=array_config)
    else:
        z.resize((n + len(block), h, w, 3))
    z[n:n + len(block)] = block
    n += len(block)
proc.wait()
print(time.perf_counter() - t)
"""


CAMERAS = {  # size, encoder, frame rate, container suffix: what each camera of the rig writes
    "canon": ((1920, 1080), "libx264", "30000/1001", "MOV"),
    "p20": ((3840, 2160), "libx265", "2976/100", "mp4"),
}


def make_clip(path: Path, seconds: float, camera: str) -> None:
    from fractions import Fraction

    from piv3etl.sample.rig import Rig
    from piv3etl.sample.video import encode_video

    size, codec, rate, _ = CAMERAS[camera]
    rig = Rig.make(11, duration_s=seconds + 2)
    fps = float(Fraction(rate))
    frames = (rig.view(1.0 + j / fps, size) for j in range(int(seconds * fps)))
    encode_video(frames, path, size=size, fps=rate, codec=codec, extra=["-preset", "veryfast"])


def timed(args: list[str]) -> tuple[float, float]:
    """(wall, CPU) seconds of one command."""
    run = run_child(args)
    return run.wall_s, run.cpu_s


def ours(clip: Path, work: Path, config: dict, name: str) -> dict:
    inputs, store = work / "in", work / "store"
    shutil.rmtree(inputs, ignore_errors=True)
    shutil.rmtree(store, ignore_errors=True)
    inputs.mkdir(parents=True)
    # a hard link, not a symlink: discovery (rightly) ignores symlinks that leave the input root
    try:
        os.link(clip, inputs / name)
    except OSError:
        shutil.copy(clip, inputs / name)
    c = children_cpu()
    res = subprocess.run(
        [sys.executable, "-c", OURS, str(inputs), str(store), json.dumps(config)],
        capture_output=True,
        text=True,
        check=True,
        env=ENV,
    )
    info = json.loads(res.stdout.strip().splitlines()[-1])
    info["cpu"] = children_cpu() - c  # the whole process, its imports and its ffmpeg included
    info["stored_bytes"] = sum(p.stat().st_size for p in (store / "data.zarr" / "videos").rglob("*") if p.is_file())
    return info


def bare_zarr(clip: Path, out: Path, config: dict, write_empty_chunks: bool, size: tuple[int, int]) -> float:
    shutil.rmtree(out, ignore_errors=True)
    res = subprocess.run(
        [
            sys.executable,
            "-c",
            BARE_ZARR,
            str(clip),
            str(out),
            str(size[0]),
            str(size[1]),
            json.dumps(config),
            "1" if write_empty_chunks else "0",
        ],
        capture_output=True,
        text=True,
        check=True,
        env=ENV,
    )
    return float(res.stdout.strip().splitlines()[-1])


CODECS = {
    "jpegxl-lossless": ("lossless default: JPEG-XL lossless, effort 1, per tile (480×360 at 1080p)", {}),
    "zstd": ("lossless, the default until 2026-12: Zstandard level 1", {"store": {"rgb_codec": "blosc"}}),
    "lz4": ("lossless, faster, larger: Blosc-LZ4 level 1", {"store": {"rgb_codec": "blosc", "codec": "lz4"}}),
    "jpegxl": (
        "visually lossless: JPEG-XL distance 1, effort 3, whole frames",
        {"store": {"rgb_codec": "jpegxl", "jpegxl_distance": 1.0, "jpegxl_effort": 3}},
    ),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--camera", choices=sorted(CAMERAS), default="canon")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--codecs", default="jpegxl-lossless,zstd", help="comma-separated: " + ", ".join(CODECS))
    ap.add_argument("--repeat", type=int, default=1, help="best of N runs of (b) and ours (this VM is noisy)")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "piv3etl-bench-video")
    ap.add_argument("--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure")
    args = ap.parse_args()
    if args.small:
        args.seconds, args.codecs, args.repeat = 1.0, "jpegxl-lossless", 1
    from piv3etl.decode.video import ffmpeg_exe

    args.workdir.mkdir(parents=True, exist_ok=True)
    size, codec, _, suffix = CAMERAS[args.camera]
    prefix = "" if args.camera == "canon" else f"{args.camera}-"
    short = args.workdir / f"{prefix}short-{args.seconds:g}.{suffix}"
    long = args.workdir / f"{prefix}long-{4 * args.seconds:g}.{suffix}"
    for clip, seconds in ((short, args.seconds), (long, 4 * args.seconds)):
        if not clip.exists():
            make_clip(clip, seconds, args.camera)
    name = f"{'Canon' if args.camera == 'canon' else 'P20'}_01.{suffix}"  # named as the camera names its files
    ff = ffmpeg_exe()
    bare_decode, _ = timed(
        [ff, "-v", "error", "-i", str(short), "-f", "rawvideo", "-pix_fmt", "rgb24", "-y", "/dev/null"]
    )
    png_dir = args.workdir / "png"

    def png_export() -> tuple[float, float]:
        shutil.rmtree(png_dir, ignore_errors=True)
        png_dir.mkdir()
        return timed([ff, "-v", "error", "-i", str(short), str(png_dir / "%06d.png")])

    png, png_cpu = png_export()
    png_bytes = sum(p.stat().st_size for p in png_dir.iterdir())
    n_png = len(list(png_dir.iterdir()))
    print(
        f"{n_png} frames of {size[0]}×{size[1]} {'H.264' if codec == 'libx264' else 'H.265'} "
        f"({short.stat().st_size / n_png / 1024:.0f} KiB/frame in the source); raw RGB "
        f"{size[0] * size[1] * 3 / 1024:.0f} KiB/frame, PNG export {png_bytes / n_png / 1024:.0f} KiB/frame"
    )
    print(
        f"(a) bare ffmpeg decode → /dev/null: {bare_decode:.2f} s ({n_png / bare_decode:.0f} fps); "
        f"(c) ffmpeg → one PNG per frame: {png:.2f} s ({n_png / png:.1f} fps)"
    )
    for codec_name in args.codecs.split(","):
        label, config = CODECS[codec_name]
        # Interleaved, best of N each: this VM's speed drifts by tens of percent within minutes.
        runs = [
            (
                bare_zarr(short, args.workdir / f"bare-{codec_name}.zarr", config, False, size),
                bare_zarr(short, args.workdir / f"bare-{codec_name}.zarr", config, True, size),
                ours(short, args.workdir / f"ours-{codec_name}", config, name),
                png_export(),
            )
            for _ in range(args.repeat)
        ]
        b_default = min(r[0] for r in runs)
        b = min(r[1] for r in runs)
        mine = min((r[2] for r in runs), key=lambda r: r["seconds"])
        png = min([png, *(r[3][0] for r in runs)])
        png_cpu = min([png_cpu, *(r[3][1] for r in runs)])
        mine_cpu = min(r[2]["cpu"] for r in runs)
        mine_long = ours(long, args.workdir / f"ours-{codec_name}-long", config, name)
        frames, sec = mine["frames"], mine["seconds"]
        print(f"\n[{label}]")
        print(
            f"  (b) bare decode + bare Zarr write, same chunks/codec, zarr's default array config: "
            f"{b_default:.2f} s ({frames / b_default:.1f} fps)"
        )
        print(f"  (b) the same with write_empty_chunks=True, as ours: {b:.2f} s ({frames / b:.1f} fps)")
        print(
            f"  ours (ingest_in_process: decode+store+timestamps+motion+manifests): {sec:.2f} s "
            f"({frames / sec:.1f} fps)"
        )
        print(f"  ours vs (b): {b / sec:.2f}× (goal ≥ 1.0; vs zarr's default config {b_default / sec:.2f}×)")
        print(f"  ours vs (c) PNG export: {png / sec:.2f}× (goal ≥ 3)")
        print(
            f"  CPU: ours {mine_cpu:.1f} s (whole process: imports, ffmpeg, writers), PNG export {png_cpu:.1f} s "
            f"→ {png_cpu / mine_cpu:.2f}× less CPU than the PNG export"
        )
        print(
            f"  peak RSS: {mine['rss_mib']:.0f} MiB for {frames} frames, {mine_long['rss_mib']:.0f} MiB for "
            f"{mine_long['frames']} frames ({mine_long['rss_mib'] / mine['rss_mib'] - 1:+.1%}; goal within 10 %)"
        )
        print(
            f"  stored: {mine['stored_bytes'] / frames / 1024:.0f} KiB/frame "
            f"({mine['stored_bytes'] / png_bytes:.2f}× the PNG export, "
            f"{mine['stored_bytes'] / short.stat().st_size:.1f}× the source video)"
        )


if __name__ == "__main__":
    main()
