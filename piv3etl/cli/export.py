"""``piv3etl export``: write a store in another layout (the PIV3CAMS folders)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape

from piv3etl.cli.common import (
    CommandGroup,
    _fail,
    choice_option,
    console,
    format_option,
    locate_store,
    out,
    storage_options_param,
    store_argument,
)
from piv3etl.cli.output import print_rows
from piv3etl.cli.progress import progress_bar
from piv3etl.errors import Piv3Error

# The command's choices without importing the exporter (and numpy, zarr) for --help; a test keeps them equal.
IMAGE_SOURCES = ("srgb", "camera-jpeg")
LAYOUTS = ("piv3cams",)

commands = CommandGroup()


@commands.command(
    examples=(
        "piv3etl export demo/store demo/piv3cams --layout piv3cams",
        "piv3etl export demo/store out/ --set set01 set02 --images camera-jpeg",
    ),
)
def export(
    store: str = store_argument("Store to export (path or s3:// URL)."),
    out_dir: Path = typer.Argument(..., help="Local folder to write the layout into (created if missing)."),
    storage_option: list[str] = storage_options_param(),
    layout: str = choice_option("piv3cams", "--layout", LAYOUTS, "Target layout (piv3cams: the original dataset's)."),
    sets: list[str] = typer.Option([], "--set", help="Only this video set (repeatable)."),
    images: str = choice_option(
        "srgb",
        "--images",
        IMAGE_SOURCES,
        "IMAGE_DATA JPEGs from our sRGB development (srgb) or the camera's own JPEG (camera-jpeg).",
    ),
    jpeg_quality: int = typer.Option(95, "--jpeg-quality", min=1, max=100, help="Quality of the photo JPEGs."),
    png_compression: int = typer.Option(
        1, "--png-compression", min=0, max=9, help="zlib level of the frame PNGs (lossless at every level)."
    ),
    fmt: str = format_option(),
) -> None:
    """Write the store in the PIV3CAMS layout: aligned, trimmed video frames as PNG and the photos as JPEG."""
    from piv3etl.export.piv3cams import export_piv3cams

    root = locate_store(store, storage_option)
    try:
        with progress_bar("exporting files") as update:
            report = export_piv3cams(
                root,
                out_dir,
                sets=sets or None,
                images=images,
                jpeg_quality=jpeg_quality,
                png_compression=png_compression,
                on_files=lambda files: update(files, None),
            )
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
        out.print(f"{len(report.skipped_existing)} folder(s)/file(s) already exported, kept")
