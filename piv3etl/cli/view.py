"""``piv3etl view``: a store's video sets and photo pairs as a Rerun recording, or served to the web viewer."""

from __future__ import annotations

from pathlib import Path

import typer

from piv3etl.cli.common import CommandGroup, _fail, console, locate_store, out, storage_options_param, store_argument
from piv3etl.cli.progress import progress_bar
from piv3etl.errors import NothingToViewError, Piv3Error, ViewSelectionError

EXAMPLES = (
    "piv3etl view demo/store --set set01 --out set01.rrd",
    "piv3etl view demo/store --scene 000002 --scene 000004 --serve",
)


commands = CommandGroup()


@commands.command(examples=EXAMPLES)
def view(
    store: str = store_argument("Store written by `piv3etl ingest` (path or s3:// URL)."),
    sets: list[str] = typer.Option(
        [],
        "--set",
        metavar="SET",
        help="Video set to show, e.g. set01; repeatable. Default: every set (and, "
        "unless --scene is given, every photo scene).",
    ),
    scenes: list[str] = typer.Option(
        [],
        "--scene",
        metavar="SCENE",
        help="Photo scene to show, e.g. 000002; repeatable. Default: every scene (unless --set is given).",
    ),
    out_path: Path = typer.Option(
        Path("piv3etl-view.rrd"), "--out", dir_okay=False, help="Recording file to write; open it with `rerun FILE`."
    ),
    serve: bool = typer.Option(
        False, "--serve", help="Also serve the web viewer on 127.0.0.1 and print its URL (Ctrl-C stops it)."
    ),
    web_port: int = typer.Option(0, "--port", min=0, max=65535, help="Web viewer port with --serve (0: a free one)."),
    every: int = typer.Option(1, "--every", min=1, help="Show every Nth point of the aligned grid."),
    max_side: int = typer.Option(960, "--max-side", min=16, help="Longest image side sent to the viewer (pixels)."),
    jpeg_quality: int = typer.Option(
        85, "--jpeg-quality", min=1, max=100, help="JPEG quality of the images (depth is never compressed lossily)."
    ),
    storage_option: list[str] = storage_options_param(),
) -> None:
    """Write a Rerun recording of STORE: each video set's cameras in sync on the aligned grid (and on each
    camera's own clock), the ZED's depth as a 3-D point cloud on its camera path, confidence, the motion cues the
    alignment used and its result; photo pairs with their quality flags and registration overlays. Exit 1 when
    part of what was asked for cannot be shown (the rest is written) or the `view` extra is missing."""
    from piv3etl.view.recording import ViewOptions

    root = locate_store(store, storage_option)
    try:
        from piv3etl.view.run import serve as serve_recording
        from piv3etl.view.run import write_recording

        with progress_bar("logging") as update:
            summary = write_recording(
                root,
                out_path,
                sets=sets,
                scenes=scenes,
                options=ViewOptions(every=every, max_side=max_side, jpeg_quality=jpeg_quality),
                progress=update,
            )
    except ViewSelectionError as exc:  # a name the store does not hold is a usage error
        _fail(str(exc), 1 if isinstance(exc, NothingToViewError) else 2)
    except Piv3Error as exc:  # the view extra missing, a store error
        _fail(str(exc))
    shown = []
    if summary.sets:
        shown.append(f"video sets {', '.join(summary.sets)}")
    if summary.pairs:
        shown.append(f"{len(summary.pairs)} photo pairs")
    out.print(f"wrote {summary.out} ({'; '.join(shown)}); open it with: rerun {summary.out}", soft_wrap=True)
    for problem in summary.problems:
        console.print(f"[yellow]not shown:[/] {problem}")
    if serve:
        try:
            served = serve_recording(out_path, web_port=web_port)
        except Piv3Error as exc:
            _fail(str(exc))
        out.print(f"web viewer: {served.url}  (Ctrl-C stops it)", soft_wrap=True)
        try:
            served.process.wait()
        except KeyboardInterrupt:
            pass
        finally:
            served.stop()
    if summary.problems:
        raise typer.Exit(1)
