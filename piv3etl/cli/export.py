"""``piv3etl export``: write a store in another layout (the PIV3CAMS folders, nerfstudio datasets, LeRobot v3)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape

from piv3etl.cli.common import (
    CommandGroup,
    _fail,
    _quiet_orchestration,
    _reported,
    _verbose,
    choice_option,
    console,
    dask_address_option,
    format_option,
    locate,
    locate_store,
    out,
    print_dashboard,
    storage_options_param,
    store_argument,
)
from piv3etl.cli.output import print_rows
from piv3etl.cli.progress import progress_bar
from piv3etl.errors import ExportSelectionError, ExportTargetError, Piv3Error
from piv3etl.store.location import is_url

# The command's choices without importing the exporter (and numpy, zarr) for --help; a test keeps them equal.
IMAGE_SOURCES = ("srgb", "camera-jpeg")
LAYOUTS = ("piv3cams", "nerfstudio", "lerobot")
VIDEO_CODECS = ("h264", "av1")

commands = CommandGroup()


@commands.command(
    examples=(
        "piv3etl export demo/store demo/piv3cams --layout piv3cams",
        "piv3etl export demo/store out/ --set set01 set02 --images camera-jpeg",
        "piv3etl export demo/store demo/nerfstudio --layout nerfstudio --val-every 8",
        "piv3etl export demo/store demo/nerfstudio --layout nerfstudio --scene 000001 --masks",
        "piv3etl export demo/store demo/lerobot --layout lerobot --max-side 640",
    ),
)
def export(
    store: str = store_argument("Store to export (path or s3:// URL)."),
    out_arg: str = typer.Argument(
        ...,
        metavar="OUT",
        help="Folder to write the layout into (created if missing), or an s3:// URL (written through --cache-dir).",
    ),
    storage_option: list[str] = storage_options_param(),
    layout: str = choice_option(
        "piv3cams",
        "--layout",
        LAYOUTS,
        "Target layout: piv3cams (the original dataset's folders), nerfstudio (transforms.json per ZED "
        "recording), lerobot (a LeRobot v3.0 dataset, one episode per video set).",
    ),
    sets: list[str] = typer.Option([], "--set", help="Only this video set (repeatable)."),
    scenes: list[str] = typer.Option(
        [], "--scene", help="nerfstudio: only this photo scene's ZED pair (repeatable; with --set: both)."
    ),
    images: str = choice_option(
        "srgb",
        "--images",
        IMAGE_SOURCES,
        "piv3cams: IMAGE_DATA JPEGs from our sRGB development (srgb) or the camera's own JPEG (camera-jpeg).",
    ),
    jpeg_quality: int = typer.Option(95, "--jpeg-quality", min=1, max=100, help="piv3cams: quality of the JPEGs."),
    png_compression: int = typer.Option(
        1, "--png-compression", min=0, max=9, help="zlib level of the PNGs (lossless at every level)."
    ),
    every: int = typer.Option(1, "--every", min=1, help="nerfstudio: every N-th tracked frame."),
    max_side: int | None = typer.Option(
        None, "--max-side", min=2, help="nerfstudio, lerobot: scale frames (and intrinsics) to at most PX a side."
    ),
    val_every: int | None = typer.Option(
        None, "--val-every", min=2, help="nerfstudio: every N-th instant (both eyes) in val_filenames."
    ),
    masks: bool = typer.Option(False, "--masks", help="nerfstudio: masks/ from where each frame has a depth."),
    right: bool = typer.Option(True, "--right/--no-right", help="nerfstudio: the right eye as its own frames."),
    video_codec: str = choice_option("h264", "--video-codec", VIDEO_CODECS, "lerobot: the MP4s' codec."),
    crf: int | None = typer.Option(
        None, "--crf", min=0, max=63, help="lerobot: the encoder's quality (default 15 for h264, 30 for av1)."
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace what OUT_DIR holds when it is not an export of this layout."
    ),
    cache_dir: Path | None = typer.Option(
        None,
        "--cache-dir",
        file_okay=False,
        help="For an s3:// OUT: the local mirror written first (default: one per URL under ~/.cache/piv3etl).",
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        min=1,
        max=256,
        help="nerfstudio, lerobot: one set per task on N local Dask workers (default: in this process).",
    ),
    dask_address: str | None = dask_address_option(),
    fmt: str = format_option(),
) -> None:
    """Write the store in another layout: the PIV3CAMS folders (aligned, trimmed frames as PNG, photos as JPEG),
    a nerfstudio dataset per ZED recording, or one LeRobot v3.0 dataset of the video sets."""
    root = locate_store(store, storage_option)
    target = locate(out_arg, storage_option) if is_url(out_arg) else None
    if target is not None and target.is_local:  # a file:// URL is a folder
        out_dir, target = target.path, None
    elif target is not None:
        from piv3etl.export.publish import default_cache_dir

        out_dir = cache_dir or default_cache_dir(target)
    else:
        out_dir = Path(out_arg)
    if (workers or dask_address) and layout == "piv3cams":
        raise typer.BadParameter("the piv3cams layout is written in one process", param_hint="--workers")
    unit = "frames" if layout == "lerobot" else "files"
    try:
        if workers or dask_address:
            from piv3etl import orchestration
            from piv3etl.export.folders import ExportReport

            _quiet_orchestration(_verbose.get())
            layout_options = _options(layout, locals())
            report = ExportReport(
                **orchestration.export_on_dask(
                    layout,
                    root,
                    out_dir,
                    workers=workers or 2,
                    dask_address=dask_address,
                    on_dashboard=print_dashboard,
                    sets=sets or None,
                    scenes=scenes or None,
                    options=asdict(layout_options),
                    overwrite=overwrite,
                )
            )
        else:
            with progress_bar(f"exporting {unit}") as update:
                report = _run(layout, root, out_dir, sets, locals(), lambda n: update(n, None))
    except (ExportSelectionError, ExportTargetError) as exc:
        _fail(str(exc), code=2)
    except Piv3Error as exc:
        _fail(str(exc))
    for where, why in report.skipped_sets.items():
        console.print(f"[yellow]not exported[/] {escape(where)}: {escape(why)}")
    for why in report.skipped_images:
        console.print(f"[yellow]not exported[/] {escape(why)}")
    print_rows(
        ["folder", "files"],
        sorted(report.written.items()),
        fmt,
        title=f"export to {report.out}",
        right_align=("files",),
    )
    if report.skipped_existing:
        out.print(f"{len(report.skipped_existing)} folder(s)/file(s) already exported and unchanged, kept")
    if target is not None:
        from piv3etl.export.publish import publish

        with _reported("publishing the export"), progress_bar("uploading files") as update:
            published = publish(out_dir, target, layout, on_file=lambda n: update(n, None))
        out.print(
            f"published to {target.url}: {len(published.uploaded)} file(s) uploaded, {len(published.deleted)} "
            f"deleted, {published.unchanged} unchanged (mirror {out_dir})"
        )


def _options(layout: str, o: dict[str, Any]) -> Any:
    if layout == "nerfstudio":
        from piv3etl.export.nerfstudio import NerfstudioOptions

        return NerfstudioOptions(
            every=o["every"],
            max_side=o["max_side"],
            val_every=o["val_every"],
            masks=o["masks"],
            right=o["right"],
            png_compression=o["png_compression"],
        )
    from piv3etl.export.lerobot import LeRobotOptions

    crf = o["crf"] if o["crf"] is not None else (15 if o["video_codec"] == "h264" else 30)
    return LeRobotOptions(video_codec=o["video_codec"], crf=crf, max_side=o["max_side"])


def _run(layout: str, root: Any, out_dir: Path, sets: list[str], o: dict[str, Any], progress: Any) -> Any:
    if layout == "nerfstudio":
        from piv3etl.export.nerfstudio import export_nerfstudio

        return export_nerfstudio(
            root,
            out_dir,
            sets=sets or None,
            scenes=o["scenes"] or None,
            options=_options(layout, o),
            overwrite=o["overwrite"],
            on_files=progress,
        )
    if layout == "lerobot":
        from piv3etl.export.lerobot import export_lerobot

        return export_lerobot(
            root, out_dir, sets=sets or None, options=_options(layout, o), overwrite=o["overwrite"], on_files=progress
        )
    from piv3etl.export.piv3cams import export_piv3cams

    return export_piv3cams(
        root,
        out_dir,
        sets=sets or None,
        images=o["images"],
        jpeg_quality=o["jpeg_quality"],
        png_compression=o["png_compression"],
        overwrite=o["overwrite"],
        on_files=progress,
    )
