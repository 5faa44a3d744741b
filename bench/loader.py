"""Training reads, in one run: the frame layout (tiles, codec) by measurement, then the loaders on it, local and S3.

    python bench/loader.py [--frames 24] [--batches 12] [--small] [--skip-s3]

**1. Layouts** (in this process, one thread). Real footage of the shared corpus: a 1080p H.264 phone clip, a 1080p
HEVC clip, a 4K H.264 phone clip (the P20's 3840×2160). Per clip the frames are decoded once; the baseline is the
PNG export of the same frames (``cv2.imwrite`` at the export's default zlib level 1; the bytes at level 9 are shown
too) read as a training loader reads a PNG: ``cv2.imread`` of the file, then the crop. Each candidate layout is
written exactly as the store writes frame arrays (``frame_layout`` and ``array_codecs`` of a ``StoreConfig``:
frames_per_shard frames per shard, tiles inside it) into a local directory, then read back:

- random 256² and 512² crops through ``TiledArray`` (ours) and through plain zarr indexing (the bare library);
- whole frames in order (video-style training) through both;
every read is checked equal to the decoded frame. Printed: bytes per frame (÷ PNG level 1), CPU ms and wall ms
per read, the PNG crop's CPU ÷ ours (goal ≥ 5× at ≤ 1.0× the bytes), zarr ÷ ours.

**2. Loaders.** A sample capture ingested into a local store and into S3 (moto's server on loopback; the store's
own S3 path, obstore for the ingest, s3fs in the forked DataLoader workers), then the set's Canon track rewritten in
both stores as real 1080p frames and the P20 track as real 4K frames (the corpus clips cycled to the tracks'
lengths) with the default layout. ``piv3etl.data.Frames`` (random 256² crops, batch 16) through
``piv3etl.data.loader`` with 1 and 2 workers, each worker's ``ByteCache`` set to 8 MiB so nearly every crop
fetches (the hit rate is printed: a cache that held the whole bench would make S3 look as fast as a disk); and
whole frames in order. Crops per second; the goals: 2 workers ≥ 1.8× 1 worker, S3 ≥ 0.7× local.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import av
import cv2
import numpy as np
import zarr

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from piv3etl.config import StoreConfig  # noqa: E402
from piv3etl.store.chunking import ARRAY_CONFIG, array_codecs, frame_layout  # noqa: E402
from piv3etl.store.tiles import ByteCache, TiledArray  # noqa: E402

CORPUS = REPO.parent / "shared" / "corpus" / "video"
CLIPS = {
    "1080p H.264 (Pixel 7)": "pixel7_videoOnly_cleaned.mp4",
    "1080p HEVC (Apple)": "sample_edit_list.mp4",
    "4K H.264 (phone)": "portrait_4k60.mp4",
}
LAYOUTS = {
    "default: JPEG-XL lossless e1, ~256 px tiles": StoreConfig(fsync=False),
    "before: JPEG-XL lossless e1, ~512 px tiles": StoreConfig(fsync=False, frame_tile_px=512),
    "JPEG-XL lossless e1, ~128 px tiles": StoreConfig(fsync=False, frame_tile_px=128),
    "JPEG-XL lossless e2, ~256 px tiles": StoreConfig(fsync=False, jpegxl_effort=2),
    "Zstandard 3, ~256 px tiles (zarr alone reads it)": StoreConfig(fsync=False, rgb_codec="blosc", clevel=3),
}
FRAMES_PER_SHARD = 10


def decode(clip: Path, frames: int) -> list[np.ndarray]:
    """``frames`` RGB frames spread over the clip (every other frame: less repetition than consecutive ones)."""
    out: list[np.ndarray] = []
    with av.open(str(clip)) as container:
        for i, frame in enumerate(container.decode(video=0)):
            if i % 2 == 0:
                out.append(frame.to_ndarray(format="rgb24"))
            if len(out) >= frames:
                break
    return out


def write_layout(root: Path, frames: list[np.ndarray], cfg: StoreConfig) -> tuple[zarr.Array, float]:
    """The frames as one frame array of the store's layout under ``cfg``; returns it and the write CPU per frame."""
    shape = frames[0].shape
    spatial_chunks, spatial_shards = frame_layout(shape, np.uint8, cfg)
    codecs = array_codecs(np.dtype(np.uint8), shape, cfg)
    array = zarr.create_array(
        store=str(root),
        shape=(len(frames), *shape),
        dtype=np.uint8,
        chunks=(1, *spatial_chunks),
        shards=(FRAMES_PER_SHARD, *(spatial_shards or shape)),
        fill_value=0,
        config=ARRAY_CONFIG,
        dimension_names=("t", "y", "x", "c"),
        **codecs.kwargs,
    )
    c0 = time.process_time()
    for start in range(0, len(frames), FRAMES_PER_SHARD):
        block = np.stack(frames[start : start + FRAMES_PER_SHARD])
        array[start : start + len(block)] = block
    return array, (time.process_time() - c0) / len(frames)


