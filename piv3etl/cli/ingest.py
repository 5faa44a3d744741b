"""``piv3etl sample | ingest | serve | calib``: commands that make a capture, turn it into a store or read its
calibration."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.markup import escape

from piv3etl.cli.common import (
    EXIT_FAILED_INPUTS,
    CommandGroup,
    _fail,
    _quiet_orchestration,
    console,
    dask_address_option,
    format_option,
    legacy_store_option,
    locate,
    out,
    print_dashboard,
    refuse_if_in_use,
    serial_option,
    storage_options_param,
    store_argument,
    store_then_input,
    verbose_option,
    wait_option,
    workers_option,
)
from piv3etl.cli.output import print_counts, print_document
from piv3etl.cli.progress import watch_run
from piv3etl.errors import Piv3Error

if TYPE_CHECKING:
    import duckdb


commands = CommandGroup()


@commands.command(
    examples=(
        "piv3etl sample demo/capture --scenes 6 --seed 0",
        "piv3etl sample big/capture --full-res --video-sets 2",
    ),
)
def sample(
    out_dir: Path = typer.Argument(..., help="Folder to write the sample capture into."),
    scenes: int = typer.Option(6, "--scenes", min=1, max=500, help="Number of photo scenes (pairing indices)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed writes the same files."),
    full_res: bool = typer.Option(
        False, "--full-res", help="Real sensor sizes (6720×4480, 5120×3840; video 1920×1080 and 3840×2160)."
    ),
    video_sets: int = typer.Option(1, "--video-sets", min=0, max=50, help="VIDEO_DATA sets (Canon + P20 clip)."),
    zed_pairs: int = typer.Option(
        2, "--zed-pairs", min=0, max=500, help="Rendered ZED stereo pairs with exact depth (+ their calib.txt)."
    ),
) -> None:
    """Write a synthetic PIV3CAMS-layout capture with known ground truth (OUT/ground_truth.json)."""
    from piv3etl.sample import make_sample

    truth = make_sample(
        out_dir, scenes=scenes, seed=seed, full_res=full_res, video_sets=video_sets, zed_pairs=zed_pairs
    )
    out.print(
        f"wrote {truth['counts']['images']} images ({zed_pairs} of them ZED stereo pairs), "
        f"{truth['counts']['videos']} videos, "
        f"{truth['counts']['failures']} deliberately broken files and ground truth to {out_dir}"
    )


@commands.command(
    examples=(
        "piv3etl ingest demo/store demo/capture --workers 2 --no-clip-limits",
        "piv3etl ingest s3://bucket/store s3://bucket/capture --dask-address tcp://10.0.0.5:8786",
        "piv3etl ingest demo/store demo/capture --serial",
    ),
)
def ingest(
    store: str = store_argument("Output store: a path or s3://bucket/prefix (created if missing)."),
    input_root: str | None = typer.Argument(
        None, metavar="INPUT", show_default=False, help="Capture folder or s3://bucket/prefix to ingest."
    ),
    legacy_store: str | None = legacy_store_option(),
    storage_option: list[str] = storage_options_param(),
    workers: int = workers_option(),
    dask_address: str | None = dask_address_option(),
    config_file: Path | None = typer.Option(
        None,
        "--config",
        exists=True,
        dir_okay=False,
        help="JSON file with config overrides (docs/cli.md, Configuration).",
    ),
    linear16: bool = typer.Option(False, "--linear16", help="Also store linear 16-bit RGB of every raw."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Retry inputs that failed before."),
    offsets: list[str] = typer.Option(
        [],
        "--offset",
        metavar="SET:CAMERA=SECONDS",
        help="Hand-set start offset of a camera in a video set, e.g. "
        "set01:p20=0.233 (t_reference = t_camera + offset); repeatable.",
    ),
    max_side: int | None = typer.Option(
        None, "--max-side", min=16, help="Downscale video frames so the long side is at most N px."
    ),
    scale: float | None = typer.Option(
        None, "--scale", min=0.01, max=1.0, help="Downscale video frames by this factor (recorded per video)."
    ),
    no_clip_limits: bool = typer.Option(
        False,
        "--no-clip-limits",
        help="Align video clips of any length. Without it a set is aligned only "
        "when its clips overlap for at least 25 s, and at most 50 s of it "
        "(the dataset's clip lengths); shorter sets are stored, not "
        "aligned.",
    ),
    wait: float = wait_option(),
    serial: bool = serial_option(),
    fmt: str = format_option(),
    verbose: bool = verbose_option(),
) -> None:
    """Ingest every capture file under INPUT into STORE (Zarr v3 arrays + Delta Lake manifests). A rerun does
    only what is new or changed."""
    _quiet_orchestration(verbose)
    if serial:
        from piv3etl.allocator import keep_freed_memory

        # This process does the workers' job: their allocator settings, before any of its threads allocates (a
        # thread that did keeps an arena of its own). ~7 % less CPU on raws (docs/operations.md).
        keep_freed_memory()
    store_name, input_name = store_then_input(store, input_root, legacy_store, "ingest")
    source, target = locate(input_name, storage_option), locate(store_name, storage_option)
    if source.is_local and not source.path.is_dir():
        _fail(f"input root {source} is not a directory", 2)
    from piv3etl.config import IngestConfig
    from piv3etl.records import new_run_id

    try:
        overrides = json.loads(config_file.read_text()) if config_file else {}
        if linear16:
            overrides.setdefault("raw", {})["linear16"] = True
        if retry_failed:
            overrides["retry_failed"] = True
        if max_side is not None:
            overrides.setdefault("video", {})["max_side"] = max_side
        if scale is not None:
            overrides.setdefault("video", {})["scale"] = scale
        if no_clip_limits:
            overrides.setdefault("align", {}).update(min_clip_s=None, max_clip_s=None)
        for spec in offsets:
            scene, camera, seconds = _parse_offset(spec)
            overrides.setdefault("align", {}).setdefault("offsets", {}).setdefault(scene, {})[camera] = seconds
        config = IngestConfig.from_dict(overrides)
    except (ValueError, AttributeError, Piv3Error) as exc:
        _fail(f"bad configuration: {exc}", 2)
    run_id = new_run_id()
    from piv3etl.store.manifest import check_manifest_layout
    from piv3etl.store.preflight import check_writable

    # A failure here or in the run is one line through the command's own `_reported` (common.command).
    check_writable(target)  # reachable, a store or empty, readable manifests, free: before a cluster starts
    check_manifest_layout(target)
    refuse_if_in_use(target, wait)
    with watch_run(target, run_id, "ingesting"):
        if serial:
            from piv3etl.ingest.run import ingest_in_process

            summary = ingest_in_process(source, target, config, run_id=run_id, wait_for_lock_s=wait)
        else:
            from piv3etl.orchestration import ingest_on_dask

            summary = ingest_on_dask(
                source,
                target,
                config=config,
                workers=workers,
                dask_address=dask_address,
                run_id=run_id,
                wait_for_lock_s=wait,
                on_dashboard=print_dashboard,
            )
    print_counts(f"run {summary['run_id']} — {summary['status']}", summary["counts"], fmt)
    from piv3etl.store.query import connect

    con = connect(target, only=["alignment", "failures"])  # one Delta-extension load, only the views read here
    _print_alignment_warnings(con, run_id)
    if summary["status"] == "completed_with_failures":
        rows = con.execute(
            "SELECT path, stage, error_type, message FROM failures WHERE run_id = ? ORDER BY path", [run_id]
        ).fetchall()
        for path, stage, etype, message in rows:
            console.print(f"[yellow]failed[/] {escape(path)} \\[{stage}] {etype}: {escape(message)}")
        earlier = (
            summary["counts"]["failed_inputs_inspect"]
            + summary["counts"]["skipped_failed_before"]
            - sum(1 for r in rows if r[1] == "inspect")
        )
        if earlier > 0:
            console.print(
                f"{earlier} input(s) failed in earlier runs and still do (not retried without "
                f"--retry-failed); list them with: piv3etl sql {target} 'SELECT * FROM failures'"
            )
        raise typer.Exit(EXIT_FAILED_INPUTS)


def _parse_offset(spec: str) -> tuple[str, str, float]:
    try:
        where, seconds = spec.split("=", 1)
        scene, camera = where.rsplit(":", 1)
        return scene, camera, float(seconds)
    except ValueError:
        raise ValueError(f"--offset {spec!r}: write SET:CAMERA=SECONDS, e.g. set01:p20=0.233") from None


def _print_alignment_warnings(con: duckdb.DuckDBPyConnection, run_id: str) -> None:
    rows = con.execute(
        "SELECT scene, camera, status, message FROM alignment WHERE run_id = ? AND status <> 'ok' "
        "ORDER BY scene, camera",
        [run_id],
    ).fetchall()
    for scene, camera, status, message in rows:
        console.print(f"[yellow]not aligned[/] {escape(scene)}/{camera} ({status}): {escape(message or '')}")
    if rows:
        hint = (
            "; clips shorter than the dataset's 25 s are aligned with --no-clip-limits"
            if any(status == "too_short" for _, _, status, _ in rows)
            else ""
        )
        console.print(
            "these videos keep their frames but get no aligned_index; fix with --offset SET:CAMERA=S "
            f"or the align section of --config{hint}"
        )


@commands.command(
    examples=(
        "piv3etl serve demo/store demo/capture --cron '0 2 * * *'",
        "piv3etl serve s3://bucket/store s3://bucket/capture --dask-address tcp://10.0.0.5:8786",
    ),
)
def serve(
    store: str = store_argument("Output store of the scheduled runs (path or s3:// URL)."),
    input_root: str | None = typer.Argument(
        None, metavar="INPUT", show_default=False, help="Capture folder or s3:// URL each run ingests."
    ),
    legacy_store: str | None = legacy_store_option(),
    cron: str = typer.Option("0 2 * * *", "--cron", help="Schedule (cron syntax, server time zone)."),
    workers: int = typer.Option(2, "--workers", min=1, max=256, help="Local Dask worker processes per run."),
    dask_address: str | None = typer.Option(
        None, "--dask-address", help="Runs join this Dask scheduler instead of starting workers."
    ),
    name: str = typer.Option("nightly", "--name", help="Deployment name (the statistics one gets '-stats')."),
    stats_cron: str = typer.Option("0 4 * * *", "--stats-cron", help="Schedule of the statistics of the store."),
    no_stats: bool = typer.Option(False, "--no-stats", help="Serve the ingest deployment alone."),
    nvs_runs: list[Path] = typer.Option(
        [],
        "--nvs-runs",
        exists=True,
        file_okay=False,
        help="Also re-evaluate these NVS runs on the store (repeatable).",
    ),
    nvs_cron: str = typer.Option("0 6 * * 0", "--nvs-cron", help="Schedule of the NVS evaluation."),
) -> None:
    """Register scheduled ingest and statistics deployments on the Prefect server (PREFECT_API_URL) and serve
    their runs."""
    store, input_root = store_then_input(store, input_root, legacy_store, "serve")
    if not os.environ.get("PREFECT_API_URL"):
        _fail(
            "serve needs a Prefect server: start one (`prefect server start --host 127.0.0.1`) and set "
            "PREFECT_API_URL=http://127.0.0.1:4200/api",
            2,
        )
    from piv3etl.orchestration import serve_ingest

    served = f"piv3etl-ingest-job/{name} ({cron})"
    if not no_stats:
        served += f", piv3etl-stats-job/{name}-stats ({stats_cron})"
    if nvs_runs:
        served += f", piv3etl-nvs-eval/{name}-nvs-eval ({nvs_cron})"
    console.print(f"serving {served}; Ctrl-C stops it")
    serve_ingest(
        locate(input_root, exists=True).url,
        locate(store).url,
        cron=cron,
        workers=workers,
        dask_address=dask_address,
        name=name,
        stats_cron=None if no_stats else stats_cron,
        nvs_runs=[str(p) for p in nvs_runs],
        nvs_cron=nvs_cron,
    )


@commands.command(examples=("piv3etl calib SN1234.conf", "piv3etl calib SN1234.conf --width 2208"))
def calib(
    path: Path = typer.Argument(..., exists=True, dir_okay=False, help="SN<serial>.conf or calib.txt."),
    width: int | None = typer.Option(None, "--width", help="Only the resolution of images this wide per eye."),
) -> None:
    """Print a ZED calibration as JSON: per resolution fx fy cx cy k1 k2 p1 p2 k3 (left, right), baseline_mm,
    translation and stereo rotation, and the rectified focal length and baseline."""
    from piv3etl.decode.zed_calib import read_calibration, resolution_for
    from piv3etl.derive.stereo import rectification

    try:
        calibs = read_calibration(path)
        if width is not None:
            name = resolution_for(width)
            if name not in calibs:
                _fail(f"{path}: no calibration for {name} ({width} px per eye); it has {', '.join(calibs)}")
            calibs = {name: calibs[name]}
    except Piv3Error as exc:
        _fail(str(exc))
    doc = {}
    for name, c in calibs.items():
        rect = rectification(c)
        doc[name] = {
            **c.to_dict(),
            "translation_mm": c.T.tolist(),
            "rectified": {
                "focal_px": rect.focal_px,
                "baseline_mm": rect.baseline_mm,
                "cx": float(rect.P1[0, 2]),
                "cy": float(rect.P1[1, 2]),
            },
        }
    print_document(doc)
