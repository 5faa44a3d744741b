"""Raw-photo ingest throughput: our whole ingest (Prefect flow on Dask) vs a bare rawpy loop, same files, same run.

    python bench/raw_ingest.py [--files 8] [--small] [--codecs]

Inputs are full-resolution synthetic DNGs (half Canon 6720×4480 RGGB 14-bit, half P20 5120×3840 GRBG 10-bit).
Baselines run in subprocesses so that LibRaw's OpenMP thread count can be fixed per process:

- bare/1 thread: ``rawpy.imread(f).postprocess(same params)`` per file, OMP_NUM_THREADS=1 — the fair baseline for
  our workers, which are single-threaded Dask processes (OMP_NUM_THREADS=1, BLOSC_NTHREADS=1);
- bare/default threads: the same loop with LibRaw's OpenMP free to use every core (for information).

Ours does strictly more per file: sha256 of the input, header sniffing, the mosaic copy, development, quality
scores, sha256 of every array, Zarr writes (zstd) and the manifest rows. Ratios are throughput ratios
(bare time / our time); "flow" time is the flow body (plan → commit), "wall" adds Prefect and Dask start-up.
Peak RSS is sampled from every worker process during the run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BARE = r"""
import json, sys, time, rawpy
from piv3etl.config import RawConfig
from piv3etl.decode.raw import develop_params, postprocess_kwargs
kw = postprocess_kwargs(develop_params(RawConfig()))
files = json.loads(sys.argv[1])
t = time.perf_counter()
for f in files:
    with rawpy.imread(f) as raw:
        raw.postprocess(**kw)
