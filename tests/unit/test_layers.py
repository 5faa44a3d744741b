"""The import contracts in pyproject.toml (``[tool.importlinter]``) hold: the library imports no orchestrator,
layers only point down, and the stage packages (ingest, stats, register, nvs, export, sample) never import
each other."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_import_contracts_are_kept():
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert lint, "import-linter is a dev dependency (pip install -e '.[dev]')"
    done = subprocess.run([lint, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "2 kept, 0 broken" in done.stdout


def test_no_library_module_is_past_600_lines():
    long = {str(p.relative_to(REPO)): n for p in (REPO / "piv3etl").rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 600}
    assert not long, long
