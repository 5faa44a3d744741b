"""Progress bars on stderr for the commands that can run for minutes: shown once the work has taken a second,
never when stderr is not a terminal (a log file or CI gets no bar and no control codes)."""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
)

from piv3etl.cli.common import console

if TYPE_CHECKING:
    from piv3etl.store.location import Location

SHOW_AFTER_S = 1.0


def bar(*extra_columns: ProgressColumn) -> Progress:
    """The commands' one bar layout (``extra_columns`` after the elapsed time, e.g. a training loss), on stderr
    and switched off where stderr is not a terminal."""
    return Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        *extra_columns,
        console=console,
        disable=not console.is_terminal,
    )


@contextlib.contextmanager
def progress_bar(description: str) -> Iterator[Callable[[int, int | None], None]]:
    """``with progress_bar("exporting") as update: work(progress=update)``; ``update(done, total)`` (``total``
    ``None`` while unknown). The bar appears only once the work has run ``SHOW_AFTER_S``."""
    shown_bar = bar()
    task = shown_bar.add_task(description, total=None)
    started, shown = time.monotonic(), False

    def update(done: int, total: int | None = None) -> None:
        nonlocal shown
        shown_bar.update(task, completed=done, total=total)
        if not shown and time.monotonic() - started >= SHOW_AFTER_S:
            shown_bar.start()
            shown = True

    try:
        yield update
    finally:
        if shown:
            shown_bar.stop()


@contextlib.contextmanager
def watch_run(store: Location, run_id: str, what: str) -> Iterator[threading.Event]:
    """A bar of a run's staged units, read from the store while the run works (in this process or on a Dask
    cluster): the run records its planned units, each unit stages a folder. Set the yielded event when the run
    failed, so the bar says "stopped" rather than "committed"."""
    from piv3etl.store.manifest import PENDING
    from piv3etl.store.session import PLAN_FILE

    pending = store / "manifests" / PENDING / run_id
    stop, failed = threading.Event(), threading.Event()

    def watch() -> None:
        with bar() as progress:
            task = progress.add_task(f"{what}: planning", total=None)
            total = None
            while not stop.is_set():
                try:
                    if total is None:
                        total = json.loads((pending / PLAN_FILE).read_bytes())["units"]
                        progress.update(task, total=total, description=f"{what} ({total} units)")
                    else:
                        done = sum(1 for d in pending.list_dir()[0] if not d.startswith("."))
                        progress.update(task, completed=done)
                except (OSError, ValueError, KeyError):
                    pass  # not written yet, or the store is briefly unreachable: the run itself reports errors
                stop.wait(0.3 if store.is_local else 1.0)
            if failed.is_set():
                progress.update(task, description=f"{what}: stopped")
            else:
                done_text = "committed" if total else "nothing new"
                progress.update(task, total=total or 1, completed=total or 1, description=f"{what}: {done_text}")

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        yield failed
    except BaseException:
        failed.set()
        raise
    finally:
        stop.set()
        watcher.join()
