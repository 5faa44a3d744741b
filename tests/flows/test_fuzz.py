"""Fuzzed inputs: ≥ 200 malformed files derived from real corpus files and the sample generator.

The ingest runs in a subprocess (a decoder crash must fail this test, not kill pytest) with a timeout (no hangs).
Structural damage (truncation, wrong extension, empty file) must be a failures row, 100 %. Bit flips and header
mutations that leave a file decodable without any decoder complaint cannot be told from real content in formats
without checksums; they must end as a complete, verified image — never as something partial or unaccounted for.
"""

import json
import subprocess
import sys
from collections import Counter

import pytest

from piv3etl.sample import make_sample
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from tests.conftest import CORPUS
from tests.fuzzing import mutants

pytestmark = pytest.mark.slow
CORPUS_SOURCES = ["dng/colorchart.dng", "dng/canon_eos_6d.dng", "dng/Blackmagic.dng", "raw_other/Nikon_uncompressed.nef",
                  "raw_cr2/hachoir_canon.raw.cr2", "rgbd/open3d_rgbd/color/00000.jpg", "stereo/motorcycle_left.png"]
MIN_MUTANTS = 200


def test_fuzzed_inputs_become_failures_never_crashes_or_partial_outputs(tmp_path):
    sample = tmp_path / "sample"
    make_sample(sample, scenes=1, seed=3)
    sources = [sample / "IMAGE_DATA/RAW/Canon/Canon_000001.dng", sample / "IMAGE_DATA/RAW/P20/P20_000001.dng",
               sample / "IMAGE_DATA/Compressed/P20/P20_000001.jpg", sample / "IMAGE_DATA/Compressed/Canon/Canon_000001.JPG"]
    sources += [CORPUS / rel for rel in CORPUS_SOURCES if (CORPUS / rel).exists()]
    per_kind = -(-(MIN_MUTANTS // len(sources) - 2) // 3)
    made = mutants(sources, tmp_path / "in", per_kind=per_kind, seed=11)
    assert len(made) >= MIN_MUTANTS

    store = tmp_path / "store"
    code = "import sys, json; from piv3etl.ingest.run import ingest_in_process; print(json.dumps(ingest_in_process(*sys.argv[1:])['counts']))"
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "in"), str(store)], capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert counts["inputs"] == len(made)

    m = Manifests(store / "manifests")
    images = m.read("images").to_pylist()
    ingested = {r["source_path"] for r in images} | {r["companion_path"] for r in images if r["companion_path"]}
    failures = {r["path"]: r for r in m.read("failures").to_pylist()}
    outcome = Counter()
    for path, kind in made.items():
        state = "failed" if path in failures else "ingested" if path in ingested else "unaccounted"
        outcome[kind, state] += 1
        assert state != "unaccounted", path
        if kind in ("trunc", "ext", "empty"):
            assert state == "failed", (kind, path)
        if state == "failed":
            assert path in failures[path]["message"] or path.split("/")[-1] in failures[path]["message"]
    print("fuzz outcomes:", dict(sorted(outcome.items())))
    report = verify_store(store)
    assert report.ok, report.problems
    assert not [w for w in report.warnings if "array group" in w], "a failed unit left an array group behind"
