"""Fuzzed inputs: ≥ 200 malformed files derived from real corpus files and the sample generator, inside a hostile
capture tree (issue 20).

The ingest runs in a subprocess (a decoder crash must fail this test, not kill pytest) with a timeout (no hangs).
Structural damage (truncation, wrong extension, empty file) must be a failures row, 100 %. Bit flips and header
mutations that leave a file decodable without any decoder complaint cannot be told from real content in formats
without checksums; they must end as a complete, verified image — never as something partial or unaccounted for.
"""

import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from piv3etl import errors
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from tests.conftest import CORPUS
from tests.fuzzing import mutants

pytestmark = pytest.mark.slow
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")
CORPUS_SOURCES = [
    "dng/colorchart.dng",
    "dng/canon_eos_6d.dng",
    "dng/Blackmagic.dng",
    "raw_other/Nikon_uncompressed.nef",
    "raw_cr2/hachoir_canon.raw.cr2",
    "rgbd/open3d_rgbd/color/00000.jpg",
    "stereo/motorcycle_left.png",
]
MIN_MUTANTS = 200


def _hostile_entries(capture: Path) -> dict[str, str]:
    """Symlink loops, dangling and outside links, a link inside, a directory link, a FIFO, a name that is not
    UTF-8, a very deep folder and one without permissions, all inside ``capture``; {shown path: kind}."""
    raw = capture / "IMAGE_DATA" / "RAW" / "P20"
    made = {}

    def link(name: str, target: str, kind: str) -> None:
        os.symlink(target, raw / name)
        made[f"IMAGE_DATA/RAW/P20/{name}"] = kind

    link("loop_a", "loop_b", "loop")
    link("loop_b", "loop_a", "loop")
    link("dangling.dng", "/nonexistent/P20_000009.dng", "dangling")
    link("outside.jpg", str(CORPUS / "rgbd" / "open3d_rgbd" / "color" / "00000.jpg"), "outside")
    link("again_P20_000001.dng", "P20_000001.dng", "inside")
    link("looped_dir", "..", "dir_link")
    os.mkfifo(raw / "pipe.jpg")
    made["IMAGE_DATA/RAW/P20/pipe.jpg"] = "fifo"
    fd = os.open(os.fsencode(raw) + b"/P20_\xff\xfe000007.jpg", os.O_CREAT | os.O_WRONLY)
    os.write(fd, (capture / "IMAGE_DATA/Compressed/P20/P20_000001.jpg").read_bytes())
    os.close(fd)
    made["IMAGE_DATA/RAW/P20/P20_\\xff\\xfe000007.jpg"] = "not_utf8"
    deep = capture / "deep"
    for i in range(80):
        deep = deep / f"level{i:02d}"
    deep.mkdir(parents=True)
    shutil.copy(capture / "IMAGE_DATA/Compressed/Canon/Canon_000001.JPG", deep / "Canon_000321.JPG")
    made[(deep / "Canon_000321.JPG").relative_to(capture).as_posix()] = "deep"
    locked = capture / "locked"
    locked.mkdir()
    shutil.copy(capture / "IMAGE_DATA/Compressed/Canon/Canon_000001.JPG", locked / "Canon_000322.JPG")
    locked.chmod(0)
    made["locked/Canon_000322.JPG"] = "locked"
    return made


def _tree_entries(capture: Path) -> set[str]:
    """Every entry that is not a directory (symlinks to directories included), as discovery names them."""
    found = set()
    for here, dirs, files in os.walk(capture, followlinks=False):
        for name in files + [d for d in dirs if os.path.islink(os.path.join(here, d))]:
            rel = os.path.relpath(os.path.join(here, name), capture)
            found.add(os.fsencode(rel).decode("utf-8", "backslashreplace"))
    return found


