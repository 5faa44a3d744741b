"""Every bench script still runs: its ``--small`` smoke mode, end to end, printing its ours ÷ bare ratio. The
figures in bench/README.md come from full runs, never from these."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
BENCH = Path(__file__).resolve().parents[2] / "bench"
EXTRA = {"raw_ingest.py": ["--files", "2"]}  # its --small makes the files small, not fewer


# _measure.py, _stored_bytes.py: helpers the scripts share, not scripts
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if not p.name.startswith("_"))


@pytest.mark.parametrize("script", [p.name for p in SCRIPTS])
def test_bench_script_runs_in_smoke_mode(script, tmp_path):
    # The scripts keep their inputs under the temporary directory between runs (bench/raw_ingest.py's 8 full-size
    # DNGs take a minute to make): a smoke run gets its own, so that it never replaces a real run's inputs.
    done = subprocess.run(
        [sys.executable, str(BENCH / script), "--small", *EXTRA.get(script, [])],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp_path,
        env={**os.environ, "TMPDIR": str(tmp_path)},
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    assert "×" in done.stdout, f"{script} printed no ratio:\n{done.stdout[-2000:]}"


def test_every_bench_script_has_a_smoke_mode():
    assert len(SCRIPTS) >= 8
    assert all('"--small"' in p.read_text() for p in SCRIPTS), [
        p.name for p in SCRIPTS if '"--small"' not in p.read_text()
    ]
