"""An unchanged rerun of a large capture, in one run:

    python bench/noop_rerun.py [--inputs 1000] [--repeat 3] [--small]

1. Writes a photo capture of about ``--inputs`` files (``piv3etl sample``'s scenes, a Canon and a P20 DNG and JPEG
   each, no video) and ingests it once in this process (timed, for scale).
2. **Ours**: the user's command, ``piv3etl ingest STORE CAPTURE``, as a fresh process, ``--repeat`` times, with
   nothing changed: wall and CPU seconds (the process and its children, from ``wait4``), the run's status and its
   counts, and how many files under the store were created or changed (array files apart: none may be).
3. **Bare**: the least any planner must do, as a fresh process: walk the capture and ``stat`` every file, and read
   the store's ``inputs`` table (its files as the Delta log lists them, read with pyarrow).

Prints both and the ratio ours ÷ bare (best of ``--repeat``). The goal (issue 18): ≤ 5 s wall for 1,000 inputs,
0 array files written.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _measure import run_child  # noqa: E402  (bench/ is on the path: python bench/<script>.py)

from piv3etl.config import IngestConfig  # noqa: E402
from piv3etl.ingest.run import ingest_in_process  # noqa: E402
from piv3etl.sample import make_sample  # noqa: E402

PIV3ETL = Path(sys.executable).with_name("piv3etl")
INPUTS_PER_SCENE = 4  # a Canon and a P20 photo, each a DNG and a JPEG

BARE = """
import os, sys
import pyarrow.parquet as pq
from deltalake import DeltaTable
capture, store = sys.argv[1], sys.argv[2]
stats = [os.stat(os.path.join(d, f)) for d, _, files in os.walk(capture) for f in files]
files = DeltaTable(os.path.join(store, "manifests", "inputs")).file_uris()
rows = pq.read_table(files, columns=["path", "size_bytes", "mtime_ns", "sha256"])
print(len(stats), rows.num_rows, flush=True)
"""


def run_timed(command: list[str]) -> tuple[float, float, str]:
    """(wall s, CPU s of the process and all its children, stdout) of one fresh process."""
    run = run_child(command, ok=(0, 3))  # 3: the sample's deliberately broken files are failures rows
    return run.wall_s, run.cpu_s, run.stdout


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inputs", type=int, default=1000, help="about this many input files")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--small", action="store_true", help="smoke mode: 40 inputs, 1 repeat")
    args = ap.parse_args()
    if args.small:
        args.inputs, args.repeat = 40, 1
    work = Path(tempfile.mkdtemp(prefix="piv3etl-bench-rerun-"))
    try:
        capture, store = work / "capture", work / "store"
        start = time.perf_counter()
        make_sample(capture, scenes=max(1, args.inputs // INPUTS_PER_SCENE), seed=7, video_sets=0, zed_pairs=0)
        files = sum(1 for p in capture.rglob("*") if p.is_file() and p.name != "ground_truth.json")
        print(f"capture: {files} input files written in {time.perf_counter() - start:.1f} s")
        start, cpu = time.perf_counter(), time.process_time()
        first = ingest_in_process(capture, store, IngestConfig())
        print(
            f"first ingest (in process): {time.perf_counter() - start:.1f} s wall, "
            f"{time.process_time() - cpu:.1f} s CPU, {first['status']}"
        )

        ours, bare = [], []
        for _ in range(args.repeat):  # interleaved: the machine's load moves both alike
            before = snapshot(store)
            wall, cpu, out = run_timed([str(PIV3ETL), "ingest", str(store), str(capture)])
            after = snapshot(store)
            changed = sorted(k for k, v in after.items() if before.get(k) != v)
            arrays = [k for k in changed if k.startswith("arrays/")]
            ours.append((wall, cpu, len(changed), len(arrays)))
            bare.append(run_timed([sys.executable, "-c", BARE, str(capture), str(store)])[:2])
        runs = json.loads(
            subprocess.run(
                [str(PIV3ETL), "sql", str(store), "SELECT status, counts FROM runs ORDER BY started_at", "--format",
                 "json"],
                capture_output=True, text=True, check=True,
            ).stdout
        )  # fmt: skip
        last = runs[-1]
        print(f"last rerun: status {last['status']}, counts {last['counts']}")
        print(f"runs recorded: {len(runs)} (1 first ingest + {args.repeat} reruns)")
        print(f"{'':30} {'wall s':>8} {'CPU s':>8}  files changed (arrays)")
        for k, ((w, c, n, a), (bw, bc)) in enumerate(zip(ours, bare), 1):
            print(f"{'ours: piv3etl ingest, rerun ' + str(k):30} {w:8.2f} {c:8.2f}  {n} ({a})")
            print(f"{'bare: stat + read inputs':30} {bw:8.2f} {bc:8.2f}")
        best, best_bare = min(ours), min(bare)
        print(
            f"best of {args.repeat}, {files} inputs: ours {best[0]:.2f} s wall / {best[1]:.2f} s CPU; "
            f"bare {best_bare[0]:.2f} s / {best_bare[1]:.2f} s; ours ÷ bare {best[0] / best_bare[0]:.2f}× wall, "
            f"{best[1] / best_bare[1]:.2f}× CPU; array files written: {max(o[3] for o in ours)} "
            f"(goal: ≤ 5 s wall for 1,000 inputs, 0 array files)"
        )
        return 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
