"""Progress bars (issue 41): drawn on a terminal once the work has run a second, never into a file or a pipe; and
the library calls that feed them report what they do."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from piv3etl.cli import progress


def _run_bar(monkeypatch, *, terminal: bool, show_after_s: float) -> str:
    screen = io.StringIO()
    monkeypatch.setattr(progress, "console", Console(file=screen, force_terminal=terminal, width=100))
    monkeypatch.setattr(progress, "SHOW_AFTER_S", show_after_s)
    with progress.progress_bar("exporting files") as update:
        for done in range(1, 4):
            update(done, 5)
    return screen.getvalue()


def test_a_bar_is_drawn_on_a_terminal_once_the_work_runs_longer_than_the_threshold(monkeypatch):
    drawn = _run_bar(monkeypatch, terminal=True, show_after_s=0.0)
    assert "exporting files" in drawn and "3/5" in drawn


def test_no_bar_for_quick_work_or_off_a_terminal(monkeypatch):
    assert _run_bar(monkeypatch, terminal=True, show_after_s=60.0) == ""  # done within the threshold
    assert _run_bar(monkeypatch, terminal=False, show_after_s=0.0) == ""  # a file, a pipe, CI


def test_export_and_verify_report_their_progress(small_store, tmp_path):
    from piv3etl.export.piv3cams import export_piv3cams
    from piv3etl.store.verify import verify_store

    files: list[int] = []
    report = export_piv3cams(small_store, tmp_path / "out", on_files=files.append)
    assert files == list(range(1, report.files + 1)) and report.files == sum(report.written.values()) > 10
    checked: list[tuple[int, int]] = []
    verified = verify_store(small_store, checksums=False, progress=lambda done, total: checked.append((done, total)))
    arrays = verified.checked["arrays"]
    assert verified.ok and checked == [(i, arrays) for i in range(arrays)]


def test_view_reports_its_progress(small_store, tmp_path):
    pytest.importorskip("rerun", reason="the view extra (Rerun SDK) is not installed")
    from piv3etl.view.recording import ViewOptions
    from piv3etl.view.run import write_recording

    steps: list[tuple[int, int]] = []
    write_recording(
        small_store,
        tmp_path / "v.rrd",
        options=ViewOptions(every=30),
        progress=lambda done, total: steps.append((done, total)),
    )
    assert steps and steps[-1][0] == steps[-1][1] and [d for d, _ in steps] == sorted(d for d, _ in steps)
