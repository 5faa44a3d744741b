"""Manifest commit and query cost on Delta tables, in one run:

    python bench/manifests.py [--runs 200] [--frames 1000000] [--repeat 2] [--skip-ingest]

1. **Growth with the number of runs.** One store; each run stages what a small ingest stages (2 images, 6 arrays,
   4 inputs, one new 300-frame recording's frames rows, its alignment row; every 10th run also re-aligns an
   earlier recording, a MERGE on existing keys), then commits through ``Manifests.commit_pending`` with its runs
   row. Prints the commit time and the time of a typical ``piv3etl sql`` query (a new connection with every
   view, then a filtered aggregate over frames joined with videos… as ``piv3etl sql`` does) around runs 1, 50
   and 200 (median of 5 runs each), wall and CPU seconds, and the growth 1 → 200.
2. **A 1,000,000-row frames table.** ``count(*) … WHERE … GROUP BY scene, camera`` through ``piv3etl.store.query``
   (``delta_scan``) against the same rows as plain Parquet files read by DuckDB's ``read_parquet`` (the bare
   library), best of ``--repeat``, and the ratio.
3. **Ingest throughput, new commit path vs old.** The sample capture ingested in process by this tree and by the
   last part-file release (commit 8e440b3, unpacked with ``git archive`` into a temporary folder), interleaved,
   best of ``--repeat``; wall and CPU seconds (children included) and the ratio old ÷ new.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _measure import run_child  # noqa: E402  (bench/ is on the path: python bench/<script>.py)

from piv3etl.store.manifest import Manifests  # noqa: E402
from piv3etl.store.query import connect, tables_in  # noqa: E402
from piv3etl.store.schema import to_table  # noqa: E402
from piv3etl.store.zarr_store import ArrayStore  # noqa: E402

OLD_RELEASE = "8e440b3"
T0 = datetime(2026, 1, 1, tzinfo=UTC)
QUERY = (
    "SELECT f.scene, f.camera, count(*) AS frames, avg(f.pts_s) AS mean_pts FROM frames f "
    "JOIN videos v USING (cache_key) WHERE f.aligned_index IS NOT NULL AND f.pts_s < 5 "
    "GROUP BY ALL ORDER BY ALL"
)


def clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def since(start: tuple[float, float]) -> tuple[float, float]:
    wall, cpu = clock()
    return wall - start[0], cpu - start[1]


def frames_rows(scene: str, key: str, n: int, run: str, aligned: bool) -> list[dict]:
    return [
        {
            "scene": scene,
            "camera": "canon",
            "source_path": f"{scene}/Canon.MOV",
            "frame_index": i,
            "pts_s": i / 29.97,
            "array": f"videos/canon/{scene}/Canon-{key[:10]}/frames",
            "array_index": i,
            "aligned_index": i if aligned else None,
            "flags": [],
            "dropped_before": 0,
            "checksum": f"{i:08x}",
            "motion_x": 0.1,
            "motion_y": -0.2,
            "cache_key": key,
            "run_id": run,
        }
        for i in range(n)
    ]


def small_run(n: int, run: str) -> dict[str, list[dict]]:
    scene, key = f"s{n:04d}", f"{n:064x}"
    images = [
        {
            "scene": scene,
            "camera": cam,
            "pair_index": scene,
            "source_path": f"{scene}/{cam}.jpg",
            "source_sha256": key,
            "source_format": "jpeg",
            "array": f"images/{cam}/{scene}/x-{key[:10]}/image",
            "height": 8,
            "width": 8,
            "capture_time": None,
            "capture_time_source": "none",
            "flags": [],
            "sharpness": 1.0,
            "clipped_fraction": 0.0,
            "color_cast": 0.0,
            "mean_luma": 0.5,
            "cache_key": f"{cam}{key[2:]}",
            "run_id": run,
        }
        for cam in ("canon", "p20")
    ]
    arrays = [
        {
            "path": f"images/{c}/{scene}/x-{key[:10]}/{a}",
            "kind": "image",
            "dtype": "uint8",
            "shape": [8, 8, 3],
            "chunks": [8, 8, 3],
            "shards": None,
            "codec": "zstd",
            "sha256": key,
            "nbytes": 192,
            "stored_bytes": 100,
            "lossy": False,
            "checksum_of": "values",
            "source_sha256": key,
            "cache_key": key,
            "run_id": run,
        }
        for c in ("canon", "p20")
        for a in ("image", "mosaic", "jpeg")
    ]
    inputs = [
        {
            "path": f"{scene}/{i}.jpg",
            "sha256": f"{n:060x}{i:04x}",
            "size_bytes": 10,
            "mtime_ns": n,
            "format": "jpeg",
            "camera": "canon",
            "camera_source": "path",
            "scene": scene,
            "pair_index": scene,
            "role": "jpeg",
            "status": "ok",
            "run_id": run,
        }
        for i in range(4)
    ]
    video = {
        "scene": scene,
        "camera": "canon",
        "source_path": f"{scene}/Canon.MOV",
        "source_sha256": key,
        "codec": "h264",
        "width": 64,
        "height": 36,
        "source_width": 64,
        "source_height": 36,
        "rotation": 0.0,
        "frame_count": 300,
        "has_audio": False,
        "array": f"videos/canon/{scene}/Canon-{key[:10]}/frames",
        "decoder_warnings": [],
        "cache_key": key,
        "run_id": run,
    }
    alignment = {
        "scene": scene,
        "camera": "canon",
        "source_path": video["source_path"],
        "source_sha256": key,
        "cache_key": key,
        "reference_path": video["source_path"],
        "offset_s": 0.0,
        "offset_frames": 0.0,
        "method": "reference",
        "confidence": 1.0,
        "status": "ok",
        "flags": [],
        "grid_fps": 29.97,
        "grid_frames": 300,
        "alignment_key": key,
        "run_id": run,
        "aligned_at": T0,
    }
    return {
        "images": images,
        "arrays": arrays,
        "inputs": inputs,
        "videos": [video],
        "alignment": [alignment],
        "frames": frames_rows(scene, key, 300, run, aligned=True),
    }


def runs_row(run: str) -> dict:
    return {
        "run_id": run,
        "kind": "ingest",
        "started_at": T0,
        "finished_at": T0,
        "code_version": "bench",
        "pipeline_version": "bench",
        "params": "{}",
        "counts": "{}",
        "status": "completed",
        "duration_s": 0.0,
    }


def growth(runs: int) -> dict[str, dict[int, tuple[float, float]]]:
    root = Path(tempfile.mkdtemp(prefix="piv3etl-bench-manifests-"))
    try:
        ArrayStore.open(root)
        m = Manifests(root / "manifests")
        m.create()
        commit: dict[int, tuple[float, float]] = {}
        query: dict[int, tuple[float, float]] = {}
        for n in range(1, runs + 1):
            run = f"2026{n:08d}T000000Z-bench"
            m.stage_unit(run, "u", small_run(n, run))
            if n % 10 == 0:  # a re-alignment: the frames of an earlier recording get new rows (MERGE)
                old = n // 2
                m.stage_unit(run, "align", {"frames": frames_rows(f"s{old:04d}", f"{old:064x}", 300, run, True)})
            start = clock()
            m.commit_pending(run, run_row=runs_row(run))
            commit[n] = since(start)
            start = clock()
            connect(root, only=tables_in(QUERY)).execute(QUERY).fetchall()
            query[n] = since(start)
        return {"commit": commit, "query": query}
    finally:
        shutil.rmtree(root, ignore_errors=True)


def window(series: dict[int, tuple[float, float]], at: int, runs: int) -> tuple[float, float]:
    lo = max(1, min(at - 2, runs - 4))
    picks = [series[n] for n in range(lo, lo + 5) if n in series]
    return statistics.median(p[0] for p in picks), statistics.median(p[1] for p in picks)


def big_frames(n_rows: int, repeat: int) -> dict[str, tuple[float, float]]:
    root = Path(tempfile.mkdtemp(prefix="piv3etl-bench-frames-"))
    try:
        ArrayStore.open(root)
        m = Manifests(root / "manifests")
        m.create()
        parquet_dir = root / "plain"
        parquet_dir.mkdir()
        per_run, rng = min(50_000, n_rows), np.random.default_rng(0)
        for part in range(n_rows // per_run):
            scenes = rng.integers(0, 82, per_run)
            cams = np.array(["canon", "p20", "zed"])[rng.integers(0, 3, per_run)]
            table = pa.table(
                {
                    "scene": pa.array([f"set{s:02d}" for s in scenes]),
                    "camera": pa.array(cams),
                    "source_path": pa.array([f"set{s:02d}/{c}.mov" for s, c in zip(scenes, cams)]),
                    "frame_index": pa.array(np.arange(part * per_run, (part + 1) * per_run)),
                    "pts_s": pa.array(rng.uniform(0, 50, per_run)),
                    "array": pa.array(["a"] * per_run),
                    "array_index": pa.array(np.arange(per_run)),
                    "aligned_index": pa.array(np.where(rng.uniform(size=per_run) < 0.9, np.arange(per_run), -1)),
                }
            )
            table = table.set_column(
                7,
                "aligned_index",
                pa.array([None if v < 0 else int(v) for v in table.column("aligned_index").to_pylist()], pa.int64()),
            )
            rows = table.to_pylist()
            for r in rows:
                r.update(
                    flags=[],
                    dropped_before=0,
                    checksum="0",
                    motion_x=None,
                    motion_y=None,
                    cache_key=f"k{r['scene']}{r['camera']}",
                    run_id=f"r{part}",
                )
            typed = to_table("frames", rows)
            m.tables.commit("frames", typed, f"r{part}")
            pq.write_table(typed, parquet_dir / f"part-{part:03d}.parquet")
        query = (
            "SELECT scene, camera, count(*) AS n FROM {src} WHERE aligned_index IS NOT NULL "
            "AND pts_s BETWEEN 10 AND 40 GROUP BY scene, camera"
        )
        ours, ours_query, bare = [], [], []
        for _ in range(repeat):
            start = clock()
            sql = query.format(src="frames")
            con = connect(root, only=tables_in(sql))  # what `piv3etl sql` does
            connected = since(start)
            got = sorted(con.execute(sql).fetchall())
            ours.append(since(start))
            ours_query.append((ours[-1][0] - connected[0], ours[-1][1] - connected[1]))
            start = clock()
            con2 = duckdb.connect()
            want = sorted(con2.execute(query.format(src=f"read_parquet('{parquet_dir}/*.parquet')")).fetchall())
            bare.append(since(start))
            assert got == want, "the two paths disagree"
        files = len(m.tables.open("frames").file_uris())
        return {"ours": min(ours), "ours_query": min(ours_query), "bare": min(bare), "files": files}
    finally:
        shutil.rmtree(root, ignore_errors=True)


INGEST = """
import sys, json
from piv3etl.config import IngestConfig
cfg = IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}})
try:
    from piv3etl.ingest.run import ingest_in_process as run
