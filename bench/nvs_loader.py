"""NVS data loading, in one run:

    python bench/nvs_loader.py [--frames 40] [--steps 4] [--batch 16]

1. Training-step time (256² crops, batch 16, the default model, Adam) with batches from the Zarr-backed
   ``RGBDPairs`` through a DataLoader (1 worker process), vs. the same batches already in memory as tensors.
   Goal from the issue: ≤ 1.1×.
2. Random 256² crop reads of 1920×1080 frames: from Zarr (``Sequence.read_rgb`` with a window: only the chunks it
   touches) vs. from the same frames as PNG files (decode, then crop). Goal: ≥ 5× faster. Timed for the default
   frame codec (lossless JPEG-XL) and for Zstandard (``store.rgb_codec = "blosc"``), the same frames.

The recording is written with the store's own chunking (``ArrayStore`` + ``FrameStream``, as ingest writes ZED
recordings); frames are rendered textured planes, depth is exact.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piv3etl.config import NVSConfig, StoreConfig  # noqa: E402
from piv3etl.nvs.data import RGBDPairs, Sequence  # noqa: E402
from piv3etl.nvs.losses import generator_losses, lsgan_d_loss  # noqa: E402
from piv3etl.nvs.train import batch_to, build_models  # noqa: E402
from piv3etl.sample.rgbd import PLANES, camera_pose, render, texture  # noqa: E402
from piv3etl.store.zarr_store import (
    ArrayStore,  # noqa: E402
    read_window,  # noqa: E402
)

W, H = 1920, 1080
K = np.array([[1060.0, 0, 959.5], [0, 1060.0, 539.5], [0, 0, 1.0]])


CODECS = {
    "lossless JPEG-XL (default)": StoreConfig(fsync=False),
    "Zstandard": StoreConfig(fsync=False, rgb_codec="blosc"),
}


def render_frames(root: Path, frames: int) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[Path]]:
    """The recording's (RGB, depth) frames, rendered once for every codec's store, and the same RGB as PNG files."""
    rng = np.random.default_rng(0)
    textures = [texture(rng) for _ in PLANES]
    rendered, pngs = [], []
    (root / "png").mkdir()
    for k in range(frames):
        rgb, depth = render(camera_pose(k), K, (W, H), textures)
        rendered.append((rgb, depth))
        path = root / "png" / f"{k:05d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        pngs.append(path)
    return rendered, pngs


def write_recording(root: Path, rendered: list[tuple[np.ndarray, np.ndarray]], cfg: StoreConfig) -> Path:
    store = ArrayStore.open(root)
    with store.stage("videos/zed/set01/bench-0000000000", {}, cfg) as staged:
        rgb_s = staged.stream(
            "frames",
            (H, W, 3),
            kind="frames",
            dims=("t", "y", "x", "c"),
            frames_per_shard=10,
            attributes={},
            writer=None,
        )
        depth_s = staged.stream(
            "depth",
            (H, W),
            kind="depth",
            dims=("t", "y", "x"),
            frames_per_shard=10,
            attributes={},
            writer=None,
            dtype=np.uint16,
        )
        for rgb, depth in rendered:
            rgb_s.append(rgb)
            depth_s.append(depth)
        rgb_s.close()
        depth_s.close()
        staged.commit()
    return root


def zarr_sequence(store_root: Path, frames: int) -> Sequence:
    store = ArrayStore(store_root)
    rgb, depth = (store.open_array(f"videos/zed/set01/bench-0000000000/{n}") for n in ("frames", "depth"))
    poses = tuple(camera_pose(k) @ np.diag([1, 1, 1, 1.0]) for k in range(frames))
    for p in poses:
        p[:3, 3] *= 1000  # m → mm, as the store's poses
    return Sequence(
        "bench",
        frames,
        (H, W),
        K,
        poses,
        lambda i, w, a=rgb: read_window(a, i, w),
        lambda i, w, a=depth: read_window(a, i, w),
    )


class ZarrFactory:
    def __init__(self, root: Path, frames: int):
        self.root, self.frames = root, frames

    def __call__(self) -> list[Sequence]:
        return [zarr_sequence(self.root, self.frames)]


def step_fn(cfg: NVSConfig):
    gen, disc = build_models(cfg)
    opt_g = torch.optim.Adam(gen.parameters(), lr=cfg.lr, betas=cfg.betas)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr, betas=cfg.betas)

    def step(b: dict) -> None:
        b = batch_to(b)
        out = gen(b["src"], b["T_src_to_tgt"], b["K"], b["depth_src"], b["depth_tgt"])
        d = lsgan_d_loss(disc(b["tgt"]), disc(out["output"].detach()))
        opt_d.zero_grad()
        d.backward()
        opt_d.step()
        terms = generator_losses(out, b["tgt"], disc(out["output"]), l1_weight=10, gan_weight=2, vgg_weight=0, vgg=None)
        opt_g.zero_grad()
        terms["total"].backward()
        opt_g.step()

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--crops", type=int, default=60)
    ap.add_argument("--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure")
    args = ap.parse_args()
    if args.small:
        args.frames, args.steps, args.batch, args.crops = 8, 1, 2, 4
    work = Path(tempfile.mkdtemp(prefix="piv3etl-bench-nvs-"))
    try:
        rendered, pngs = render_frames(work, args.frames)
        roots = {
            name: write_recording(work / f"store{i}", rendered, store_cfg)
            for i, (name, store_cfg) in enumerate(CODECS.items())
        }
        del rendered
        store_root = roots[next(iter(CODECS))]
        ds = RGBDPairs(ZarrFactory(store_root, args.frames), size=256, max_gap=3, random_crop=True)
        cfg = NVSConfig(variant="nd-tgt", batch_size=args.batch)
        loader = DataLoader(
            ds,
            batch_size=args.batch,
            shuffle=True,
            num_workers=1,
            persistent_workers=True,
            generator=torch.Generator().manual_seed(0),
        )
        batches = iter(loader)
        in_memory = [next(batches) for _ in range(args.steps)]  # also warms the worker up
        step = step_fn(cfg)
        step(in_memory[0])  # warm-up (allocations, oneDNN kernels)
        t0 = time.perf_counter()
        for b in in_memory:
            step(b)
        memory_s = (time.perf_counter() - t0) / args.steps
        t0 = time.perf_counter()
        for _ in range(args.steps):
            step(next(batches))
        zarr_s = (time.perf_counter() - t0) / args.steps
        print(
            f"training step (batch {args.batch}, 256², nd-tgt): in memory {memory_s:.2f} s, from Zarr "
            f"{zarr_s:.2f} s → {zarr_s / memory_s:.3f}× (goal ≤ 1.1×)"
        )

        rng = np.random.default_rng(1)
        windows = [
            (int(rng.integers(0, args.frames)), int(rng.integers(0, H - 256)), int(rng.integers(0, W - 256)))
            for _ in range(args.crops)
        ]

        def crops_from_png() -> float:
            t0 = time.perf_counter()
            for i, y, x in windows:
                cv2.cvtColor(cv2.imread(str(pngs[i]))[y : y + 256, x : x + 256], cv2.COLOR_BGR2RGB)
            return (time.perf_counter() - t0) / len(windows)

        for name, root in roots.items():
            seq = zarr_sequence(root, args.frames)
            png_crop = crops_from_png()  # next to each codec's reads: this VM's speed drifts
            t0 = time.perf_counter()
            for i, y, x in windows:
                seq.read_rgb(i, (y, y + 256, x, x + 256))
            zarr_crop = (time.perf_counter() - t0) / len(windows)
            print(
                f"random 256² crop of a 1080p frame, {name}: Zarr {zarr_crop * 1000:.1f} ms, PNG "
                f"{png_crop * 1000:.1f} ms → {png_crop / zarr_crop:.1f}× faster (goal ≥ 5×)"
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