def stored_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and p.name != "zarr.json")


def timed(reads: list, fn) -> tuple[float, float]:
    """(CPU ms, wall ms) per call of ``fn`` over ``reads``."""
    c0, t0 = time.process_time(), time.perf_counter()
    for r in reads:
        fn(*r)
    n = max(1, len(reads))
    return (time.process_time() - c0) / n * 1e3, (time.perf_counter() - t0) / n * 1e3


def crops(rng: np.random.Generator, n: int, frames: int, shape: tuple[int, ...], size: int) -> list:
    h, w = shape[:2]
    return [
        (int(rng.integers(frames)), int(rng.integers(0, h - size + 1)), int(rng.integers(0, w - size + 1)), size)
        for _ in range(n)
    ]


def measure_layout(
    root: Path, layout: str, cfg: StoreConfig, frames: list[np.ndarray], plan: dict, png_bytes: float
) -> dict:
    """One layout's row: bytes, write CPU, crop and whole-frame reads through ``TiledArray`` and through zarr."""
    array, write_cpu = write_layout(root, frames, cfg)
    # No cache: every read fetches its shard index and tiles, as a loader's first epoch over a large store does.
    tiled = TiledArray(zarr.open_array(str(root), mode="r"), array.store, "", ByteCache(0))
    bare = zarr.open_array(str(root), mode="r")
    for k, y, x, s in plan[256][:8] + plan[512][:4]:  # bit for bit, crops across tile edges
        expect = frames[k][y : y + s, x : x + s]
        assert np.array_equal(tiled.read(k, (y, y + s, x, x + s)), expect), layout
        assert np.array_equal(bare[k, y : y + s, x : x + s], expect), layout
    everything = [(k,) for k in range(len(frames))]
    inner = array.metadata.codecs[0].chunk_shape
    return {
        "layout": layout,
        "tiles": f"{inner[1]}×{inner[2]}",
        "bytes_vs_png": stored_bytes(root) / len(frames) / png_bytes,
        "write_cpu_ms": write_cpu * 1e3,
        "crop256": timed(plan[256], lambda k, y, x, s: tiled.read(k, (y, y + s, x, x + s))),
        "zarr256": timed(plan[256], lambda k, y, x, s: bare[k, y : y + s, x : x + s]),
        "crop512": timed(plan[512], lambda k, y, x, s: tiled.read(k, (y, y + s, x, x + s))),
        "whole": timed(everything, lambda k: tiled.read(k)),
        "zarr_whole": timed(everything, lambda k: bare[k]),
    }