except ImportError:  # the part-file release
    from piv3etl.pipeline import run_serial as run
print(json.dumps(run(sys.argv[1], sys.argv[2], cfg)["counts"]))
"""


def ingest_once(tree: Path, capture: Path, store: Path) -> tuple[float, float]:
    shutil.rmtree(store, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    run = run_child([sys.executable, "-c", INGEST, str(capture), str(store)], env=env, cwd=tree)
    return run.wall_s, run.cpu_s


def ingest_compare(repeat: int) -> dict[str, tuple[float, float]] | None:
    from piv3etl.sample import make_sample

    work = Path(tempfile.mkdtemp(prefix="piv3etl-bench-ingest-"))
    try:
        old = work / "release"
        old.mkdir()
        archive = subprocess.run(["git", "-C", str(REPO), "archive", OLD_RELEASE], capture_output=True)
        if archive.returncode != 0:
            print(f"(ingest comparison skipped: commit {OLD_RELEASE} is not in this clone's history)")
            return None
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
        make_sample(work / "capture", scenes=6, seed=0)
        times: dict[str, list[tuple[float, float]]] = {"new": [], "old": []}
        for _ in range(repeat):  # interleaved, so both see the same machine load
            times["new"].append(ingest_once(REPO, work / "capture", work / "store-new"))
            times["old"].append(ingest_once(old, work / "capture", work / "store-old"))
        return {k: min(v) for k, v in times.items()}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--skip-ingest", action="store_true")
    parser.add_argument(
        "--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure"
    )
    args = parser.parse_args()
    if args.small:  # the ingest comparison unpacks and runs an old release: not a smoke test
        args.runs, args.frames, args.repeat, args.skip_ingest = 3, 5_000, 1, True

    g = growth(args.runs)
    points = [p for p in (1, 50, 200) if p <= args.runs]
    print(f"\n1. {args.runs} runs on one store (median of 5 runs around each point; wall / CPU seconds)")
    print("| after run | commit wall | commit CPU | sql wall | sql CPU |\n|---|---|---|---|---|")
    for p in points:
        c, q = window(g["commit"], p, args.runs), window(g["query"], p, args.runs)
        print(f"| {p} | {c[0]:.3f} | {c[1]:.3f} | {q[0]:.3f} | {q[1]:.3f} |")
    first, last = points[0], points[-1]
    for what in ("commit", "query"):
        a, b = window(g[what], first, args.runs), window(g[what], last, args.runs)
        print(f"growth of {what} {first} → {last}: wall {b[0] / a[0]:.2f}×, CPU {b[1] / a[1]:.2f}× (goal ≤ 1.5×)")

    f = big_frames(args.frames, args.repeat)
    print(
        f"\n2. frames table of {args.frames:,} rows ({f['files']} data files), filtered aggregate, best of "
        f"{args.repeat}"
    )
    print("| path | wall s | CPU s |\n|---|---|---|")
    print(f"| piv3etl sql: connect (load extension, bind view) + query | {f['ours'][0]:.3f} | {f['ours'][1]:.3f} |")
    print(f"| of which the query over delta_scan | {f['ours_query'][0]:.3f} | {f['ours_query'][1]:.3f} |")
    print(f"| bare DuckDB read_parquet, same rows | {f['bare'][0]:.3f} | {f['bare'][1]:.3f} |")
    q, b = f["ours_query"], f["bare"]
    print(
        f"query ratio ours ÷ bare: wall {q[0] / b[0]:.2f}×, CPU {q[1] / b[1]:.2f}×; with connect: wall "
        f"{f['ours'][0] / b[0]:.2f}× (goal: ours ≤ 0.5 s with connect)"
    )

    if not args.skip_ingest:
        r = ingest_compare(args.repeat)
        if r:
            print(f"\n3. sample ingest (6 scenes, in process), best of {args.repeat}, interleaved")
            print("| path | wall s | CPU s |\n|---|---|---|")
            print(f"| new (Delta commit) | {r['new'][0]:.2f} | {r['new'][1]:.2f} |")
            print(f"| old ({OLD_RELEASE}, part files) | {r['old'][0]:.2f} | {r['old'][1]:.2f} |")
            print(
                f"throughput new ÷ old: wall {r['old'][0] / r['new'][0]:.2f}×, CPU {r['old'][1] / r['new'][1]:.2f}× "
                "(goal ≥ 0.95×)"
            )


if __name__ == "__main__":
    main()
