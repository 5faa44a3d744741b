"""``piv3etl nvs train | eval``: novel-view-synthesis training and evaluation from a store or RGB-D folders."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer
from rich.progress import TextColumn

from piv3etl.cli.common import (
    CommandsGroup,
    _fail,
    choice_option,
    command,
    console,
    format_option,
    legacy_store_option,
    locate_store,
    storage_options_param,
    store_argument,
)
from piv3etl.cli.output import print_document, print_rows
from piv3etl.cli.progress import bar
from piv3etl.config import NVS_VARIANTS
from piv3etl.errors import Piv3Error

nvs_app = typer.Typer(
    cls=CommandsGroup,
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode="rich",
    help="Novel-view synthesis: train a variant on a store or RGB-D folders; evaluate runs.",
)


def _source(
    store: str | None, rgbd: list[Path], depth_scale: float, storage_option: list[str] | None = None
) -> dict[str, Any]:
    if bool(store) == bool(rgbd):
        _fail("give either a STORE or --rgbd (one or more folders)", 2)
    if store:
        return {"store": locate_store(store, storage_option).url}  # a URL: options are never recorded
    return {"rgbd": [str(p.resolve()) for p in rgbd], "depth_scale": depth_scale}


@command(
    nvs_app,
    "train",
    examples=(
        "piv3etl nvs train demo/store --out runs/baseline --steps 1000",
        "piv3etl nvs train --rgbd tum/fr1_desk --depth-scale 5000 --out runs/tum",
    ),
)
def train_command(
    store: str | None = store_argument(
        "Store with ZED recordings (depth + poses): a path or s3:// URL. Or give --rgbd.", required=False
    ),
    out_dir: Path = typer.Option(..., "--out", file_okay=False, help="Run directory (resumed if it exists)."),
    legacy_store: str | None = legacy_store_option(),
    storage_option: list[str] = storage_options_param(),
    rgbd: list[Path] = typer.Option(
        [], "--rgbd", exists=True, file_okay=False, help="RGB-D folder (color/, depth/, trajectory); repeatable."
    ),
    depth_scale: float = typer.Option(1000.0, "--depth-scale", help="Depth PNG units per metre (TUM: 5000)."),
    variant: str = choice_option("baseline", "--variant", tuple(NVS_VARIANTS), "The model variant (docs/nvs.md)."),
    steps: int = typer.Option(1000, "--steps", min=1, help="Train until this many steps in total."),
    config_file: Path | None = typer.Option(
        None, "--config", exists=True, dir_okay=False, help="JSON with NVSConfig fields."
    ),
) -> None:
    """Train one variant; checkpoints and metrics.parquet go to --out, and a rerun resumes."""
    from piv3etl.config import NVSConfig
    from piv3etl.nvs.train import train

    source = _source(legacy_store or store, rgbd, depth_scale, storage_option)
    try:
        overrides = json.loads(config_file.read_text()) if config_file else {}
        cfg = NVSConfig.from_dict({**overrides, "variant": variant})
    except (ValueError, Piv3Error) as exc:
        _fail(f"bad configuration: {exc}", 2)
    with bar(TextColumn("{task.fields[loss]}")) as shown:
        task = shown.add_task(f"training {variant}", total=steps, loss="")

        def progress(step: int, row: dict[str, float]) -> None:
            shown.update(task, completed=step, loss=f"loss {row['total']:.3f}")

        try:
            summary = train(out_dir, source, cfg, steps, progress=progress)
        except Piv3Error as exc:
            _fail(str(exc))
    print_document(summary)


@command(
    nvs_app,
    "eval",
    examples=(
        "piv3etl nvs eval demo/store --runs runs/baseline runs/nd-tgt --out nvs-eval",
        "piv3etl nvs eval --runs runs/tum --rgbd tum/fr1_desk --depth-scale 5000",
    ),
)
def eval_command(
    store: str | None = store_argument(
        "Store to evaluate on (path or s3:// URL); default: each run's own source.", required=False
    ),
    runs: list[Path] = typer.Option(
        ...,
        "--runs",
        exists=True,
        file_okay=False,
        help="Run directories of `piv3etl nvs train` (several, or repeat it).",
    ),
    legacy_store: str | None = legacy_store_option(),
    storage_option: list[str] = storage_options_param(),
    rgbd: list[Path] = typer.Option(
        [], "--rgbd", exists=True, file_okay=False, help="Evaluate on these RGB-D folders instead of a store."
    ),
    depth_scale: float = typer.Option(1000.0, "--depth-scale", help="Depth PNG units per metre of --rgbd (TUM: 5000)."),
    out_dir: Path = typer.Option(
        Path("nvs-eval"), "--out", file_okay=False, help="Where eval.parquet, eval.md and examples.png go."
    ),
    fmt: str = format_option(),
) -> None:
    """Score runs on the held-out pairs: a variant × dataset table of L1, SSIM and PSNR, and an example grid."""
    from piv3etl.nvs.evaluate import evaluate

    store = legacy_store or store
    source = _source(store, rgbd, depth_scale, storage_option) if (store or rgbd) else None
    try:
        rows = evaluate(runs, out_dir, source)
    except (Piv3Error, FileNotFoundError) as exc:
        _fail(str(exc))
    columns = list(rows[0]) if rows else ["run"]
    print_rows(columns, [[r.get(c) for c in columns] for r in rows], fmt)
    console.print(f"wrote {out_dir / 'eval.parquet'}, {out_dir / 'eval.md'}, {out_dir / 'examples.png'}")
