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
    contracts = (REPO / "pyproject.toml").read_text().count("[[tool.importlinter.contracts]]")
    assert contracts >= 4 and f"{contracts} kept, 0 broken" in done.stdout


def test_no_library_module_is_past_600_lines():
    long = {
        str(p.relative_to(REPO)): n
        for p in (REPO / "piv3etl").rglob("*.py")
        if (n := len(p.read_text().splitlines())) > 600
    }
    assert not long, long


def test_every_exception_class_lives_in_errors_and_derives_from_piv3error():
    """One hierarchy: ``except piv3etl.errors.X`` catches everything the library raises as X."""
    import importlib
    import inspect
    import pkgutil

    import piv3etl
    from piv3etl import errors

    elsewhere = []
    for module_info in pkgutil.walk_packages(piv3etl.__path__, "piv3etl."):
        module = importlib.import_module(module_info.name)
        for name, obj in vars(module).items():
            if (
                inspect.isclass(obj)
                and issubclass(obj, BaseException)
                and obj.__module__ == module.__name__
                and module.__name__ != errors.__name__
            ):
                elsewhere.append(f"{module.__name__}.{name}")
    assert not elsewhere, f"exception classes outside piv3etl/errors.py: {elsewhere}"
    ours = [
        obj
        for obj in vars(errors).values()
        if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == errors.__name__
    ]
    assert len(ours) >= 20
    assert all(issubclass(cls, errors.Piv3Error) for cls in ours), [
        c for c in ours if not issubclass(c, errors.Piv3Error)
    ]
