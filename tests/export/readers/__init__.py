"""Run nerfstudio's and lerobot's own readers on our exports, in the readers' venv (``make readers``)."""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
READERS = Path(os.environ.get("PIV3ETL_READERS_VENV", HERE.parents[2] / ".venv-readers"))


def readers_python() -> Path:
    """The readers' venv python, or a skip that says why it is missing."""
    python = READERS / "bin" / "python"
    if (READERS / ".installed-stamp").is_file() and python.exists():
        return python
    failed = READERS / "FAILED"
    reason = failed.read_text().strip() if failed.is_file() else f"no readers' venv at {READERS} (run make readers)"
    pytest.skip(f"nerfstudio/lerobot readers unavailable: {reason}")


def run_reader(script: str, dataset: Path, out: Path, *args: object) -> dict[str, np.ndarray]:
    python = readers_python()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["HF_HUB_OFFLINE"] = "1"  # a file missing from the export fails at once instead of asking the Hub
    env["PYTHONPATH"] = str(HERE / "shim")  # lerobot's torchvision imports (shim/sitecustomize.py)
    env["HF_HOME"] = str(out.parent / "hf-home")  # the datasets cache of this test only
    done = subprocess.run(
        [str(python), str(HERE / script), str(dataset), str(out), *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    with np.load(out) as data:
        return {k: data[k] for k in data.files}
