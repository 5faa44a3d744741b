"""Crash safety: SIGKILL an ingest at random points; the store must verify clean and a rerun must converge to
exactly what an uninterrupted run writes (rows and array checksums), with no duplicate rows and no array group
left unreferenced — on a local disk and on S3 (moto's server), where nothing can be renamed."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from piv3etl.ingest.run import ingest_in_process
from piv3etl.sample import make_sample
from piv3etl.store.location import as_location
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from piv3etl.store.zarr_store import ArrayStore

pytestmark = pytest.mark.slow
# Kills land mostly in photo work on a photo-only capture and in frame streaming, depth and odometry on a
# video set; the video trials are fewer because each one re-ingests a whole ZED recording. These counts keep
# make test within its budget; make soak runs four times as many kill points.
TRIALS = int(os.environ.get("PIV3ETL_CRASH_TRIALS", "10"))
VIDEO_TRIALS = int(os.environ.get("PIV3ETL_CRASH_VIDEO_TRIALS", "3"))
S3_TRIALS = int(os.environ.get("PIV3ETL_CRASH_S3_TRIALS", "5"))
CHILD = """
import sys
from piv3etl.ingest.run import ingest_in_process
print("start", flush=True)
ingest_in_process(sys.argv[1], sys.argv[2])
print("done", flush=True)
"""


def fingerprint(store):
    m = Manifests(as_location(store) / "manifests")
    return {
        "images": sorted(
            (r["source_path"], r["cache_key"], r["array"], tuple(r["flags"]), r["capture_time"])
            for r in m.read("images").to_pylist()
        ),
        "arrays": sorted((r["path"], r["sha256"], tuple(r["shape"])) for r in m.read("arrays").to_pylist()),
        "failures": sorted((r["path"], r["stage"], r["error_type"]) for r in m.read("failures").to_pylist()),
        "inputs": sorted((r["path"], r["sha256"], r["status"]) for r in m.read("inputs").to_pylist()),
    }


def start_child(capture, store):
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(capture), str(store)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout.readline().strip() == "start"
    return proc


@pytest.mark.parametrize(
    ("backend", "video_sets", "trials"),
    [("local", 0, TRIALS), ("local", 1, VIDEO_TRIALS), ("s3", 0, S3_TRIALS)],
    ids=["photos", "video", "s3-photos"],
)
def test_sigkill_at_random_points_then_verify_and_rerun(request, tmp_path, backend, video_sets, trials):
    capture = tmp_path / "capture"
    make_sample(capture, scenes=3, seed=1, video_sets=video_sets)
    if backend == "s3":
        s3 = request.getfixturevalue("s3")
        bucket = s3.bucket("crash")
        capture = s3.upload(capture, bucket, "capture")
        tmp_path = as_location(f"s3://{bucket}")  # every store of the test in the bucket
    reference = tmp_path / "reference"
    proc = start_child(capture, reference)
    t0 = time.monotonic()
    assert proc.stdout.readline().strip() == "done"
    # Kill points are fractions of the shortest run seen so far, not of the reference alone: under the suite's
    # parallel workers a trial can run faster than the reference, and a kill drawn past its end tests nothing.
    shortest_s = time.monotonic() - t0
    proc.wait(60)
    expected = fingerprint(reference)
    assert expected["images"] and expected["failures"]

    rng = np.random.default_rng(2026 + video_sets)
    killed_mid_run = 0
    # A run that still outran its kill converged without being interrupted; it is checked like any other but
    # does not count, and another trial takes its place, up to twice as many runs in all.
    for trial in range(2 * trials):
        if killed_mid_run == trials:
            break
        store = tmp_path / f"trial{trial}"
        proc = start_child(capture, store)
        kill_at_s = float(rng.uniform(0.0, shortest_s))
        time.sleep(kill_at_s)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            killed_mid_run += 1
        else:
            shortest_s = kill_at_s  # the run ended before this point
        proc.wait(60)
        if (as_location(store) / "data.zarr" / "zarr.json").exists():
            report = verify_store(store)
            assert report.ok, (trial, report.problems)
        ingest_in_process(capture, store)
        report = verify_store(store)
        assert report.ok, (trial, report.problems)
        assert fingerprint(store) == expected, f"trial {trial} diverged from the uninterrupted run"
        referenced = {
            r["path"].rsplit("/", 1)[0]
            for r in Manifests(as_location(store) / "manifests").read("arrays", ["path"]).to_pylist()
        }
        assert {g.path for g in ArrayStore(store).groups()} == referenced, "an array group was left behind"
    assert killed_mid_run == trials, f"only {killed_mid_run} of {trials} kills landed in {2 * trials} runs"
