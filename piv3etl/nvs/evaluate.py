"""Evaluation: trained runs × held-out pairs of a data source → L1 and SSIM (and PSNR) per run, as a Parquet table,
a markdown table like the original work's tables, and a PNG grid of source / predictions / target."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader

from piv3etl.config import NVSConfig
from piv3etl.nvs.metrics import l1_per_image, psnr, ssim_per_image
from piv3etl.nvs.train import CONFIG, batch_to, build_models, load_checkpoint, make_dataset, manifest_versions


def dataset_name(source: dict[str, Any]) -> str:
    if "store" in source:
        return f"store:{Path(source['store']).name}"
    return "rgbd:" + "+".join(Path(p).name for p in source["rgbd"])


def load_run(run: str | os.PathLike[str]) -> tuple[NVSConfig, dict[str, Any], torch.nn.Module, int]:
    """(config, the run's config.json — source and manifest_versions —, generator, steps trained)."""
    run = Path(run)
    meta = json.loads((run / CONFIG).read_text())
    cfg = NVSConfig.from_dict(meta["config"])
    gen, _ = build_models(cfg)
    state = load_checkpoint(run)
    gen.load_state_dict(state["generator"])
    return cfg, meta, gen.eval(), int(state["step"])


@torch.no_grad()
def predict(gen: torch.nn.Module, batch: dict[str, Any]) -> torch.Tensor:
    b = batch_to(batch)
    return gen(b["src"], b["T_src_to_tgt"], b["K"], b["depth_src"] * b["valid_src"], b["depth_tgt"] * b["valid_tgt"])[
        "output"
    ].clamp(0, 1)


def evaluate(
    runs: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    source: dict[str, Any] | None = None,
    *,
    batch_size: int = 8,
    grid_examples: int = 4,
) -> list[dict[str, Any]]:
    """Score each run on the held-out pairs of ``source`` (default: each run's own training source)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, grid_cols, grid_base = [], [], None
    for run in runs:
        cfg, meta, gen, steps = load_run(run)
        data = source or meta["source"]
        # The run's own store is read as it was trained on it; another source as it is now.
        versions = meta.get("manifest_versions") if source is None else manifest_versions(data)
        test = make_dataset(data, cfg, "test", random_crop=False, versions=versions)
        l1s: list[float] = []
        ssims: list[float] = []
        psnrs: list[float] = []
        examples: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for batch in DataLoader(test, batch_size=batch_size, shuffle=False):
            pred = predict(gen, batch)
            l1s += l1_per_image(pred, batch["tgt"]).tolist()
            ssims += ssim_per_image(pred, batch["tgt"]).tolist()
            psnrs += [psnr(p[None], t[None]) for p, t in zip(pred, batch["tgt"])]
            if len(examples) < grid_examples:
                examples += [(s, p, t) for s, p, t in zip(batch["src"], pred, batch["tgt"])]
        rows.append(
            {
                "variant": cfg.variant,
                "dataset": dataset_name(data),
                "run": str(run),
                "steps": steps,
                "pairs": len(test),
                "l1": float(np.mean(l1s)),
                "ssim": float(np.mean(ssims)),
                "psnr": float(np.mean(psnrs)),
                "manifest_versions": json.dumps(versions, sort_keys=True) if versions else None,
            }
        )
        examples = examples[:grid_examples]
        if grid_base is None:
            grid_base = [(s, t) for s, _, t in examples]
        grid_cols.append((cfg.variant, [p for _, p, _ in examples]))
    pq.write_table(pa.Table.from_pylist(rows), out / "eval.parquet")
    (out / "eval.md").write_text(markdown_table(rows))
    if grid_base:
        write_grid(out / "examples.png", grid_base, grid_cols)
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| variant | dataset | steps | pairs | L1 ↓ | SSIM ↑ | PSNR ↑ |", "|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["dataset"], r["l1"])):
        lines.append(
            f"| {r['variant']} | {r['dataset']} | {r['steps']} | {r['pairs']} | {r['l1']:.4f} | "
            f"{r['ssim']:.4f} | {r['psnr']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def write_grid(
    path: Path, base: list[tuple[torch.Tensor, torch.Tensor]], columns: list[tuple[str, list[torch.Tensor]]]
) -> None:
    """Rows = examples; columns = source, each variant's prediction, target; titles on top."""

    def img(t: torch.Tensor) -> np.ndarray:
        return (t.permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8)

    titles = ["source", *(name for name, _ in columns), "target"]
    rows = []
    for k, (src, tgt) in enumerate(base):
        rows.append(np.hstack([img(src), *(img(preds[k]) for _, preds in columns), img(tgt)]))
    grid = np.vstack(rows)
    cell = base[0][0].shape[-1]
    header = np.full((24, grid.shape[1], 3), 255, np.uint8)
    for i, title in enumerate(titles):
        cv2.putText(header, title[:18], (i * cell + 3, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), cv2.cvtColor(np.vstack([header, grid]), cv2.COLOR_RGB2BGR))
