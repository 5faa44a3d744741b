"""Coverage-guided fuzzing in CI: every parser of ``tests/fuzz/parsers.py`` for 15 s in all under atheris,
seeded from the sample capture and the corpus (``make fuzz`` runs a minute each). A crash fails the test and
leaves the offending bytes in the test's folder."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

pytest.importorskip("atheris", reason="atheris is not installed (pip install atheris; Linux, CPython ≤ 3.12)")
SECONDS = int(os.environ.get("PIV3ETL_FUZZ_SECONDS", "15"))
HARNESS = Path(__file__).with_name("atheris_parsers.py")
REPO = Path(__file__).resolve().parents[2]


def _fuzz(capture: Path, crashes: Path, seconds: int, *, rss_limit_mb: int = 4096, parent_mb: int = 0):
    """Run the harness on every parser (``multi``: one process, one start-up); ``parent_mb`` starts it from a
    process that first touched that much memory, as a long-lived pytest worker has."""
    harness = [sys.executable, str(HARNESS), "multi", "--seconds", str(seconds), "--capture", str(capture)]
    harness += ["--crashes", str(crashes), "--rss-limit-mb", str(rss_limit_mb)]
    parent = (
        f"import subprocess, sys; held = bytearray(b'x') * ({parent_mb} << 20); "
        f"sys.exit(subprocess.run({harness!r}).returncode)"
    )
    done = subprocess.run(
        [sys.executable, "-c", parent],
        capture_output=True,
        text=True,
        timeout=seconds * 10 + 120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    return done.returncode, done.stdout + done.stderr


def test_coverage_guided_fuzzing_finds_no_crash(small_capture, tmp_path):
    returncode, log = _fuzz(small_capture, tmp_path, SECONDS)
    runs = re.search(r"stat::number_of_executed_units:\s+(\d+)", log)
    coverage = re.findall(r"cov: (\d+)", log)
    edges = coverage[-1] if coverage else "?"
    print(f"{runs.group(1) if runs else '?'} executions, coverage {edges} edges in {SECONDS} s")
    assert returncode == 0, f"crash found, input kept in {tmp_path}:\n{log[-3000:]}"
    assert runs and int(runs.group(1)) > 0, log[-2000:]


def test_the_memory_limit_measures_the_harness_not_the_process_that_started_it(small_capture, tmp_path):
    # Linux carries a process's peak RSS across fork + exec, and libFuzzer's limit compares the peak: a CI run
    # failed with "out-of-memory (used: 4334Mb)" on the first inputs of a 90 MB harness. Started from a parent
    # holding 700 MB, the harness must still fuzz under a 512 MB limit.
    returncode, log = _fuzz(small_capture, tmp_path, 2, rss_limit_mb=512, parent_mb=700)
    assert "out-of-memory" not in log and returncode == 0, log[-2000:]
    peaks = [int(mb) for mb in re.findall(r"rss: (\d+)Mb", log)]
    assert peaks and max(peaks) < 512, peaks
