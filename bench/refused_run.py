"""A run refused because another run holds the store, in one run:

    python bench/refused_run.py [--repeat 5] [--small]

1. Ingests a small sample capture once (in this process), then holds the store's lease from this process, as a
   running ingest would.
2. **Ours**: ``piv3etl ingest STORE CAPTURE``, ``piv3etl stats STORE`` and ``piv3etl register STORE`` as fresh
   processes: wall and CPU seconds (the process and its children, from ``wait4``) until they exit 4. Before issue
   41 the ingest started a Dask cluster and Prefect first and exited after 32 s and 15.6 s of CPU.
3. **Bare**: ``piv3etl --version``, a fresh process that imports the command line and exits: the floor every
   command pays.

Prints each command, best of ``--repeat``, and the ratio ours ÷ bare. The goal (issue 41): refused in ≤ 2 s.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _measure import run_child  # noqa: E402  (bench/ is on the path: python bench/<script>.py)

from piv3etl.ingest.run import ingest_in_process  # noqa: E402
from piv3etl.sample import make_sample  # noqa: E402
from piv3etl.store.lock import StoreLease  # noqa: E402

PIV3ETL = str(Path(sys.executable).with_name("piv3etl"))
EXIT_LOCKED = 4


def best(command: list[str], repeat: int, ok: tuple[int, ...]) -> tuple[float, float]:
    runs = [run_child(command, ok=ok) for _ in range(repeat)]
    fastest = min(runs, key=lambda r: r.wall_s)
    return fastest.wall_s, fastest.cpu_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--small", action="store_true", help="smoke mode: 1 repeat")
    args = ap.parse_args()
    repeat = 1 if args.small else args.repeat
    with tempfile.TemporaryDirectory(prefix="piv3etl-bench-refused-") as work:
        capture, store = Path(work) / "capture", Path(work) / "store"
        make_sample(capture, scenes=1, seed=3, video_sets=0, zed_pairs=0)
        ingest_in_process(capture, store)
        bare_wall, bare_cpu = best([PIV3ETL, "--version"], repeat, ok=(0,))
        print(f"bare  piv3etl --version: {bare_wall:.2f} s wall, {bare_cpu:.2f} s CPU")
        commands = {
            "ingest": [PIV3ETL, "ingest", str(store), str(capture)],
            "stats": [PIV3ETL, "stats", str(store), "--no-detect"],
            "register": [PIV3ETL, "register", str(store)],
        }
        with StoreLease(store, "bench-holder"):
            for name, command in commands.items():
                wall, cpu = best(command, repeat, ok=(EXIT_LOCKED,))
                print(
                    f"ours  piv3etl {name} (refused, exit 4): {wall:.2f} s wall, {cpu:.2f} s CPU; "
                    f"ours ÷ bare {wall / bare_wall:.2f}× wall, {cpu / bare_cpu:.2f}× CPU"
                )


if __name__ == "__main__":
    main()
