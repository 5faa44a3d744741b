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


def test_coverage_guided_fuzzing_finds_no_crash(small_capture, tmp_path):
    name = "multi"  # every parser in one process, one start-up
    done = subprocess.run(
        [
            sys.executable,
            str(HARNESS),
            name,
            "--seconds",
            str(SECONDS),
            "--capture",
            str(small_capture),
            "--crashes",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=SECONDS * 10 + 120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    log = done.stdout + done.stderr
    runs = re.search(r"stat::number_of_executed_units:\s+(\d+)", log)
    coverage = re.findall(r"cov: (\d+)", log)
    print(
        f"{name}: {runs.group(1) if runs else '?'} executions, coverage {coverage[-1] if coverage else '?'} "
        f"edges in {SECONDS} s"
    )
    assert done.returncode == 0, f"crash found, input kept in {tmp_path}:\n{log[-3000:]}"
    assert runs and int(runs.group(1)) > 0, log[-2000:]
