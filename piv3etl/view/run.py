"""Write a recording file for a selection of a store, and serve it to the web viewer on loopback."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piv3etl.errors import NothingToViewError, ViewerError, ViewerNotInstalledError
from piv3etl.loopback import free_loopback_port
from piv3etl.store.manifest import require_store
from piv3etl.view.recording import ArrayReader, ViewOptions, log_photo_pairs, log_video_set
from piv3etl.view.selection import photo_pairs, video_sets

RERUN_VERSION = "0.46.1"  # the SDK the recordings are written and tested with (pyproject's view extra)
INSTALL_HINT = f"pip install 'piv3etl[view]'  (the Rerun SDK, rerun-sdk=={RERUN_VERSION})"


def require_rerun() -> Any:
    try:
        import rerun
    except ImportError as exc:
        raise ViewerNotInstalledError(f"piv3etl view needs the optional viewer: {INSTALL_HINT}") from exc
    return rerun


@dataclass
class ViewSummary:
    out: str
    sets: list[str] = field(default_factory=list)
    pairs: list[str] = field(default_factory=list)
    logged: dict[str, int] = field(default_factory=dict)  # entity path → rows logged
    problems: list[str] = field(default_factory=list)  # what was asked for and cannot be shown


def write_recording(
    store: str | os.PathLike[str] | Any,
    out: str | os.PathLike[str],
    *,
    sets: list[str] | None = None,
    scenes: list[str] | None = None,
    options: ViewOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ViewSummary:
    """Log the video sets ``sets`` and the photo scenes ``scenes`` of ``store`` into the recording file ``out``.
    Neither given: everything; one given: only that kind. The file appears complete or not at all.
    ``progress(done, total)`` after each video set and after the photo pairs."""
    rr = require_rerun()
    from piv3etl.view.layout import blueprint

    options = options or ViewOptions()
    root = require_store(store)
    everything = not sets and not scenes
    chosen_sets = video_sets(root, sets or None) if (sets or everything) else []
    chosen_pairs = photo_pairs(root, scenes or None) if (scenes or everything) else []
    summary = ViewSummary(out=str(out))
    for vs in chosen_sets:
        summary.problems += [f"set {vs.scene}: {p}" for p in vs.problems]
    shown_sets = [vs for vs in chosen_sets if vs.clips]
    if not shown_sets and not chosen_pairs:
        raise NothingToViewError(
            "nothing to show: " + ("; ".join(summary.problems) or "the store has no video set and no photo")
        )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.partial")
    # One recording id per store and selection: opening a newer file of the same view replaces the older one.
    key = f"{root}|{sorted(sets or [])}|{sorted(scenes or [])}"
    rec = rr.RecordingStream("piv3etl", recording_id=uuid.uuid5(uuid.NAMESPACE_URL, key), send_properties=False)
    try:
        rec.save(str(partial), default_blueprint=blueprint(shown_sets, chosen_pairs))
        reader = ArrayReader(root)
        steps = len(shown_sets) + bool(chosen_pairs)
        for done, vs in enumerate(shown_sets):
            summary.logged.update(log_video_set(rec, vs, reader, options))
            summary.sets.append(vs.scene)
            if progress:
                progress(done + 1, steps)
        if chosen_pairs:
            summary.logged.update(log_photo_pairs(rec, chosen_pairs, reader, options))
            summary.pairs = [p.pair_index for p in chosen_pairs]
            if progress:
                progress(steps, steps)
        rec.flush()
        rec.disconnect()
        os.replace(partial, out)
    finally:
        partial.unlink(missing_ok=True)
    return summary


def rerun_executable() -> str:
    """The viewer binary itself: the `rerun` command is a Python wrapper that runs it as a child, and a wrapper
    killed alone leaves the viewer serving (and busy) with no owner."""
    try:
        import rerun_cli

        binary = Path(str(rerun_cli.__file__)).with_name("rerun")
        if binary.is_file():
            return str(binary)
    except ImportError:
        pass
    here = Path(sys.executable).with_name("rerun")
    found = str(here) if here.exists() else shutil.which("rerun")
    if not found:
        raise ViewerNotInstalledError(f"the `rerun` command is not installed: {INSTALL_HINT}")
    return found


def _die_with_parent() -> None:
    """In the child before exec: Linux sends it SIGTERM when piv3etl dies, however piv3etl dies."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: stop() still ends it on every normal exit


@dataclass
class Served:
    process: subprocess.Popen[bytes]
    url: str

    def stop(self) -> None:
        # The whole process group: the `rerun` command may be a wrapper script that runs the viewer as its child.
        for sig, wait in ((signal.SIGTERM, 10), (signal.SIGKILL, 10)):
            try:
                os.killpg(self.process.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.process.wait(wait)
                break
            except subprocess.TimeoutExpired:
                continue


def serve(recording: str | os.PathLike[str], *, web_port: int = 0, timeout: float = 60) -> Served:
    """The web viewer and its data server on 127.0.0.1 only, showing ``recording``; returns once it answers."""
    web_port = web_port or free_loopback_port()
    grpc_port = free_loopback_port()
    cmd = [
        rerun_executable(),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(grpc_port),
        str(recording),
    ]
    log = tempfile.TemporaryFile()  # not a pipe: the viewer logs for as long as it runs, and a full pipe blocks it
    process = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=log, start_new_session=True, preexec_fn=_die_with_parent
    )
    data_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    url = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(data_url, safe='')}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            log.seek(0)
            err = log.read().decode(errors="replace")[-500:]
            raise ViewerError(f"the Rerun web viewer did not start (exit {process.returncode}): {err}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=2):
                return Served(process, url)
        except OSError:
            time.sleep(0.2)
    Served(process, url).stop()
    raise ViewerError(f"the Rerun web viewer did not answer on 127.0.0.1:{web_port} in {timeout:.0f} s")
