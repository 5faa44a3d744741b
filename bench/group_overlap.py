"""A scene×camera group's photos overlapped against the same photos one after another, in one run:

    python bench/group_overlap.py [--repeat 3]

The 8 full-resolution DNGs of ``bench/raw_ingest.py``, laid out as one scene (a group of 4 photos per camera), are
ingested in process (``ingest_in_process``, no Prefect or Dask) in a fresh process each time, with the environment
of a single local worker (``flows._env.dask_worker_config(1)``: LibRaw on one thread, zarr's and OpenCV's pools
on this host's cores), the two ways alternating:

- **overlapped**: what ``ingest_group`` does, a photo's last array write running while the next photo develops;
- **one by one**: each photo finished before the next starts (``ingest_unit`` for every unit, the old path).

Prints each ingest's wall and CPU seconds (the call alone, in its process), the best of ``--repeat`` each way and
the ratio. Both write the same store (``tests/ingest/test_group_overlap.py`` compares them byte for byte).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from raw_ingest import make_inputs, scene_layout  # noqa: E402

from flows._env import dask_worker_config  # noqa: E402

CHILD = """
import json, os, sys, time
from pathlib import Path
from piv3etl.ingest import run
if sys.argv[3] == "one by one":
    from piv3etl.ingest.images import ingest_unit
    run.begin_unit = ingest_unit  # every unit done before the next one starts
before, start = os.times(), time.perf_counter()
summary = run.ingest_in_process(Path(sys.argv[1]), Path(sys.argv[2]))
wall, after = time.perf_counter() - start, os.times()
cpu = after.user + after.system - before.user - before.system
print(json.dumps({"wall": wall, "cpu": cpu, "images": summary["counts"]["images_written"]}))
"""

WAYS = ("overlapped", "one by one")


def one_ingest(way: str, capture: Path, store: Path, env: dict[str, str]) -> dict[str, float]:
    shutil.rmtree(store, ignore_errors=True)
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(capture), str(store), way],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "piv3etl-bench-raw")
    args = ap.parse_args()
    files = make_inputs(args.workdir / "inputs", 8, small=False)
    capture = scene_layout(files, args.workdir / "inputs-scene")
    worker_env = dask_worker_config(1)["distributed"]["nanny"]["pre-spawn-environ"]
    env = {**os.environ, **{k: str(v) for k, v in worker_env.items()}, "PYTHONPATH": str(REPO)}
    print(
        f"{len(files)} DNGs as one scene (a group per camera), one worker's environment: "
        + ", ".join(f"{k}={worker_env[k]}" for k in ("OMP_NUM_THREADS", "ZARR_THREADING__MAX_WORKERS"))
    )
    seen: dict[str, list[dict[str, float]]] = {way: [] for way in WAYS}
    for i in range(args.repeat):
        for way in WAYS:
            got = one_ingest(way, capture, args.workdir / "store-overlap", env)
            assert got["images"] == len(files), got
            seen[way].append(got)
            print(f"  run {i + 1}, {way:10s}: wall {got['wall']:6.2f} s, CPU {got['cpu']:6.2f} s", flush=True)
    best = {way: (min(r["wall"] for r in runs), min(r["cpu"] for r in runs)) for way, runs in seen.items()}
    (w_o, c_o), (w_1, c_1) = best["overlapped"], best["one by one"]
    print(
        f"best of {args.repeat}: overlapped {w_o:.2f} s wall / {c_o:.2f} s CPU, one by one {w_1:.2f} s / {c_1:.2f} s; "
        f"overlapped is {w_1 / w_o:.2f}× as fast ({(w_1 - w_o) / len(files):.3f} s per photo) for "
        f"{c_o / c_1:.2f}× the CPU"
    )


if __name__ == "__main__":
    main()
