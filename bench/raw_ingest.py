"""Raw-photo ingest throughput: our whole ingest (Prefect flow on Dask) vs a bare rawpy loop, same files, same run.

    python bench/raw_ingest.py [--files 8] [--small]

Inputs are full-resolution synthetic DNGs (half Canon 6720×4480 RGGB 14-bit, half P20 5120×3840 GRBG 10-bit).
Baselines run in subprocesses so that LibRaw's OpenMP thread count can be fixed per process:

- bare/1 thread: ``rawpy.imread(f).postprocess(same params)`` per file, OMP_NUM_THREADS=1 — the fair baseline for
  our workers, which are single-threaded Dask processes (OMP_NUM_THREADS=1, BLOSC_NTHREADS=1);
- bare/1 thread under our workers' allocator settings (``MALLOC_*`` of ``flows._env.WORKER_ENV``: freed memory
  kept for the next file): the same loop, like for like; CPU ratios are printed against both;
- bare/default threads: the same loop with LibRaw's OpenMP free to use every core (for information);
- bare/two loops at once: two one-thread loops, each on every other file — what the machine itself gives two
  processes, the ceiling for two workers' scaling and CPU per file; their wall times summed, against one loop's,
  are the bare loops' own figure for the 2-worker task sum.

Ours does strictly more per file: sha256 of the input, header sniffing, development, quality scores, sha256 of
every array, Zarr writes (the store's default codecs) and the manifest rows. Ratios are throughput ratios
(bare time / our time); "flow" time is the flow body (plan → commit), "wall" adds Prefect and Dask start-up.
Peak RSS is sampled from every worker process during the run, and CPU (user + system) from every process: the
figure this shared machine cannot blur is ours CPU per file ÷ bare CPU per file. Our runs share one process and
one Prefect server: a first run on 1/10-size copies of the files takes what a process pays once (imports on first
use, first calls), and is not counted. After the full runs, the same runs on all of the small copies and on two
of them, less those files' own steps, split what is left into what every run pays once (worker start-up, the flow
run, plan, commit) and what each file's task pays (Prefect's task run, Dask's scheduling; a long run pays it for
every file), for CPU and for flow time; the bench prints ours per file without the per-run part. Then one
``piv3etl ingest --workers 1`` of the files as a user runs it, with no Prefect API configured: the whole process,
its own temporary Prefect server's start-up included; and one ``piv3etl ingest --serial``, against the bare loop
on default threads. A stage table then times each of our per-file steps alone on one thread, with the library's
own calls, and sets their sum against the bare loop camera by camera: the floor of ours before any orchestration.

    python bench/raw_ingest.py --floor RAW [RAW ...]

prints only that last table, file by file, for the raws given (the shared corpus's real DNGs, say).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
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

from _measure import run_child  # noqa: E402  (bench/ is on the path: python bench/<script>.py)

from piv3etl.allocator import SETTINGS as ALLOCATOR_SETTINGS  # noqa: E402  (after the path above)

BARE = r"""
import json, sys, time, rawpy
from piv3etl.config import RawConfig
from piv3etl.decode.raw import develop_params, postprocess_kwargs
kw = postprocess_kwargs(develop_params(RawConfig()))
files = json.loads(sys.argv[1])
t, c, each = time.perf_counter(), time.process_time(), []
for f in files:
    start = time.process_time()
    with rawpy.imread(f) as raw:
        raw.postprocess(**kw)
    each.append(time.process_time() - start)