def test_a_hostile_capture_tree_becomes_rows_never_a_crash(tmp_path, small_capture):
    """Issue 20: a real capture with ≥ 200 damaged copies of real files mixed into its camera folders, symlink
    loops, dangling and outside links, a FIFO, a non-UTF-8 name, an 80-level-deep folder and one without read
    permission. `piv3etl ingest --workers 2` exits 3 with no traceback; every entry is an `inputs` or a `failures`
    row; every undecodable file is a failures row with one of our error classes; the intact files are ingested;
    the store verifies; a second run adds nothing."""
    capture = tmp_path / "capture"
    shutil.copytree(small_capture, capture, symlinks=True)
    sources = [
        capture / "IMAGE_DATA/RAW/Canon/Canon_000001.dng",
        capture / "IMAGE_DATA/RAW/P20/P20_000001.dng",
        capture / "IMAGE_DATA/Compressed/P20/P20_000001.jpg",
        capture / "IMAGE_DATA/Compressed/Canon/Canon_000001.JPG",
        next(capture.glob("VIDEO_DATA/RAW/*/Canon_*.MOV")),
    ]
    sources += [CORPUS / rel for rel in CORPUS_SOURCES if (CORPUS / rel).exists()]
    per_kind = -(-(MIN_MUTANTS // len(sources) - 2) // 3)
    made = mutants(sources, capture / "IMAGE_DATA" / "RAW" / "Mixed", per_kind=per_kind, seed=11)
    assert len(made) >= MIN_MUTANTS
    made = {f"IMAGE_DATA/RAW/Mixed/{name}": kind for name, kind in made.items()}
    hostile = _hostile_entries(capture)
    store = tmp_path / "store"
    try:
        run = [PIV3ETL, "ingest", str(capture), "--store", str(store), "--workers", "2", "--no-clip-limits"]
        first = subprocess.run(run, capture_output=True, text=True, timeout=1200)
        said = first.stdout + first.stderr
        assert first.returncode == 3, said[-3000:]
        assert "Traceback" not in said, said[-3000:]

        m = Manifests(store / "manifests")
        inputs = {r["path"]: r for r in m.read("inputs").to_pylist()}
        failures = {r["path"]: r for r in m.read("failures").to_pylist()}
        missing = _tree_entries(capture) - set(inputs) - set(failures)
        assert not missing, f"entries neither in inputs nor in failures: {sorted(missing)[:10]}"
        ours = {r["error_type"] for r in failures.values()}
        assert all(
            isinstance(getattr(errors, t, None), type) and issubclass(getattr(errors, t), errors.Piv3Error)
            for t in ours
        ), ours
        images = m.read("images").to_pylist()
        ingested = {r["source_path"] for r in images} | {r["companion_path"] for r in images if r["companion_path"]}
        ingested |= {r["source_path"] for r in m.read("videos", columns=["source_path"]).to_pylist()}
        intact = {r["source_path"] for r in json.loads((capture / "ground_truth.json").read_text())["images"]}
        assert intact <= ingested, intact - ingested
        assert "deep/" + "/".join(f"level{i:02d}" for i in range(80)) + "/Canon_000321.JPG" in ingested

        outcome = Counter()
        for path, kind in made.items():
            state = (
                "failed"
                if path in failures
                else "ingested"
                if path in ingested
                else "ignored"
                if inputs.get(path, {}).get("status") == "ignored"
                else "unaccounted"
            )
            outcome[kind, state] += 1
            assert state != "unaccounted", path
            if kind in ("trunc", "empty"):
                assert state == "failed", (kind, path)
        print("fuzz outcomes:", dict(sorted(outcome.items())))
        for path, kind in hostile.items():
            if kind == "inside":
                assert inputs[path]["status"] == "ignored", path  # read once, under its target's name
            elif kind == "deep":
                continue
            elif kind == "locked" and os.geteuid() == 0:
                assert path in ingested, "root reads a folder without permissions"
            else:
                assert path in failures and failures[path]["error_type"] == "UnreadableEntryError", (kind, path)
                assert failures[path]["stage"] == "discover" and path in failures[path]["message"]
        report = verify_store(store)
        assert report.ok, report.problems

        before = {t: m.read(t).num_rows for t in ("failures", "images", "videos", "inputs")}
        second = subprocess.run(run, capture_output=True, text=True, timeout=1200)
        assert second.returncode == 3 and "Traceback" not in second.stdout + second.stderr
        assert {t: m.read(t).num_rows for t in before} == before, "a second run added rows"
    finally:
        (capture / "locked").chmod(0o755)
