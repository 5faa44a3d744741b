"""Ingest with the store on S3 (moto's server on loopback) against the same ingest on local disk, in one run:

    python bench/object_store.py [--repeat 2] [--scenes 2] [--video-sets 1]

A full-resolution sample capture (6720×4480 Canon and 5120×3840 P20 raws, a 1080p Canon and a 4K P20 clip, a ZED
recording) is ingested in a child process (``ingest_in_process``: one worker doing everything, so its time and
peak RSS are one worker's) into: a local store; an S3 store with the arrays written by s3fs (zarr's
``FsspecStore``, the default); an S3 store with the arrays written by obstore (zarr's ``ObjectStore``).
The three are interleaved ``--repeat`` times;
the capture stays on local disk in all of them, so only the store's IO differs. Printed per configuration: best
wall time, CPU seconds (the child's user + system), peak RSS, and the ratio local ÷ S3 of the wall times
(≥ 0.7 is the target; moto is a single Python process, slower than real object storage).

Then, from moto's request log of one run with the default (s3fs) arrays: PUT requests and bytes per stored
1080p frame and per 30 MP
photo (all of its arrays: mosaic, image, companion JPEG), and the request size.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from _measure import run_child  # noqa: E402  (bench/ is on the path: python bench/<script>.py)

from piv3etl.loopback import free_loopback_port  # noqa: E402

BIN = Path(sys.executable).parent
CHILD = """
import json, sys, time
from piv3etl.config import IngestConfig
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.credentials import parse_storage_options
from piv3etl.store.location import register_options
register_options(sys.argv[2], parse_storage_options(sys.argv[3:]))
cfg = IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}})
t = time.perf_counter()
summary = ingest_in_process(sys.argv[1], sys.argv[2], cfg)
print(json.dumps({"seconds": time.perf_counter() - t, "arrays": summary["counts"]["arrays_written"]}))
"""
KEY, SECRET = "AKIABENCHKEY00000001", "bench-secret"


def start_moto(home: Path) -> tuple[subprocess.Popen, str]:
    port = free_loopback_port()
    proc = subprocess.Popen(
        [str(BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
        env={**os.environ, "MOTO_ENABLE_RECORDING": "True"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=home,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(100):
        try:
            urllib.request.urlopen(f"{url}/moto-api/", timeout=1)
            return proc, url
        except OSError:
            time.sleep(0.1)
    raise RuntimeError("moto_server did not start")


def recorder(endpoint: str, action: str) -> bytes:
    method = "GET" if action == "download-recording" else "POST"
    req = urllib.request.Request(f"{endpoint}/moto-api/recorder/{action}", method=method)
    return urllib.request.urlopen(req).read()


def ingest_child(capture: Path, store: str, env: dict, options: list[str]) -> dict:
    """One ingest in a fresh process: its wall time, CPU seconds and peak RSS (from ``wait4`` of that child)."""
    run = run_child([sys.executable, "-c", CHILD, str(capture), store, *options], env={**os.environ, **env})
    return {"wall": run.wall_s, "cpu": run.cpu_s, "rss_mib": run.peak_rss_mib, **run.last_json()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--video-sets", type=int, default=1)
    parser.add_argument(
        "--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure"
    )
    args = parser.parse_args()
    if args.small:
        args.repeat, args.scenes, args.video_sets = 1, 1, 0

    import boto3

    from piv3etl.sample import make_sample

    work = Path(tempfile.mkdtemp(prefix="piv3etl-bench-s3-"))
    moto, endpoint = start_moto(work)
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ACCESS_KEY_ID": KEY,
        "AWS_SECRET_ACCESS_KEY": SECRET,
        "AWS_REGION": "us-east-1",
    }
    s3 = boto3.client(
        "s3", endpoint_url=endpoint, aws_access_key_id=KEY, aws_secret_access_key=SECRET, region_name="us-east-1"
    )
    try:
        capture = work / "capture"
        make_sample(
            capture, scenes=args.scenes, seed=0, full_res=not args.small, video_sets=args.video_sets, zed_pairs=0
        )
        size = sum(p.stat().st_size for p in capture.rglob("*") if p.is_file())
        print(
            f"capture: {sum(1 for p in capture.rglob('*') if p.is_file())} files, {size / 2**20:.0f} MiB "
            f"(full resolution, {args.scenes} photo scenes, {args.video_sets} video set)"
        )
        configs = {
            "local disk": ("local", []),
            "S3, obstore arrays": ("s3", ["array_client=obstore"]),
            "S3, s3fs arrays": ("s3", ["array_client=s3fs"]),
        }
        results: dict[str, list[dict]] = {name: [] for name in configs}
        recorded = None
        for rep in range(args.repeat):
            for name, (kind, extra) in configs.items():
                if kind == "local":
                    store = str(work / f"store-{rep}")
                else:
                    # One bucket per configuration and repetition: a shared one would make the second a rerun.
                    bucket = f"bench-{rep}-{extra[0].split('=', 1)[1]}"
                    s3.create_bucket(Bucket=bucket)
                    store = f"s3://{bucket}/store"
                record = extra == ["array_client=s3fs"] and recorded is None
                if record:
                    recorder(endpoint, "reset-recording")
                    recorder(endpoint, "start-recording")
                got = ingest_child(capture, store, env, extra)
                if record:
                    recorder(endpoint, "stop-recording")
                    recorded = (store, recorder(endpoint, "download-recording").decode())
                results[name].append(got)
                print(
                    f"  {name:20s} rep {rep}: {got['wall']:6.1f} s wall, {got['cpu']:6.1f} s CPU, "
                    f"{got['arrays']} arrays",
                    flush=True,
                )
                if kind == "local":
                    shutil.rmtree(store)
        print("\n| store | best wall s | CPU s | peak RSS MiB | local ÷ this (wall) |\n|---|---|---|---|---|")
        if any(r["arrays"] == 0 for runs in results.values() for r in runs):
            raise RuntimeError("a configuration stored no arrays: it measured a rerun, not an ingest")
        local_best = min(r["wall"] for r in results["local disk"])
        for name, runs in results.items():
            best = min(runs, key=lambda r: r["wall"])
            print(
                f"| {name} | {best['wall']:.1f} | {best['cpu']:.1f} | {max(r['rss_mib'] for r in runs):.0f} | "
                f"{local_best / best['wall']:.2f}× |"
            )
        per_unit(*recorded, env)
    finally:
        moto.terminate()
        moto.wait(10)
        shutil.rmtree(work, ignore_errors=True)


def per_unit(store: str, log: str, env: dict) -> None:
    """PUTs and bytes per stored 1080p frame and per 30 MP photo, from the request log and the arrays rows."""
    os.environ.update(env)
    from piv3etl.store.location import as_location
    from piv3etl.store.manifest import Manifests

    puts: dict[str, int] = {}
    decoder, pos, entries = json.JSONDecoder(), 0, []
    while pos < len(log):  # the recording is JSON objects one after another (not always one per line)
        if log[pos].isspace():
            pos += 1
            continue
        entry, pos = decoder.raw_decode(log, pos)
        entries.append(entry)
    print(
        f"\nrequests of one S3 ingest (s3fs arrays): {len(entries)}; by method: "
        + ", ".join(
            f"{m} {sum(e.get('method') == m for e in entries)}" for m in ("GET", "HEAD", "PUT", "POST", "DELETE")
        )
    )
    for entry in entries:
        if entry.get("method") == "PUT" and "/data.zarr/" in entry["url"]:
            group = "/".join(entry["url"].split("/data.zarr/", 1)[1].split("?")[0].split("/")[:4])
            puts[group] = puts.get(group, 0) + 1
    arrays = Manifests(as_location(store) / "manifests").read("arrays").to_pylist()
    print("\n| unit | arrays | PUT requests | stored MiB | per frame / photo | mean request |")
    print("|---|---|---|---|---|---|")
    for r in arrays:
        if r["kind"] == "frames" and r["shape"][1:3] == [1080, 1920]:
            group = r["path"].rsplit("/", 1)[0]
            n, stored = r["shape"][0], r["stored_bytes"]
            print(
                f"| 1080p video, {n} frames | frames | {puts.get(group, 0)} | {stored / 2**20:.1f} | "
                f"{puts.get(group, 0) / n:.3f} PUT, {stored / n / 2**10:.0f} KiB | "
                f"{stored / max(1, puts.get(group, 0)) / 2**20:.2f} MiB |"
            )
    photos: dict[str, list] = {}
    for r in arrays:
        if r["path"].startswith("images/canon/"):
            photos.setdefault(r["path"].rsplit("/", 1)[0], []).append(r)
    for group, rows in list(photos.items())[:1]:
        stored = sum(r["stored_bytes"] for r in rows)
        print(
            f"| 30 MP Canon raw | {', '.join(sorted(r['kind'] for r in rows))} | {puts.get(group, 0)} | "
            f"{stored / 2**20:.1f} | {puts.get(group, 0)} PUT, {stored / 2**20:.1f} MiB | "
            f"{stored / max(1, puts.get(group, 0)) / 2**20:.2f} MiB |"
        )


if __name__ == "__main__":
    main()
