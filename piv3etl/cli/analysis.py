"""``piv3etl stats | report | register | pairs``: commands that analyse an ingested store."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.markup import escape

from piv3etl.cli.common import (
    CommandGroup,
    _fail,
    _quiet_orchestration,
    _reported,
    choice_option,
    console,
    dask_address_option,
    format_option,
    locate_store,
    out,
    print_dashboard,
    refuse_if_in_use,
    serial_option,
    storage_options_param,
    store_argument,
    verbose_option,
    wait_option,
    workers_option,
)
from piv3etl.cli.output import print_counts
from piv3etl.cli.progress import progress_bar, watch_run
from piv3etl.errors import Piv3Error

if TYPE_CHECKING:
    from piv3etl.store.location import Location

EXAMPLES = {
    "stats": ("piv3etl stats demo/store --workers 2", "piv3etl stats demo/store --serial --no-detect --every 30"),
    "report": ("piv3etl report demo/store", "piv3etl report s3://bucket/store --out report.html"),
    "register": ("piv3etl register demo/store", "piv3etl register demo/store --pair p20:canon zed:canon --serial"),
    "pairs": (
        "piv3etl pairs demo/store --pair p20:canon --out pairs/",
        "piv3etl pairs demo/store --pair p20:canon --out sr-pairs/ --mode sr --patch 128",
    ),
}


commands = CommandGroup()


@commands.command(examples=EXAMPLES["stats"])
def stats(
    store: str = store_argument("Store written by `piv3etl ingest` (path or s3:// URL)."),
    storage_option: list[str] = storage_options_param(),
    workers: int = workers_option(),
    dask_address: str | None = dask_address_option(),
    config_file: Path | None = typer.Option(
        None, "--config", exists=True, dir_okay=False, help="JSON file with statistics config (StatsConfig fields)."
    ),
    every: int | None = typer.Option(None, "--every", min=1, help="Sample every Nth video frame (default 10)."),
    model: Path | None = typer.Option(
        None,
        "--model",
        exists=True,
        dir_okay=False,
        help="Detector: a TensorFlow .pb (with .pbtxt beside it) or an .onnx file.",
    ),
    no_detect: bool = typer.Option(False, "--no-detect", help="Skip object detection."),
    serial: bool = serial_option(),
    wait: float = wait_option(),
    fmt: str = format_option(),
    verbose: bool = verbose_option(),
) -> None:
    """Compute dataset statistics of STORE (colour, capture time, depth density, flags, objects) into
    STORE/stats/*.parquet and STORE/stats/plots/*.png. Reruns only compute what is new."""
    _quiet_orchestration(verbose)
    root = locate_store(store, storage_option)
    from piv3etl.config import StatsConfig

    try:
        overrides = json.loads(config_file.read_text()) if config_file else {}
        if every is not None:
            overrides["video_every"] = every
        if model is not None:
            overrides.setdefault("detect", {})["model_path"] = str(model.resolve())
        if no_detect:
            overrides.setdefault("detect", {})["enabled"] = False
        config = StatsConfig.from_dict(overrides)
    except (ValueError, AttributeError, Piv3Error) as exc:
        _fail(f"bad configuration: {exc}", 2)
    summary = _run_job(
        "statistics", root, config, "piv3etl.stats.run:stats_in_process", "stats_on_dask", serial, workers,
        dask_address, wait, verbose,
    )  # fmt: skip
    print_counts(f"statistics {summary['run_id']}", summary["counts"], fmt)
    if summary["objects_skipped"]:
        console.print(f"[yellow]objects skipped:[/] {escape(summary['objects_skipped'])}")
    out.print(f"tables in {root / 'stats'}, plots in {root / 'stats' / 'plots'}")


def _run_job(
    what: str,
    root: Location,
    config: Any,
    in_process: str,
    on_dask: str,
    serial: bool,
    workers: int,
    dask_address: str | None,
    wait: float,
    verbose: bool,
) -> Any:
    """Run a store job (statistics, registration) in this process (``in_process``, "module:function") or as its
    flow on Dask (``on_dask``, a ``piv3etl.orchestration`` function), with a progress bar of its units. The store
    is checked to be a store and free first, before a cluster starts; the modules load only when used."""
    from piv3etl.records import new_run_id
    from piv3etl.store.manifest import require_store

    with _reported(what, verbose):
        require_store(root)
        refuse_if_in_use(root, wait)
    run_id = new_run_id()
    with watch_run(root, run_id, what), _reported(what, verbose):
        if serial:
            module, name = in_process.split(":")
            run = getattr(importlib.import_module(module), name)
            return run(root, config, run_id=run_id, wait_for_lock_s=wait)
        from piv3etl import orchestration

        return getattr(orchestration, on_dask)(
            root,
            config=config,
            workers=workers,
            dask_address=dask_address,
            run_id=run_id,
            wait_for_lock_s=wait,
            on_dashboard=print_dashboard,
        )


@commands.command(examples=EXAMPLES["report"])
def report(
    store: str = store_argument("Store written by `piv3etl ingest` (path or s3:// URL)."),
    out_path: Path | None = typer.Option(None, "--out", dir_okay=False, help="HTML file (default STORE/report.html)."),
    storage_option: list[str] = storage_options_param(),
) -> None:
    """Write one self-contained HTML page: run summary, failures, flagged shots, alignment and statistics."""
    from piv3etl.report import write_report

    root = locate_store(store, storage_option)
    try:
        path = write_report(root, out_path)
    except Piv3Error as exc:
        _fail(str(exc))
    out.print(f"wrote {path}")


@commands.command(examples=EXAMPLES["register"])
def register(
    store: str = store_argument("Store written by `piv3etl ingest` (path or s3:// URL)."),
    storage_option: list[str] = storage_options_param(),
    pairs: list[str] = typer.Option(
        [],
        "--pair",
        metavar="FROM:TO",
        help="Camera pair, e.g. p20:canon; repeatable (default: p20:canon, zed:canon, zed:p20).",
    ),
    config_file: Path | None = typer.Option(
        None, "--config", exists=True, dir_okay=False, help="JSON with RegisterConfig fields."
    ),
    workers: int = workers_option(),
    dask_address: str | None = dask_address_option(),
    serial: bool = serial_option(),
    wait: float = wait_option(),
    fmt: str = format_option(),
    verbose: bool = verbose_option(),
) -> None:
    """Register photo pairs and sampled aligned video frames across cameras into the `registration` table
    (a Prefect flow, one task per scene × camera pair on Dask). Reruns only register what is new."""
    _quiet_orchestration(verbose)
    root = locate_store(store, storage_option)
    from piv3etl.config import RegisterConfig

    try:
        overrides = json.loads(config_file.read_text()) if config_file else {}
        if pairs:
            overrides["pairs"] = [p.split(":", 1) for p in pairs]
            if any(len(p) != 2 for p in overrides["pairs"]):
                raise ValueError("--pair takes FROM:TO, e.g. p20:canon")
        cfg = RegisterConfig.from_dict(overrides)
    except (ValueError, Piv3Error) as exc:
        _fail(f"bad configuration: {exc}", 2)
    summary = _run_job(
        "registration", root, cfg, "piv3etl.register.run:register_in_process", "register_on_dask", serial, workers,
        dask_address, wait, verbose,
    )  # fmt: skip
    counts = {k: v for k, v in summary.items() if k not in ("run_id", "committed_rows")}
    print_counts(f"registration {summary['run_id']}", counts, fmt)


@commands.command("pairs", examples=EXAMPLES["pairs"])
def pairs_command(
    store: str = store_argument("Store with a registration table (path or s3:// URL)."),
    storage_option: list[str] = storage_options_param(),
    pair: str | None = typer.Option(
        None,
        "--pair",
        metavar="FROM:TO",
        help="Low-quality / low-resolution camera, then the high-quality one, e.g. p20:canon (as register's --pair).",
    ),
    camera_from: str | None = typer.Option(None, "--from", hidden=True, help="Old spelling of --pair's FROM."),
    camera_to: str | None = typer.Option(None, "--to", hidden=True, help="Old spelling of --pair's TO."),
    out_dir: Path = typer.Option(..., "--out", file_okay=False, help="Folder for low/, high/ and pairs.csv."),
    patch: int = typer.Option(256, "--patch", min=16, help="Patch side in pixels of the high camera."),
    stride: int | None = typer.Option(None, "--stride", min=1, help="Default: the patch size."),
    mode: str = choice_option(
        "enhance", "--mode", ("enhance", "sr"), "enhance (same size) or sr (low = patch / scale)."
    ),
    min_status: str = choice_option(
        "ok", "--min-status", ("ok", "weak"), "ok, or weak to include weaker registrations."
    ),
    keep_parallax: bool = typer.Option(False, "--keep-parallax", help="Also cut patches where parallax remains."),
    colour_normalise: bool = typer.Option(
        False, "--colour-normalise", help="Map the low patches' colours to the high camera's (recorded)."
    ),
) -> None:
    """Export pixel-aligned patch pairs of registered views as PNG (for tools that do not use our loader)."""
    from piv3etl.register.pairs import PatchPairs, export_pairs

    if pair is not None:
        camera_from, _, camera_to = pair.partition(":")
    if not camera_from or not camera_to:
        _fail("--pair takes FROM:TO, e.g. --pair p20:canon", 2)
    root = locate_store(store, storage_option)
    try:
        dataset = PatchPairs(
            root,
            camera_from,
            camera_to,
            patch=patch,
            stride=stride,
            mode=mode,
            min_status=min_status,
            exclude_parallax=not keep_parallax,
            colour_normalise=colour_normalise,
        )
        with progress_bar("writing pairs") as update:
            n = export_pairs(dataset, out_dir, progress=update)
    except Piv3Error as exc:
        _fail(str(exc))
    out.print(f"wrote {n} pairs from {len(dataset.pairs)} registered views to {out_dir}")