print(time.perf_counter() - t)
"""


def make_inputs(root: Path, n: int, small: bool) -> list[Path]:
    from piv3etl.sample.dng import write_dng
    from piv3etl.sample.render import mosaic_rggb_like, render_scene, view

    marker = root / f".done-{n}-{small}"
    files = sorted(root.rglob("*.dng"))
    if marker.exists() and len(files) == n:
        return files
    shutil.rmtree(root, ignore_errors=True)
    rng = np.random.default_rng(7)
    div = 10 if small else 1
    master = render_scene(rng, 4480 // div, 6720 // div)
    specs = [
        ("Canon", "Canon", "Canon EOS 5D Mark IV", "RGGB", 512, 16383, (4480, 6720), 1.0),
        ("P20", "HUAWEI", "EML-L29", "GRBG", 64, 1023, (3840, 5120), 1.25),
    ]
    out = []
    for i in range(n):
        folder, make, model, cfa, black, white, (h, w), zoom = specs[i % 2]
        lin = view(master, h // div, w // div, zoom=zoom, shift=(0.01 * i, -0.005 * i))
        mosaic = mosaic_rggb_like(lin, cfa, (0.5, 1.0, 0.65), black, white, 0.75, rng)
        path = root / folder / f"{folder}_{i + 1:06d}.dng"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_dng(
            path,
            mosaic,
            make=make,
            model=model,
            cfa=cfa,
            black=black,
            white=white,
            as_shot_neutral=(0.5, 1.0, 0.65),
            datetime_original="2019:07:12 10:00:00",
        )
        out.append(path)
    marker.touch()
    return sorted(out)


def bare_loop(files: list[Path], threads: int | None) -> float:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("OMP_NUM_THREADS", None)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    res = subprocess.run(
        [sys.executable, "-c", BARE, json.dumps([str(f) for f in files])],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return float(res.stdout.strip().splitlines()[-1])


class RssSampler:
    """Max RSS per descendant process (Dask workers), excluding the Prefect server."""

    def __init__(self) -> None:
        self.peaks: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        while not self._stop.is_set():
            for child in me.children(recursive=True):
                try:
                    cmd = " ".join(child.cmdline())
                    if "uvicorn" in cmd or "python" not in cmd:
                        continue
                    self.peaks[child.pid] = max(self.peaks.get(child.pid, 0), child.memory_info().rss)
                except psutil.Error:
                    continue
            self._stop.wait(0.05)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def worker_peaks_mib(self) -> list[float]:
        return sorted((v / 2**20 for v in self.peaks.values()), reverse=True)


def ours(files_root: Path, store: Path, workers: int) -> tuple[float, float, list[float]]:
    from flows.ingest import ingest_on_dask
    from piv3etl.store.manifest import Manifests

    shutil.rmtree(store, ignore_errors=True)
    with RssSampler() as rss:
        t = time.perf_counter()
        summary = ingest_on_dask(files_root, store, workers=workers)
        wall = time.perf_counter() - t
    assert summary["counts"]["images_written"] == len(list(files_root.rglob("*.dng"))), summary
    run = Manifests(store / "manifests").read("runs").to_pylist()[-1]
    counts = json.loads(run["counts"])
    print(
        f"  {workers} worker(s): discover {counts['discover_seconds']:.2f} s, sum of group tasks "
        f"{counts['group_seconds']:.2f} s, flow body {run['duration_s']:.2f} s, wall {wall:.2f} s"
    )
    return wall, run["duration_s"], rss.worker_peaks_mib()[:workers]


def codecs_table(path: Path) -> None:
    import zarr
    from zarr.codecs import BloscCodec

    from piv3etl.config import RawConfig
    from piv3etl.decode.raw import decode_raw

    decoded = decode_raw(path, RawConfig())
    print(f"\ncodec table on {path.name} (single thread; write time of a sharded array, compression ratio)")
    for name, arr in (("image", decoded.image), ("mosaic", decoded.mosaic)):
        for cname, level, shuffle in (
            ("zstd", 1, "bitshuffle"),
            ("zstd", 1, "shuffle"),
            ("zstd", 3, "shuffle"),
            ("lz4", 5, "shuffle"),
        ):
            d = Path(tempfile.mkdtemp())
            chunks = (512, 512, *arr.shape[2:])
            shards = (-(-arr.shape[0] // 512) * 512, -(-arr.shape[1] // 512) * 512, *arr.shape[2:])
            z = zarr.create_array(
                store=d,
                shape=arr.shape,
                dtype=arr.dtype,
                chunks=chunks,
                shards=shards,
                compressors=BloscCodec(cname=cname, clevel=level, shuffle=shuffle, typesize=arr.dtype.itemsize),
                fill_value=0,
            )
            t = time.perf_counter()
            z[...] = arr
            dt = time.perf_counter() - t
            size = sum(p.stat().st_size for p in d.rglob("*") if p.is_file())
            print(f"  {name:6s} {cname}-{level} {shuffle:10s} {dt:5.2f} s  {arr.nbytes / size:4.2f}:1")
            shutil.rmtree(d)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--small", action="store_true", help="1/10 size inputs (quick smoke run, not the figure)")
    ap.add_argument("--codecs", action="store_true", help="also print the codec comparison table")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "piv3etl-bench-raw")
    args = ap.parse_args()
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")

    files_root = args.workdir / "inputs"
    t = time.perf_counter()
    files = make_inputs(files_root, args.files, args.small)
    n_files = len(files)
    print(
        f"{len(files)} DNGs ({'small' if args.small else 'full resolution'}) ready in "
        f"{time.perf_counter() - t:.0f} s under {files_root}"
    )

    from flows._server import prefect_api

    bare1 = bare_loop(files, threads=1)
    bare_mt = bare_loop(files, threads=None)
    with prefect_api():
        wall1, flow1, rss1 = ours(files_root, args.workdir / "store1", workers=1)
        wall2, flow2, rss2 = ours(files_root, args.workdir / "store2", workers=2)
    bare1_again = bare_loop(files, threads=1)  # the machine is shared: bracket our runs with the baseline
    base = (bare1 + bare1_again) / 2

    print(f"\n{'path':38s} {'seconds':>8s} {'files/s':>8s} {'vs bare/1 thread':>17s}")
    rows = [
        ("bare rawpy loop, 1 thread (mean of 2)", base),
        ("bare rawpy loop, default threads", bare_mt),
        ("ours, 1 worker (flow)", flow1),
        ("ours, 1 worker (wall)", wall1),
        ("ours, 2 workers (flow)", flow2),
        ("ours, 2 workers (wall)", wall2),
    ]
    for name, sec in rows:
        print(f"{name:38s} {sec:8.2f} {n_files / sec:8.2f} {base / sec:16.2f}×")
    print(f"\nratio 1 worker  (bare/1 thread ÷ ours, flow): {base / flow1:.2f}×   goal ≥ 0.90×")
    print(f"scaling 2 vs 1 worker (flow):                 {flow1 / flow2:.2f}×   goal ≥ 1.80×")
    print(f"ratio 2 workers vs bare default threads:       {bare_mt / flow2:.2f}×")
    print(
        f"peak RSS per worker: 1 worker {', '.join(f'{v:.0f}' for v in rss1)} MiB; "
        f"2 workers {', '.join(f'{v:.0f}' for v in rss2)} MiB   goal ≤ 1536 MiB"
    )
    if args.codecs:
        codecs_table(files[0])


if __name__ == "__main__":
    main()