print(json.dumps([time.perf_counter() - t, time.process_time() - c, each]))
"""

# The stages of one raw as our ingest runs them, each timed alone on one thread (process CPU, OMP_NUM_THREADS=1 as
# in our workers): the same library calls, in the same order, on the same files. Zarr writes are timed whole
# (compression + the value sha256 + the sha256 of each stored object + files + fsync) and the codec alone into
# memory (the store's shard encoder), so files and object hashes are what remains; zarr's own write path with the
# same codecs is timed beside it, for comparison only.
STAGES = r"""
import json, sys, time, tempfile
import numpy as np, rawpy
from _stored_bytes import encode_as_stored, encode_through_zarr
from piv3etl.allocator import zero_filled_allocations
from piv3etl.config import IngestConfig
from piv3etl.decode.raw import develop_params, postprocess_kwargs, _meta
from piv3etl.decode.sniff import sniff
from piv3etl.derive.quality import score_image
from piv3etl.hashing import sha256_array, sha256_file
from piv3etl.store.zarr_store import ArrayStore
cfg = IngestConfig()
kw = postprocess_kwargs(develop_params(cfg.raw))
each = []  # per file: {stage: CPU s}
ZARR_PATH = "compression through zarr's own write path"
def timed(stage, fn, *a, **k):
    c = time.process_time()
    out = fn(*a, **k)
    each[-1][stage] = each[-1].get(stage, 0.0) + time.process_time() - c
    return out
scratch = tempfile.TemporaryDirectory(prefix="piv3etl-bench-stages-")  # ~80 MB per file: gone at the end
store = ArrayStore.open(scratch.name)
files = json.loads(sys.argv[1])
for i, f in enumerate(files):
    each.append({})
    timed("input sha256", sha256_file, f)
    timed("header sniff", sniff, f)
    with zero_filled_allocations():  # as piv3etl.decode.raw.RawReader opens a raw
        raw = timed("LibRaw open + unpack", rawpy.imread, f)
        meta = timed("LibRaw open + unpack", _meta, raw)
        mosaic = timed("mosaic (a view of LibRaw's buffer)", lambda: raw.raw_image_visible)
    image = timed("develop (postprocess)", raw.postprocess, **kw)
    timed("quality scores", score_image, image, cfg.quality, mosaic=mosaic, white_level=meta.white_level)
    timed("array sha256 (values)", lambda: (sha256_array(image), sha256_array(mosaic)))
    both = lambda encode: (encode(image, cfg.store), encode(mosaic, cfg.store))
    timed("compression alone (in memory)", both, encode_as_stored)
    timed(ZARR_PATH, both, encode_through_zarr)
    def write():
        staged = store.stage(f"images/bench/{i}/x-0123456789", {}, cfg.store)
        staged.write("mosaic", mosaic, kind="mosaic", dims=("y", "x"))
        staged.write("image", image, kind="image", dims=("y", "x", "c"))
        staged.commit()
    timed("zarr writes (all of it)", write)
    raw.close()
