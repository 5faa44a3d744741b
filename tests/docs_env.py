"""The environment the documentation's code blocks run in (Sybil; the root ``conftest.py`` collects README.md and
docs/*.md): a working directory holding ``demo/capture`` — a small clean capture, as a user's own would be — and
``demo/store``, that capture ingested once per test session. Shell blocks run in ``bash -euo pipefail`` with the
virtual environment's ``piv3etl`` first on PATH (and, for a block naming ``READERS_PYTHON``, that variable set to
the readers' venv python, or the block skipped with the reason it is missing); Python blocks run in the same
directory, one namespace per document. A block that must not run here is preceded by ``<!-- skip: next "why" -->``.

Why Sybil: it is maintained, parses Markdown fences itself, reports every block as its own test with its file and
line, and has the skip directive; a shell evaluator is the one thing we add.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from sybil import Sybil
from sybil.parsers.markdown import CodeBlockParser, PythonCodeBlockParser, SkipParser

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CLEAN_INGEST = {"align": {"min_clip_s": None, "max_clip_s": None}}  # what --no-clip-limits sets


@pytest.fixture(scope="session")
def docs_workdir(tmp_path_factory) -> Path:
    from piv3etl.config import IngestConfig
    from piv3etl.ingest.run import ingest_in_process
    from piv3etl.sample import make_sample

    work = tmp_path_factory.mktemp("docs")
    capture = work / "demo" / "capture"
    truth = make_sample(capture, scenes=1, seed=3, video_sets=1, zed_pairs=1)
    for failure in truth["failures"]:  # the sample's deliberately broken files: a user's capture has none
        (capture / failure["path"]).unlink(missing_ok=True)
    ingest_in_process(capture, work / "demo" / "store", IngestConfig.from_dict(CLEAN_INGEST))
    return work


@pytest.fixture(scope="session")
def docs_env(docs_workdir):
    """Enter the working directory for a document's blocks (and leave it after)."""
    before = Path.cwd()
    os.chdir(docs_workdir)
    yield docs_workdir
    os.chdir(before)


def run_shell(example) -> None:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "COLUMNS": "200"}
    if "READERS_PYTHON" in example.parsed:
        # A block that runs nerfstudio's or lerobot's own reader, as a user does in the environment they train in
        # (``python`` there): here the readers' venv (make readers), with the torchvision stand-in lerobot needs.
        from tests.export.readers import HERE, readers_python

        env["READERS_PYTHON"] = str(readers_python())
        env["PYTHONPATH"] = str(HERE / "shim")
    done = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", example.parsed],
        cwd=example.namespace["docs_env"],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    if done.returncode != 0:
        raise AssertionError(
            f"{example.path}:{example.line}: exit {done.returncode}\n{example.parsed}\n"
            f"--- stdout\n{done.stdout[-3000:]}\n--- stderr\n{done.stderr[-3000:]}"
        )


def collector():
    return Sybil(
        parsers=[PythonCodeBlockParser(), CodeBlockParser("bash", evaluator=run_shell), SkipParser()],
        patterns=["README.md", "docs/*.md"],
        path=str(REPO),
        fixtures=["docs_env"],
        name="docs",
    ).pytest()
