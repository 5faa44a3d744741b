"""Training: resumable, seeded, metrics to Parquet. A run directory holds ``config.json`` (NVSConfig + data source),
``checkpoint.pt`` (models, optimisers, step; written atomically) and ``metrics.parquet`` (one row per step).

The data source is a dict: ``{"store": PATH}`` (ZED recordings with depth and poses) or ``{"rgbd": [FOLDER, …],
"depth_scale": 1000, "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}`` (RGB-D folders, see ``piv3etl.nvs.data``; K
optional when each folder has intrinsics.json).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader, Sampler

from piv3etl.config import NVSConfig
from piv3etl.errors import ConfigError
from piv3etl.nvs.data import RGBDPairs, folder_sequences, open_store_sequences, split_frames, store_sequence_specs
from piv3etl.nvs.losses import PatchDiscriminator, generator_losses, load_vgg, lsgan_d_loss
from piv3etl.nvs.models import NVSGenerator

log = logging.getLogger(__name__)
CHECKPOINT, METRICS, CONFIG = "checkpoint.pt", "metrics.parquet", "config.json"


def manifest_versions(source: dict[str, Any]) -> dict[str, int] | None:
    """The Delta versions of a store source's manifest tables now (what a run reads); None for RGB-D folders."""
    if "store" not in source:
        return None
    from piv3etl.store.manifest import Manifests, require_store

    return Manifests(require_store(source["store"]) / "manifests").versions()


def make_dataset(
    source: dict[str, Any], cfg: NVSConfig, part: str, *, random_crop: bool, versions: dict[str, int] | None = None
) -> RGBDPairs:
    """Pairs of the ``part`` ("train", "test" or "all") of ``source``'s sequences; a store is read at the
    manifest ``versions`` given (its lineage), else at its current ones."""
    if "store" in source:
        # Manifests are read here, once; DataLoader workers (forked) only open the arrays.
        factory = functools.partial(
            open_store_sequences, source["store"], store_sequence_specs(source["store"], versions)
        )
    elif "rgbd" in source:
        K = np.asarray(source["K"], np.float64) if source.get("K") is not None else None
        factory = functools.partial(
            folder_sequences, list(source["rgbd"]), depth_scale=float(source.get("depth_scale", 1000.0)), K=K
        )
    else:
        raise ConfigError(f"NVS data source needs 'store' or 'rgbd', got {sorted(source)}")
    ds = RGBDPairs(
        factory,
        size=cfg.image_size,
        max_gap=cfg.max_gap,
        random_crop=random_crop,
        short_side=cfg.short_side,
        seed=cfg.seed,
        frames=split_frames(cfg.held_out, part),
    )
    if len(ds) == 0:
        raise ConfigError(f"no {part} pairs in {source}: sequences need depth, tracked poses and ≥ 2 frames")
    return ds


class StreamSampler(Sampler[int]):
    """Endless reproducible stream of indices: epoch e is a seeded permutation, offset by e·N (see RGBDPairs)."""

    def __init__(self, n: int, seed: int, start: int = 0):
        self.n, self.seed, self.start = n, seed, start

    def __iter__(self) -> Iterator[int]:
        position = self.start
        while True:
            epoch, offset = divmod(position, self.n)
            order = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed * 100003 + epoch))
            for i in order[offset:].tolist():
                yield epoch * self.n + i
                position += 1


def build_models(cfg: NVSConfig) -> tuple[NVSGenerator, PatchDiscriminator]:
    torch.manual_seed(cfg.seed)
    gen = NVSGenerator(
        cfg.variant,
        size=cfg.image_size,
        base_channels=cfg.base_channels,
        points=cfg.points,
        use_translation=cfg.use_translation,
    )
    return gen, PatchDiscriminator(cfg.disc_channels)