scratch.cleanup()
print(json.dumps(each))
"""


def make_inputs(root: Path, n: int, small: bool) -> list[Path]:
    from piv3etl.sample.dng import write_dng
    from piv3etl.sample.render import mosaic_rggb_like, render_scene, view

    marker = root.with_name(f".{root.name}-done-{n}-{small}")  # beside the inputs: not an input itself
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


def _environment_without_workers_settings() -> dict[str, str]:
    """This process's environment less the variables of ``WORKER_ENV``, whoever set them (the shell; before
    ``flows.executor.local_cluster`` restored them, Dask's nannies): a baseline, or a user's command, starts with
    glibc's allocator and the libraries' own threads."""
    from flows._env import WORKER_ENV

    return {k: v for k, v in os.environ.items() if k not in WORKER_ENV}


def _subprocess(code: str, files: list[Path], threads: int | None, *more_args: str, allocator: bool = False) -> str:
    env = _environment_without_workers_settings() | {"PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "bench")])}
    if allocator:
        env |= ALLOCATOR_SETTINGS  # what our workers start with (flows._env.WORKER_ENV)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
        env["BLOSC_NTHREADS"] = str(threads)
        env["ZARR_THREADING__MAX_WORKERS"] = str(threads)
    run = run_child([sys.executable, "-c", code, json.dumps([str(f) for f in files]), *more_args], env=env)
    return run.stdout.strip().splitlines()[-1]


def bare_loop(files: list[Path], threads: int | None, allocator: bool = False) -> tuple[float, float, list[float]]:
    """(wall s, CPU s of the process, CPU s of each file) of the bare rawpy loop; with ``allocator``, under our
    workers' glibc allocator settings instead of glibc's defaults."""
    wall, cpu, each = json.loads(_subprocess(BARE, files, threads, allocator=allocator))
    return wall, cpu, each


def bare_pair(files: list[Path]) -> tuple[float, float, float]:
    """(wall s, the two loops' wall s summed, CPU s of both) of two one-thread bare loops at once, each on every
    other file: what this machine itself gives two processes, the ceiling for our two workers' scaling, for their
    CPU per file and for the sum of their task times (the summed walls against one loop's)."""
    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # each loop times itself, after its imports
        halves = list(pool.map(lambda part: bare_loop(part, threads=1), (files[0::2], files[1::2])))
    return max(wall for wall, _, _ in halves), sum(wall for wall, _, _ in halves), sum(cpu for _, cpu, _ in halves)


def _our_steps(timed: dict[str, float]) -> tuple[dict[str, float], float]:
    """The steps of ours from what STAGES timed (the files' part of the writes derived from the whole writes), and
    apart from them the compression through zarr's own write path."""
    per = dict(timed)
    zarr_all = per.pop("zarr writes (all of it)")
    through_zarr = per.pop("compression through zarr's own write path")
    per["files + stored-object sha256 (writes - compression - value sha256)"] = max(
        0.0, zarr_all - per["compression alone (in memory)"] - per["array sha256 (values)"]
    )
    return per, through_zarr


def stages_per_file(files: list[Path]) -> tuple[dict[str, float], float, list[float]]:
    """CPU s per file of each of our per-file steps, each alone on one thread under our workers' allocator
    settings; for comparison, the compression of the same arrays through zarr's own write path; and the sum of
    the steps for each file."""
    each = json.loads(_subprocess(STAGES, files, threads=1, allocator=True))
    mean = {stage: sum(f[stage] for f in each) / len(each) for stage in each[0]}
    per, through_zarr = _our_steps(mean)
    return per, through_zarr, [sum(_our_steps(f)[0].values()) for f in each]


def _mean_of_two(one: list[float], two: list[float]) -> list[float]:
    return [(x + y) / 2 for x, y in zip(one, two, strict=True)]


def floor_by_camera(
    files: list[Path], steps: list[float], bare: list[float], alloc: list[float], by_name: bool = False
) -> None:
    """Our steps alone against the bare loop, file by file, grouped by camera (the inputs' folder; or by file):
    the floor of ours before any orchestration, for each kind of raw."""
    groups: dict[str, list[int]] = {}
    for i, f in enumerate(files):
        groups.setdefault(f.name if by_name else f.parent.name, []).append(i)
    width = max(10, *(len(g) for g in groups))
    print("\nour steps alone against the bare loop (CPU s per file, one thread; ratio to the bare loop with glibc's")
    print("defaults / with our workers' allocator settings):")
    print(f"{'raw':{width}s} {'files':>5s} {'bare':>7s} {'bare, our alloc.':>16s} {'our steps':>9s} {'ratio':>13s}")
    for camera, idx in groups.items():
        b, a, o = (sum(v[i] for i in idx) / len(idx) for v in (bare, alloc, steps))
        print(f"{camera:{width}s} {len(idx):5d} {b:7.3f} {a:16.3f} {o:9.3f} {o / b:5.2f}× / {o / a:4.2f}×")


def floor_only(raws: list[Path]) -> None:
    """``--floor``: the table of ``floor_by_camera`` on the raws given (the shared corpus's, say), without a flow:
    the bare loop both ways before and after our steps."""
    first = [bare_loop(raws, threads=1, allocator=a)[2] for a in (False, True)]
    steps = stages_per_file(raws)[2]
    again = [bare_loop(raws, threads=1, allocator=a)[2] for a in (False, True)]
    bare, alloc = (_mean_of_two(one, two) for one, two in zip(first, again, strict=True))
    floor_by_camera(raws, steps, bare, alloc, by_name=True)


def stage_table(
    per: dict[str, float], through_zarr: float, ours_cpu_per_file: float, bare_cpu_per_file: float, alloc_cpu: float
) -> None:
    staged = sum(per.values())
    print("\nCPU per file by stage (each alone, one thread, our workers' allocator settings, mean of the files):")
    print(f"{'stage':52s} {'CPU s':>7s} {'share of ours':>14s}")
    for name, sec in per.items():
        print(f"{name:52s} {sec:7.3f} {sec / ours_cpu_per_file:13.1%}")
    rest = ours_cpu_per_file - staged
    label = "the rest (plan, rows, commit, Prefect/Dask, processes)"
    print(f"{label:52s} {rest:7.3f} {rest / ours_cpu_per_file:13.1%}")
    print(
        f"sum of the stages {staged:.3f} s = {staged / bare_cpu_per_file:.2f}× the bare loop's CPU per file "
        f"({bare_cpu_per_file:.3f} s), {staged / alloc_cpu:.2f}× under the same allocator settings "
        f"({alloc_cpu:.3f} s); LibRaw's own part (unpack + develop) "
        f"{(per['LibRaw open + unpack'] + per['develop (postprocess)']) / alloc_cpu:.2f}× the latter"
    )
    # Timed in one process, file by file, beside the develop itself: the floor that the machine's drift between
    # the bare loop's subprocess and this one cannot blur.
    libraw = per["LibRaw open + unpack"] + per["develop (postprocess)"]
    print(
        f"our steps beyond LibRaw's own part, in the same process: {staged - libraw:.3f} s per file, the stages "
        f"summed {staged / libraw:.2f}× LibRaw's part alone"
    )
    ours_codec = per["compression alone (in memory)"]
    print(
        f"compression: ours (the store's shard encoder) {ours_codec:.3f} s per file, zarr's own write path with the "
        f"same codecs {through_zarr:.3f} s: {through_zarr / ours_codec:.2f}× ours"
    )


@dataclasses.dataclass(frozen=True)
class FixedCosts:
    """What a run costs beyond its files' own steps, split by two sets of runs on 1/10-size DNGs, with all of
    them and with a few of them: a part every run pays once (worker start-up, the flow run, plan, commit) and a
    part each file's task pays (Prefect's task run, Dask's scheduling), which a long run pays for every file.
    CPU s of every process; wall s of the flow body (its steps counted as one thread's, shared by the workers)."""

    per_run_cpu: float
    per_task_cpu: float
    per_run_flow_s: float
    per_task_flow_s: float


def fixed_costs(sets: dict[Path, tuple[list[Path], float]], workdir: Path, workers: int) -> tuple[FixedCosts, float]:
    """``sets``: {input root: (its files, CPU s of their own steps timed alone)}, all the small files first, then a
    few of them. Returns the split and the whole CPU of the run on all of them."""
    runs = []  # (files, whole CPU, CPU beyond the files' own steps, flow s beyond them) of each run
    for root, (files, steps) in sets.items():
        _, flow, _, cpu, _ = ours(root, workdir / f"store-small{workers}-{len(files)}", workers)
        runs.append((len(files), sum(cpu.values()), sum(cpu.values()) - steps, flow - steps / workers))
    (n_all, whole, cpu_all, flow_all), (few, _, cpu_few, flow_few) = runs
    per_task_cpu = (cpu_all - cpu_few) / (n_all - few)
    per_task_flow = (flow_all - flow_few) / (n_all - few)
    split = FixedCosts(cpu_few - few * per_task_cpu, per_task_cpu, flow_few - few * per_task_flow, per_task_flow)
    return split, whole


def small_sets(small_root: Path, workdir: Path) -> dict[Path, tuple[list[Path], float]]:
    """All the 1/10-size DNGs and hard links to 2 of them (1 of 2), each with its files' own steps timed once;
    nothing for a single file, which cannot be split."""
    small = sorted(small_root.rglob("*.dng"))
    few = min(2, len(small) - 1)
    if few < 1:
        return {}
    subset = workdir / f"inputs-small-{few}"
    shutil.rmtree(subset, ignore_errors=True)
    for path in small[:few]:
        (subset / path.relative_to(small_root)).parent.mkdir(parents=True, exist_ok=True)
        os.link(path, subset / path.relative_to(small_root))
    return {
        root: (files, sum(stages_per_file(files)[0].values()) * len(files))
        for root, files in ((small_root, small), (subset, small[:few]))
    }


def run_cpu(files_root: Path, store: Path, workers: int) -> float:
    return sum(ours(files_root, store, workers)[3].values())


def _role(cmd: str) -> str:
    if "uvicorn" in cmd or "prefect" in cmd:
        return "prefect server"
    if "piv3etl.cli" in cmd:
        return "the CLI's process (flow runner, scheduler)"
    if "resource_tracker" in cmd or "python" not in cmd:
        return "other"
    return "worker"


class ProcessSampler:
    """Every 50 ms: the peak RSS of each Dask worker process, and the CPU (user + system) each descendant process
    has used so far, by role (workers, the Prefect server, others); this process's own CPU from start to end (the
    flow runner and the Dask scheduler live here). Only what is used inside the block counts; a process's last
    50 ms before it exits can be missed. The sampler's own CPU (listing every process of the machine 20 times a
    second) is measured on its thread and left out of this process's figure: it is the bench's, not the flow's."""

    def __init__(self) -> None:
        self.peaks: dict[int, int] = {}
        self.cpu: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._me = psutil.Process()
        self.sampler_cpu = 0.0

    def _run(self) -> None:
        start = time.thread_time()
        while not self._stop.is_set():
            for child in self._me.children(recursive=True):
                try:
                    role = _role(" ".join(child.cmdline()))
                    if role == "other" and child.pid in self.cpu:  # an exiting process shows no command line
                        role = self.cpu[child.pid][0]
                    t = child.cpu_times()
                    used = t.user + t.system - self._base.get(child.pid, 0.0)
                    self.cpu[child.pid] = (role, max(self.cpu.get(child.pid, (role, 0.0))[1], used))
                    if role == "worker":
                        self.peaks[child.pid] = max(self.peaks.get(child.pid, 0), child.memory_info().rss)
                except psutil.Error:
                    continue
            self.sampler_cpu = time.thread_time() - start
            self._stop.wait(0.05)

    def __enter__(self) -> ProcessSampler:
        t = self._me.cpu_times()
        self._self_start = t.user + t.system
        self._base: dict[int, float] = {}  # what processes alive now (a Prefect server) had used before
        for child in self._me.children(recursive=True):
            try:
                c = child.cpu_times()
                self._base[child.pid] = c.user + c.system
            except psutil.Error:
                continue
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        t = self._me.cpu_times()
        self.self_cpu = t.user + t.system - self._self_start

    def worker_peaks_mib(self) -> list[float]:
        return sorted((v / 2**20 for v in self.peaks.values()), reverse=True)

    def cpu_by_role(self) -> dict[str, float]:
        out = {"this process (flow runner, scheduler)": self.self_cpu - self.sampler_cpu}
        for role, sec in self.cpu.values():
            out[role] = out.get(role, 0.0) + sec
        return out


def ours(files_root: Path, store: Path, workers: int) -> tuple[float, float, list[float], dict[str, float], float]:
    from flows.ingest import ingest_on_dask
    from piv3etl.store.manifest import Manifests

    shutil.rmtree(store, ignore_errors=True)
    with ProcessSampler() as rss:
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
    cpu = rss.cpu_by_role()
    print(
        "    CPU s by process: "
        + ", ".join(f"{k} {v:.1f}" for k, v in cpu.items())
        + f" (the bench's own sampler, not counted: {rss.sampler_cpu:.1f})"
    )
    return wall, run["duration_s"], rss.worker_peaks_mib()[:workers], cpu, counts["group_seconds"]


def cli_invocation(files_root: Path, store: Path, *options: str) -> tuple[float, dict[str, float]]:
    """One ``piv3etl ingest [options]`` as a user runs it with no Prefect API configured: the whole process, its
    temporary Prefect server's start-up and its cluster included (the runs above share one server started
    beforehand)."""
    shutil.rmtree(store, ignore_errors=True)
    env = {k: v for k, v in _environment_without_workers_settings().items() if k != "PREFECT_API_URL"}
    env["PYTHONPATH"] = str(REPO)
    code = "import sys; from piv3etl.cli import app; sys.argv[0] = 'piv3etl'; app()"
    cmd = [sys.executable, "-c", code, "ingest", *options, str(store), str(files_root)]
    with ProcessSampler() as sampler:
        t = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t
    cpu = sampler.cpu_by_role()
    cpu.pop("this process (flow runner, scheduler)")  # the bench's, waiting
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--small", action="store_true", help="1/10 size inputs (quick smoke run, not the figure)")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "piv3etl-bench-raw")
    ap.add_argument(
        "--floor", type=Path, nargs="+", metavar="RAW", help="only our steps alone against the bare loop, on these raws"
    )
    args = ap.parse_args()
    if args.floor:
        floor_only(args.floor)
        return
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

    bare1, bare1_cpu, bare_each = bare_loop(files, threads=1)
    _, alloc_cpu, alloc_each = bare_loop(files, threads=1, allocator=True)
    bare_mt, bare_mt_cpu, _ = bare_loop(files, threads=None)
    pair_wall, pair_walls, pair_cpu = bare_pair(files)
    small_root = args.workdir / "inputs-small"
    make_inputs(small_root, n_files, small=True)
    with prefect_api():
        # A process's first run also pays what it pays once (imports on first use, Prefect's and Dask's first
        # calls): taken here, so that the runs below compare like with like, and printed.
        print(f"\na first run in this process, on {n_files} 1/10-size DNGs (not counted below):")
        first = run_cpu(small_root, args.workdir / "store-small-first", 1)
        wall1, flow1, rss1, cpu1, tasks1 = ours(files_root, args.workdir / "store1", workers=1)
        wall2, flow2, rss2, cpu2, tasks2 = ours(files_root, args.workdir / "store2", workers=2)
        sets = {} if args.small else small_sets(small_root, args.workdir)
        if sets:
            counts = " and on ".join(str(len(files)) for files, _ in sets.values())
            print(f"\nthe same runs on {counts} of the 1/10-size DNGs, for what a run and a task cost:")
        split_and_whole = {w: fixed_costs(sets, args.workdir, w) for w in (1, 2)} if sets else {}
        fixed = {w: split for w, (split, _) in split_and_whole.items()}
        again = split_and_whole[1][1] if sets else 0.0  # the same 1-worker run on all the small files, later
    bare1_again, bare1_cpu_again, bare_each_again = bare_loop(files, threads=1)  # the machine is shared: bracket
    _, alloc_cpu_again, alloc_each_again = bare_loop(files, threads=1, allocator=True)  # our runs with them
    # Like for like: the same loop with the allocator settings our workers get (memory kept for the next file).
    alloc_cpu_file = (alloc_cpu + alloc_cpu_again) / 2 / n_files
    base = (bare1 + bare1_again) / 2
    bare_cpu_file = (bare1_cpu + bare1_cpu_again) / 2 / n_files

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
    # CPU is the noise-robust figure: another tenant slows the wall clock, not the work done.
    print(
        f"\nCPU per file (user + system of every process, s): bare/1 thread {bare_cpu_file:.3f}; the same loop under "
        f"our workers' allocator settings {alloc_cpu_file:.3f} ({alloc_cpu_file / bare_cpu_file:.2f}×)"
    )
    for label, cpu in (("1 worker", cpu1), ("2 workers", cpu2)):
        total = sum(cpu.values())
        print(
            f"  ours, {label}: {total / n_files:.3f} = {total / n_files / bare_cpu_file:.2f}× bare (goal ≤ 1.15×), "
            f"{total / n_files / alloc_cpu_file:.2f}× bare under the same allocator settings; "
            f"workers alone {cpu.get('worker', 0.0) / n_files / bare_cpu_file:.2f}×; outside the workers "
            + ", ".join(f"{k} {v / total:.1%}" for k, v in cpu.items() if k != "worker")
            + " of the run's CPU (goal ≤ 5 % each)"
        )
    print(f"\nratio 1 worker  (bare/1 thread ÷ ours, flow): {base / flow1:.2f}×   goal ≥ 0.85×")
    print(f"scaling 2 vs 1 worker (flow):                 {flow1 / flow2:.2f}×   goal ≥ 1.70×")
    # The bare loops' own figure, in the same run: how much longer each file takes with two processes at once on
    # this machine when neither does anything but LibRaw's work.
    print(
        f"sum of the group tasks' times, 2 vs 1 worker: {tasks2 / tasks1 - 1:+.0%}   goal within ±10 %; "
        f"the two bare loops' times summed against one loop's: {pair_walls / base - 1:+.0%}"
    )
    print(
        f"the machine's own ceiling, two bare one-thread loops at once on every other file: {pair_wall:.2f} s, "
        f"scaling {base / pair_wall:.2f}× the one loop, CPU per file {pair_cpu / n_files:.3f} s "
        f"({pair_cpu / n_files / bare_cpu_file - 1:+.0%} against one loop alone)"
    )
    print(f"ratio 2 workers vs bare default threads:       {bare_mt / flow2:.2f}×")
    print(
        f"peak RSS per worker: 1 worker {', '.join(f'{v:.0f}' for v in rss1)} MiB; "
        f"2 workers {', '.join(f'{v:.0f}' for v in rss2)} MiB   goal ≤ 1536 MiB"
    )
    if fixed:
        print(
            f"a fresh process's first run costs {first - again:.1f} s CPU more than the same run later "
            "(paid once per process, not counted above)"
        )
    flows = {1: flow1, 2: flow2}
    for workers, cpu in ((1, cpu1), (2, cpu2)):
        if workers in fixed:
            f = fixed[workers]
            per_file = (sum(cpu.values()) - f.per_run_cpu) / n_files
            print(
                f"{workers} worker(s): per run {f.per_run_cpu:.1f} s CPU and {f.per_run_flow_s:.1f} s of flow time; "
                f"per file's task, beyond its steps, {f.per_task_cpu:.3f} s CPU and {f.per_task_flow_s:.3f} s; "
                f"ours per file without the per-run cost {per_file:.3f} s = {per_file / bare_cpu_file:.2f}× bare, "
                f"{per_file / alloc_cpu_file:.2f}× bare under the same allocator settings"
            )
    if fixed:
        long1, long2 = (flows[w] - fixed[w].per_run_flow_s for w in (1, 2))
        print(
            f"without the per-run flow time (what a long run approaches): 1 worker {base / long1:.2f}× bare "
            f"(goal ≥ 0.85×), scaling 2 vs 1 worker {long1 / long2:.2f}× (goal ≥ 1.70×)"
        )
    if not args.small:
        cli_wall, cli_cpu = cli_invocation(files_root, args.workdir / "store-cli", "--workers", "1")
        total = sum(cli_cpu.values())
        print(
            f"one `piv3etl ingest --workers 1` of these files, the whole invocation (its own temporary Prefect "
            f"server, imports, plan, cluster): {cli_wall:.1f} s wall = {base / cli_wall:.2f}× the bare loop; CPU "
            f"{total / n_files:.3f} s per file = {total / n_files / bare_cpu_file:.2f}× bare; "
            + ", ".join(f"{k} {v:.1f} s ({v / total:.0%})" for k, v in cli_cpu.items())
        )
        # In one process, threads as LibRaw and the codecs choose: against the bare loop on default threads.
        serial_wall, serial_cpu = cli_invocation(files_root, args.workdir / "store-cli", "--serial")
        total = sum(serial_cpu.values())
        print(
            f"one `piv3etl ingest --serial` (no server, no cluster; LibRaw's OpenMP on every core): "
            f"{serial_wall:.1f} s wall = {bare_mt / serial_wall:.2f}× the bare loop on default threads; "
            f"CPU {total / n_files:.3f} s per file = {total / bare_mt_cpu:.2f}× that loop's"
        )
    per, through_zarr, steps_each = stages_per_file(files)
    stage_table(per, through_zarr, sum(cpu1.values()) / n_files, bare_cpu_file, alloc_cpu_file)
    floor_by_camera(
        files, steps_each, _mean_of_two(bare_each, bare_each_again), _mean_of_two(alloc_each, alloc_each_again)
    )


if __name__ == "__main__":
    main()