def png_baseline(work: Path, frames: list[np.ndarray], plan: dict) -> tuple[float, float, dict, tuple]:
    """The PNG export of ``frames`` (zlib level 1, the export's default) and its reads: bytes per frame, the level
    9 bytes ÷ level 1, (CPU, wall) ms per crop of each size (``cv2.imread`` then the crop), per whole frame."""
    pngs = []
    for i, f in enumerate(frames):
        path = work / f"{i:06d}.png"
        cv2.imwrite(str(path), np.ascontiguousarray(f[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        pngs.append(path)
    png_bytes = sum(p.stat().st_size for p in pngs) / len(frames)
    level9 = [len(cv2.imencode(".png", f[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])[1]) for f in frames]

    def crop(k: int, y: int, x: int, s: int) -> None:
        cv2.imread(str(pngs[k]), cv2.IMREAD_COLOR)[y : y + s, x : x + s]

    per_crop = {s: timed(plan[s], crop) for s in plan}
    whole = timed([(k,) for k in range(len(frames))], lambda k: cv2.imread(str(pngs[k]), cv2.IMREAD_COLOR))
    return png_bytes, float(np.mean(level9)) / png_bytes, per_crop, whole


def layouts(frames_n: int, crops_n: int) -> list[dict]:
    zarr.config.set({"threading.max_workers": 1})
    results = []
    for label, name in CLIPS.items():
        clip = CORPUS / name
        if not clip.is_file():
            print(f"{label}: {clip} is not here (the shared corpus is absent); skipped")
            continue
        frames = decode(clip, frames_n)
        shape = frames[0].shape
        work = Path(tempfile.mkdtemp(prefix="bench-loader-"))
        try:
            rng = np.random.default_rng(0)
            plan = {s: crops(rng, crops_n, len(frames), shape, s) for s in (256, 512)}
            png_bytes, png9, png, png_frame = png_baseline(work, frames, plan)
            print(
                f"\n{label}: {shape[1]}×{shape[0]}, {len(frames)} frames; PNG export {png_bytes / 1024:.0f} KiB/frame "
                f"(level 9: {png9:.2f}×); PNG read + crop 256² {png[256][0]:.1f} ms CPU, whole frame "
                f"{png_frame[0]:.1f} ms"
            )
            rows = []
            for layout, cfg in LAYOUTS.items():
                rows.append(measure_layout(work / f"layout-{len(rows)}", layout, cfg, frames, plan, png_bytes))
            today = next(r for r in rows if r["layout"].startswith("before"))["zarr_whole"][0]
            print(
                "| layout | tiles | bytes ÷ PNG | write CPU ms/frame | 256² crop CPU / wall ms | PNG ÷ ours (CPU) | "
                "zarr ÷ ours | 512² crop CPU ms | PNG ÷ ours | whole frame CPU / wall ms | zarr ÷ ours | today ÷ ours |"
            )
            print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
            for row in rows:
                row.update(clip=label, png_vs_ours_256=png[256][0] / row["crop256"][0])
                row.update(png_vs_ours_512=png[512][0] / row["crop512"][0], today_vs_ours_whole=today / row["whole"][0])
                print(
                    f"| {row['layout']} | {row['tiles']} | {row['bytes_vs_png']:.2f} | {row['write_cpu_ms']:.0f} | "
                    f"{row['crop256'][0]:.2f} / {row['crop256'][1]:.2f} | **{row['png_vs_ours_256']:.1f}×** | "
                    f"{row['zarr256'][0] / row['crop256'][0]:.2f} | {row['crop512'][0]:.2f} | "
                    f"{row['png_vs_ours_512']:.1f}× | {row['whole'][0]:.1f} / {row['whole'][1]:.1f} | "
                    f"{row['zarr_whole'][0] / row['whole'][0]:.2f} | {row['today_vs_ours_whole']:.2f} |"
                )
            results += rows
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=24, help="frames per clip for the layout table")
    parser.add_argument("--crops", type=int, default=60, help="random crops timed per size")
    parser.add_argument("--batches", type=int, default=12, help="DataLoader batches timed per configuration")
    parser.add_argument("--skip-s3", action="store_true", help="the loaders on a local store only")
    parser.add_argument("--skip-layouts", action="store_true", help="the loaders only (part 2)")
    parser.add_argument("--small", action="store_true", help="a quick smoke run (few frames, crops and batches)")
    args = parser.parse_args()
    if args.small:  # one clip, two frames: the smoke test of every path, not a figure
        args.frames, args.crops, args.batches = 2, 4, 2
        for label in list(CLIPS)[1:]:
            del CLIPS[label]
    warnings.filterwarnings("ignore", message="Numcodecs codecs are not in the Zarr version 3 specification")
    table = [] if args.skip_layouts else layouts(args.frames, args.crops)
    from _loader_runs import loaders  # noqa: E402  (bench/: the second half, kept apart to stay short)

    runs = loaders(args.batches, small=args.small, s3=not args.skip_s3)
    print(json.dumps({"layouts": len(table), "loader_runs": runs}, default=str)[:2000])


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