def _save_atomic(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _write_metrics(rows: list[dict[str, Any]], path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    os.replace(tmp, path)


def load_checkpoint(run: Path) -> dict[str, Any]:
    return torch.load(run / CHECKPOINT, map_location="cpu", weights_only=True)  # tensors and numbers only


def batch_to(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v.float() if isinstance(v, torch.Tensor) and v.dtype == torch.bool else v for k, v in batch.items()}


def train(
    run_dir: str | os.PathLike[str],
    source: dict[str, Any],
    cfg: NVSConfig,
    steps: int,
    progress: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Train until ``steps`` total steps (resuming a run directory where it stopped). Returns a summary."""
    previous_threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(Path(run_dir), source, cfg, steps, progress)
    finally:
        torch.set_num_threads(previous_threads)


def _train(
    run: Path,
    source: dict[str, Any],
    cfg: NVSConfig,
    steps: int,
    progress: Callable[[int, dict[str, float]], None] | None,
) -> dict[str, Any]:
    run.mkdir(parents=True, exist_ok=True)
    if (run / CONFIG).exists():
        saved = json.loads((run / CONFIG).read_text())
        if saved["config"] != json.loads(json.dumps(cfg.to_dict())) or saved["source"] != source:
            raise ConfigError(f"{run} was trained with another config or data; use a new --out directory")
        versions = saved.get("manifest_versions")  # a resumed run reads exactly what it started on
    else:
        versions = manifest_versions(source)
        (run / CONFIG).write_text(
            json.dumps({"config": cfg.to_dict(), "source": source, "manifest_versions": versions}, indent=2)
        )
    gen, disc = build_models(cfg)
    opt_g = torch.optim.Adam(gen.parameters(), lr=cfg.lr, betas=cfg.betas)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr, betas=cfg.betas)
    step, rows = 0, []
    if (run / CHECKPOINT).exists():
        state = load_checkpoint(run)
        gen.load_state_dict(state["generator"])
        disc.load_state_dict(state["discriminator"])
        opt_g.load_state_dict(state["opt_g"])
        opt_d.load_state_dict(state["opt_d"])
        step = int(state["step"])
        torch.set_rng_state(state["rng"])
        if (run / METRICS).exists():
            rows = [r for r in pq.read_table(run / METRICS).to_pylist() if r["step"] <= step]
        log.info("resuming %s at step %d", run, step)
    vgg = load_vgg(cfg.vgg_weights) if cfg.vgg_weight else None
    dataset = make_dataset(source, cfg, "train", random_crop=True, versions=versions)
    loader = DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        num_workers=cfg.loader_workers,
        sampler=StreamSampler(len(dataset), cfg.seed, start=step * cfg.batch_size),
        persistent_workers=False,
    )
    gen.train()
    disc.train()
    t0 = time.perf_counter()
    batches = iter(loader)
    while step < steps:
        b = batch_to(next(batches))
        out = gen(b["src"], b["T_src_to_tgt"], b["K"], b["depth_src"] * b["valid_src"], b["depth_tgt"] * b["valid_tgt"])
        d_loss = torch.zeros(())
        if cfg.gan_weight:
            d_loss = lsgan_d_loss(disc(b["tgt"]), disc(out["output"].detach()))
            opt_d.zero_grad()
            d_loss.backward()
            opt_d.step()
        terms = generator_losses(
            out,
            b["tgt"],
            disc(out["output"]) if cfg.gan_weight else None,
            l1_weight=cfg.l1_weight,
            gan_weight=cfg.gan_weight,
            vgg_weight=cfg.vgg_weight,
            vgg=vgg,
        )
        opt_g.zero_grad()
        terms["total"].backward()
        opt_g.step()
        step += 1
        row = {
            "step": step,
            **{k: float(v.detach()) for k, v in terms.items()},
            "d_loss": float(d_loss.detach()),
            "seconds": time.perf_counter() - t0,
        }
        rows.append(row)
        if progress:
            progress(step, row)
        if step % cfg.checkpoint_every == 0 or step == steps:
            _save_atomic(
                {
                    "step": step,
                    "generator": gen.state_dict(),
                    "discriminator": disc.state_dict(),
                    "opt_g": opt_g.state_dict(),
                    "opt_d": opt_d.state_dict(),
                    "rng": torch.get_rng_state(),
                },
                run / CHECKPOINT,
            )
            _write_metrics(rows, run / METRICS)  # after the checkpoint: never a metric the checkpoint lacks
    return {
        "run": str(run),
        "variant": cfg.variant,
        "steps": step,
        "pairs": len(dataset),
        "manifest_versions": versions,
        "final_total": rows[-1]["total"] if rows else None,
    }
