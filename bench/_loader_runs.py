"""The second half of bench/loader.py: ``piv3etl.data.Frames`` through DataLoaders, on a local store and on S3."""

from __future__ import annotations

import gc
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr
from loader import CORPUS, decode, write_layout

from piv3etl.config import IngestConfig, StoreConfig

CROP, BATCH = 256, 16
REGION = "us-east-1"
CACHE = 8 << 20  # per worker: the shard indexes and a few frames' tiles, not the store


def build(work: Path, small: bool) -> Path:
    """A local store: the sample's one video set ingested, the Canon track rewritten as real 1080p frames."""
    from piv3etl.data.selection import StoreSelection
    from piv3etl.ingest.run import ingest_in_process
    from piv3etl.sample import make_sample

    make_sample(work / "capture", scenes=1, seed=3, video_sets=1, zed_pairs=0)
    store = work / "store"
    ingest_in_process(
        work / "capture", store, IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}})
    )
    sel = StoreSelection(store)
    path = sel.video_set("set01").tracks["canon"].array
    old = sel.store.open_array(path)
    clip = CORPUS / "pixel7_videoOnly_cleaned.mp4"
    real = decode(clip, 18) if clip.is_file() else []
    if small or not real:  # the smoke run (or no corpus): the sample's own frames, upscaled 2×
        import cv2

        real = [cv2.resize(f, (f.shape[1] * 2, f.shape[0] * 2)) for f in np.asarray(old[: min(8, old.shape[0])])]
    frames = [real[i % len(real)] for i in range(old.shape[0])]
    attrs = dict(old.attrs)
    shutil.rmtree(store / "data.zarr" / path)
    array, _ = write_layout(store / "data.zarr" / path, frames, StoreConfig(fsync=False))
    array.update_attributes(attrs)
    return store


def upload(store: Path, bucket: str, s3) -> str:
    """The local store copied object for object into ``bucket`` (the same bytes and Delta logs)."""
    s3.create_bucket(Bucket=bucket)
    for p in store.rglob("*"):
        if p.is_file():
            s3.upload_file(str(p), bucket, f"store/{p.relative_to(store).as_posix()}")
    return f"s3://{bucket}/store"


def _cpu_of(pids: list[int]) -> float:
    """User + system seconds of live processes (/proc/<pid>/stat): the DataLoader's workers are children of its
    fork server, not of this process, so ``RUSAGE_CHILDREN`` would not count them."""
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])
    return total / ticks


def throughput(store: str, workers: int, batches: int, crop: int | None, server: int | None) -> dict[str, float]:
    """Items per second through ``loader`` with ``workers`` processes in the steady state: after enough batches
    that the workers' prefetch queues hold nothing made before the clock started; the workers' CPU (read from
    /proc while they live) and this process's over the timed batches. Indices run over many epochs (``Frames``
    seeds a crop by epoch and item), so no two timed crops are the same window."""
    from piv3etl.data import Frames, loader

    dataset = Frames(store, cameras=["canon"], crop=crop, cache_bytes=CACHE)
    batch = BATCH if crop else 4
    prefetch = 2
    warm = workers * prefetch + 2
    rng = np.random.default_rng(workers)
    order = (
        rng.integers(0, len(dataset) * 1000, size=(warm + batches) * batch).tolist()
        if crop
        else [i % len(dataset) for i in range((warm + batches) * batch)]
    )
    batches_of = loader(
        dataset, batch_size=batch, workers=workers, shuffle=False, sampler=order, prefetch_factor=prefetch
    )
    it = iter(batches_of)
    for _ in range(warm):
        next(it)
    pids = [w.pid for w in it._workers]
    servers = [server] if server else []  # moto's server process: its CPU is what S3 costs on this machine
    cpu0, own0, srv0, t0 = _cpu_of(pids), time.process_time(), _cpu_of(servers), time.perf_counter()
    n = sum(len(next(it)["image"]) for _ in range(batches))
    wall = time.perf_counter() - t0
    cpu = _cpu_of(pids) - cpu0 + time.process_time() - own0
    server_cpu = _cpu_of(servers) - srv0
    del it, batches_of
    gc.collect()
    return {"items_per_s": n / wall, "cpu_s": cpu, "server_cpu_s": server_cpu, "items": n, "wall_s": wall}


def loaders(batches: int, *, small: bool, s3: bool) -> list[dict]:
    """Every configuration once, interleaved local / S3 so a slow minute of this machine hits both."""
    work = Path(tempfile.mkdtemp(prefix="bench-loader-runs-"))
    moto = None
    runs: list[dict] = []
    try:
        store = build(work, small)
        stores = {"local": str(store)}
        if s3:
            import boto3
            from object_store import KEY, SECRET, start_moto

            moto, endpoint = start_moto(work)
            os.environ.update(
                AWS_ENDPOINT_URL=endpoint, AWS_ACCESS_KEY_ID=KEY, AWS_SECRET_ACCESS_KEY=SECRET, AWS_REGION=REGION
            )
            client = boto3.client(
                "s3",
                endpoint_url=endpoint,
                aws_access_key_id=KEY,
                aws_secret_access_key=SECRET,
                region_name="us-east-1",
            )
            stores["S3 (moto), s3fs"] = upload(store, "bench-loader", client)  # the default array client
            from piv3etl.store.location import register_options

            obstore_url = upload(store, "bench-loader-obstore", client)
            register_options(obstore_url, {"array_client": "obstore"})  # --storage-option array_client=obstore
            stores["S3 (moto), obstore"] = obstore_url
        zarr.config.set({"threading.max_workers": None})
        print(
            f"\nLoaders: Frames over the Canon track (real 1080p frames, default layout), per-worker cache "
            f"{CACHE >> 20} MiB; steady state (after the prefetch queues filled); CPU of the workers and this process"
        )
        print("| store | workers | read | items/s | CPU s per 100 items | moto CPU s per 100 | ÷ 1 worker | ÷ local |")
        print("|---|---:|---|---:|---:|---:|---:|---:|")
        for crop, label in ((CROP, f"random {CROP}² crops, batch {BATCH}"), (None, "whole frames in order, batch 4")):
            for workers in (1, 2):
                figures = {}
                for name, url in stores.items():
                    server = moto.pid if moto is not None and name != "local" else None
                    n = batches if crop else max(2, batches // 2)
                    figures[name] = throughput(url, workers, n, crop, server)
                for name, f in figures.items():
                    one = next(
                        (r for r in runs if r["store"] == name and r["read"] == label and r["workers"] == 1), None
                    )
                    row = {"store": name, "workers": workers, "read": label, **f}
                    row["vs_1_worker"] = f["items_per_s"] / one["items_per_s"] if one else 1.0
                    row["vs_local"] = f["items_per_s"] / figures["local"]["items_per_s"]
                    runs.append(row)
                    print(
                        f"| {name} | {workers} | {label} | {f['items_per_s']:.1f} | "
                        f"{100 * f['cpu_s'] / max(1, f['items']):.2f} | "
                        f"{100 * f['server_cpu_s'] / max(1, f['items']):.2f} | {row['vs_1_worker']:.2f} | "
                        f"{row['vs_local']:.2f} |"
                    )
    finally:
        if moto is not None:
            moto.terminate()
            moto.wait(10)
        shutil.rmtree(work, ignore_errors=True)
    return runs
