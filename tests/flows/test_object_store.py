"""The capture and the store on S3 (moto's real HTTP server), through the command line as users run it:
the demo sequence gives the same rows and array checksums as with local paths; an unchanged rerun writes no
array object; plain DuckDB, deltalake, zarr and xarray read the bucket; faults stop with a named cause."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from piv3etl.store.location import as_location
from piv3etl.store.manifest import Manifests
from piv3etl.store.schema import TABLES
from tests.conftest import SMALL_INGEST
from tests.helpers_video import decoded_frames, psnr
from tests.s3 import TEST_KEY_ID, TEST_SECRET

pytestmark = [pytest.mark.flow, pytest.mark.slow]
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")
# Columns that differ between two runs by nature: run ids, clocks, durations, and file times (a local mtime is
# not an object's upload time).
VOLATILE = {
    "run_id",
    "started_at",
    "finished_at",
    "ingested_at",
    "created_at",
    "failed_at",
    "computed_at",
    "duration_s",
    "seconds",
    "mtime_ns",
    "registered_at",
    "aligned_at",
    "measured_at",
}


def cli(*args, env=None, check_codes=(0,)) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [PIV3ETL, *map(str, args)], capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=900
    )
    assert proc.returncode in check_codes, (args, proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    return proc


def rows_of(store, capture) -> dict[str, list]:
    """Every table's rows without the volatile columns, the capture's root (a path or URL) named ``<capture>``."""
    m = Manifests(as_location(store) / "manifests")
    out = {}
    for table in TABLES:
        if table == "runs":
            continue
        data = m.read(table)
        keep = [c for c in data.column_names if c not in VOLATILE]
        out[table] = sorted(
            json.dumps(r, sort_keys=True, default=str).replace(str(capture), "<capture>")
            for r in data.select(keep).to_pylist()
        )
    return out


def _differing_columns(a: list[str], b: list[str]) -> dict:
    """Which columns differ between two row lists of equal length (for a readable failure)."""
    if len(a) != len(b):
        return {"rows": (len(a), len(b))}
    out = {}
    for x, y in zip(map(json.loads, a), map(json.loads, b)):
        out.update({k: (x[k], y.get(k)) for k in x if x[k] != y.get(k)})
    return out


def tree_digest(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def s3_demo(s3, small_capture, small_store, tmp_path_factory):
    """The demo sequence twice: with local paths — the session's ``small_store``, ingested in process with the
    same configuration as ``--no-clip-limits`` — and with capture and store in one bucket (ingest on 2 Dask
    workers), each followed by verify, export, stats, register, report and sql."""
    work = tmp_path_factory.mktemp("s3-demo")
    bucket = s3.bucket("demo")
    capture_url = s3.upload(small_capture, bucket, "capture")
    stores = {"local": work / "store", "s3": f"s3://{bucket}/store"}
    shutil.copytree(small_store, stores["local"])
    captures = {"local": small_capture, "s3": capture_url}
    outputs = {}
    for name, store in stores.items():
        ingest = (
            cli("ingest", captures[name], "--store", store, "--workers", "2", "--no-clip-limits", check_codes=(3,))
            if name == "s3"
            else None
        )
        verify = cli("verify", store)
        cli("export", store, work / f"export-{name}")
        cli("stats", store, "--serial", "--no-detect")
        cli("register", store, "--serial", "--pair", "p20:canon")  # one direction: what pairs exports below
        report = cli("report", store, "--out", work / f"report-{name}.html")
        sql = cli(
            "sql", store, "SELECT camera, count(*) AS n FROM images GROUP BY camera ORDER BY camera", "--format", "json"
        )
        status = cli("status", store, captures[name], "--json")
        pairs = cli(
            "pairs",
            store,
            "--from",
            "p20",
            "--to",
            "canon",
            "--out",
            work / f"pairs-{name}",
            "--patch",
            "64",
            "--min-status",
            "weak",
        )
        maintain = cli("maintain", store, "--grace-hours", "0")
        outputs[name] = {
            "ingest": ingest,
            "verify": verify,
            "report": report,
            "sql": sql,
            "status": status,
            "pairs": pairs,
            "maintain": maintain,
        }
    return {"stores": stores, "captures": captures, "bucket": bucket, "work": work, "outputs": outputs}


def test_nerfstudio_and_lerobot_from_a_bucket_to_a_bucket_upload_only_what_changed(s3_demo, s3, tmp_path):
    """Both exports read the bucket's store and write to the bucket through a local mirror: the objects are the
    files an export of the local store writes, and a rerun uploads nothing."""
    bucket, remote, local = s3_demo["bucket"], s3_demo["stores"]["s3"], s3_demo["stores"]["local"]
    for layout, extra in (("nerfstudio", ("--every", "8")), ("lerobot", ("--max-side", "160"))):
        url, cache = f"s3://{bucket}/exports/{layout}", tmp_path / f"cache-{layout}"
        first = cli("export", remote, url, "--layout", layout, "--cache-dir", cache, *extra)
        assert f"published to {url}:" in first.stdout and " 0 deleted" in first.stdout
        cli("export", local, tmp_path / f"local-{layout}", "--layout", layout, *extra)
        want = tree_digest(tmp_path / f"local-{layout}")
        want.pop("piv3etl.json")
        prefix = f"exports/{layout}/"
        got = {
            key[len(prefix) :]: hashlib.sha256(s3.client.get_object(Bucket=bucket, Key=key)["Body"].read()).hexdigest()
            for key in s3.keys(bucket, prefix)
        }
        lineage = json.loads(s3.client.get_object(Bucket=bucket, Key=prefix + "piv3etl.json")["Body"].read())
        got.pop("piv3etl.json")
        assert lineage["store"] == remote and lineage["files"] == got
        # export.json records the version of the rows, and the rows name their capture (a bucket, a folder);
        # libx264's MP4s are not bit-reproducible (lerobot_format.encode_video), so they are compared decoded.
        same_bytes = [k for k in want if not k.endswith(("export.json", ".mp4"))]
        assert set(got) == set(want) and {k: got[k] for k in same_bytes} == {k: want[k] for k in same_bytes}
        for key in (k for k in want if k.endswith(".mp4")):
            body = s3.client.get_object(Bucket=bucket, Key=prefix + key)["Body"].read()
            (tmp_path / "remote.mp4").write_bytes(body)
            remote_frames = decoded_frames(tmp_path / "remote.mp4")
            local_frames = decoded_frames(tmp_path / f"local-{layout}" / key)
            assert len(remote_frames) == len(local_frames)
            assert min(psnr(a, b) for a, b in zip(remote_frames, local_frames)) >= 40
        again = cli("export", remote, url, "--layout", layout, "--cache-dir", cache, *extra)
        assert "0 file(s) uploaded, 0 deleted" in again.stdout, again.stdout


def test_demo_sequence_on_s3_gives_the_rows_and_checksums_of_a_local_run(s3_demo):
    local, remote = s3_demo["stores"]["local"], s3_demo["stores"]["s3"]
    assert "Dask dashboard: http://127.0.0.1:" in s3_demo["outputs"]["s3"]["ingest"].stderr
    assert "store OK" in s3_demo["outputs"]["s3"]["verify"].stdout
    local_rows = rows_of(local, s3_demo["captures"]["local"])
    remote_rows = rows_of(remote, s3_demo["captures"]["s3"])
    assert "<capture>" in "".join(remote_rows["depth"]), "the calibration names its source file"
    assert "piv3etl-inputs" not in json.dumps(remote_rows), "a worker's temporary path was recorded"
    for table in local_rows:
        assert remote_rows[table] == local_rows[table], (
            table,
            _differing_columns(local_rows[table], remote_rows[table]),
        )
    assert local_rows["arrays"] and local_rows["images"] and local_rows["registration"]
    arrays = {r["path"]: r["sha256"] for r in Manifests(as_location(remote) / "manifests").read("arrays").to_pylist()}
    assert arrays == {r["path"]: r["sha256"] for r in Manifests(local / "manifests").read("arrays").to_pylist()}
    work = s3_demo["work"]
    exported = {name: tree_digest(work / f"export-{name}") for name in ("s3", "local")}
    assert exported["s3"].pop("piv3etl.json") != exported["local"].pop("piv3etl.json")  # each names its store
    assert exported["s3"] == exported["local"]
    assert json.loads((work / "export-s3" / "piv3etl.json").read_text())["store"] == remote
    assert json.loads(s3_demo["outputs"]["s3"]["sql"].stdout) == json.loads(s3_demo["outputs"]["local"]["sql"].stdout)
    status = json.loads(s3_demo["outputs"]["s3"]["status"].stdout)
    assert status["store"] == remote and status["pending"] == 0 and status["done"] > 0
    assert status["rows"] == json.loads(s3_demo["outputs"]["local"]["status"].stdout)["rows"]
    pngs = {
        name: {k: v for k, v in tree_digest(work / f"pairs-{name}").items() if k.endswith(".png")}
        for name in ("s3", "local")
    }
    assert pngs["s3"] and pngs["s3"] == pngs["local"], "the same patch pairs from the bucket as from the disk"
    assert json.loads((work / "pairs-s3" / "lineage.json").read_text())["store"] == remote
    assert "removed 0 orphaned array group(s)" in s3_demo["outputs"]["s3"]["maintain"].stdout
    html = (work / "report-s3.html").read_text()
    assert "Registration" in html and "Statistics" in html and remote in html
    stats = as_location(remote) / "stats"
    assert (stats / "summary.parquet").exists() and (stats / "plots" / "colour.png").exists()


def test_no_secret_is_stored_or_printed(s3, s3_demo):
    """Credentials come from the environment; no object in the bucket and no command output contains them."""
    for key, data in s3.objects(s3_demo["bucket"]):
        assert TEST_SECRET.encode() not in data and TEST_KEY_ID.encode() not in data, key
    for outputs in filter(None, s3_demo["outputs"]["s3"].values()):
        assert TEST_SECRET not in outputs.stdout + outputs.stderr
        assert TEST_KEY_ID not in outputs.stdout + outputs.stderr
    runs = Manifests(as_location(s3_demo["stores"]["s3"]) / "manifests").read("runs").to_pylist()
    assert all(TEST_SECRET not in json.dumps(r, default=str) for r in runs)


def test_an_unchanged_rerun_writes_no_array_object(s3, s3_demo):
    from piv3etl.config import IngestConfig
    from piv3etl.ingest.run import ingest_in_process

    with s3.recording() as requests:
        summary = ingest_in_process(
            s3_demo["captures"]["s3"], s3_demo["stores"]["s3"], IngestConfig.from_dict(SMALL_INGEST)
        )
    assert summary["counts"]["units"] == 0 and summary["counts"]["new_inputs"] == 0
    writes = [r for r in requests if r["method"] in ("PUT", "POST", "DELETE")]
    assert not [r for r in writes if "/store/data.zarr/" in r["url"]], "an unchanged rerun wrote array objects"
    # Images and videos are described from the discovery cache; only the small time.txt / calibration files,
    # which planning parses, are read again.
    gets = [r["url"] for r in requests if r["method"] == "GET" and "/capture/" in r["url"].split("?")[0]]
    assert not [u for u in gets if not u.split("?")[0].endswith((".txt", ".conf"))], gets
    assert requests, "the recorder saw the run's requests"


def test_direct_readers_on_the_bucket_see_what_piv3etl_sees(s3, s3_demo):
    import duckdb
    import xarray as xr
    import zarr
    from deltalake import DeltaTable

    from piv3etl.store.query import connect, extension_file
    from piv3etl.store.zarr_store import ArrayStore

    store = s3_demo["stores"]["s3"]
    ours = connect(store).execute("SELECT path, sha256 FROM arrays ORDER BY path").fetchall()

    con = duckdb.connect()
    for ext in ("httpfs", "delta"):
        con.execute(f"LOAD '{extension_file(ext)}'")
    host = s3.endpoint.split("://", 1)[1]
    con.execute(
        f"CREATE SECRET (TYPE s3, KEY_ID '{TEST_KEY_ID}', SECRET '{TEST_SECRET}', ENDPOINT '{host}', "
        "URL_STYLE 'path', USE_SSL false, REGION 'us-east-1')"
    )
    assert (
        con.execute(f"SELECT path, sha256 FROM delta_scan('{store}/manifests/arrays') ORDER BY path").fetchall() == ours
    )

    options = {
        "AWS_ENDPOINT_URL": s3.endpoint,
        "AWS_ACCESS_KEY_ID": TEST_KEY_ID,
        "AWS_SECRET_ACCESS_KEY": TEST_SECRET,
        "AWS_REGION": "us-east-1",
        "AWS_ALLOW_HTTP": "true",
    }
    frame = DeltaTable(f"{store}/manifests/videos", storage_options=options).to_pandas(engine="datafusion")
    assert sorted(frame["array"]) == sorted(
        r[0] for r in connect(store).execute('SELECT "array" FROM videos').fetchall()
    )

    fsspec_options = {"endpoint_url": s3.endpoint, "key": TEST_KEY_ID, "secret": TEST_SECRET}
    video = sorted(frame["array"])[0]
    group_path, name = video.rsplit("/", 1)
    root = zarr.open_group(f"{store}/data.zarr", mode="r", storage_options=fsspec_options)
    via_zarr = np.asarray(root[video][:3])
    expected = np.asarray(ArrayStore(store).open_array(video)[:3])
    assert np.array_equal(via_zarr, expected)
    ds = xr.open_zarr(f"{store}/data.zarr", group=group_path, consolidated=False, storage_options=fsspec_options)
    assert np.array_equal(ds[name][:3].values, expected)


def test_faults_stop_with_the_url_and_the_cause_and_no_traceback(s3, small_capture, tmp_path):
    bucket = s3.bucket("faults")
    cases = []
    unreachable = cli(
        "verify", f"s3://{bucket}/store", env={"AWS_ENDPOINT_URL": "http://127.0.0.1:9"}, check_codes=(1,)
    )
    cases.append((unreachable, "cannot be reached"))
    missing = cli(
        "ingest", small_capture, "--store", "s3://piv3etl-absent-bucket/store", "--workers", "1", check_codes=(1,)
    )
    cases.append((missing, "s3://piv3etl-absent-bucket"))
    s3.client.put_object(Bucket=bucket, Key="notastore/readme.txt", Body=b"someone else's data")
    foreign = cli("ingest", small_capture, "--store", f"s3://{bucket}/notastore", "--workers", "1", check_codes=(1,))
    cases.append((foreign, "is not a piv3etl store"))
    no_store = cli("sql", f"s3://{bucket}/empty", "SELECT 1", check_codes=(1,))
    cases.append((no_store, "not a piv3etl store"))
    empty_capture = cli(
        "ingest",
        f"s3://{bucket}/no-such-capture",
        "--store",
        f"s3://{bucket}/store2",
        "--workers",
        "1",
        check_codes=(1,),
    )
    cases.append((empty_capture, "no objects under this prefix"))
    bad_option = cli("verify", f"s3://{bucket}/store", "--storage-option", "endpont_url=x", check_codes=(2,))
    cases.append((bad_option, "endpont_url"))
    for proc, expected in cases:
        text = " ".join((proc.stdout + proc.stderr).split())  # the console wraps long lines
        assert expected in text, text
        assert "Traceback" not in text and TEST_SECRET not in text
    assert list(s3.keys(bucket, "notastore/")) == ["notastore/readme.txt"]  # refused before any write


def test_an_input_that_vanishes_or_changes_after_planning_is_a_failure_row(s3, small_capture, tmp_path):
    """Planning hashed every object; one is deleted and one replaced (shorter) before the workers read them."""
    from piv3etl.config import IngestConfig
    from piv3etl.ingest.run import IngestJob
    from piv3etl.lifecycle import SerialExecutor, execute
    from piv3etl.store.session import StoreSession
    from piv3etl.store.verify import verify_store

    bucket = s3.bucket("vanish")
    capture = s3.upload(small_capture, bucket, "capture")
    store = f"s3://{bucket}/store"
    job = IngestJob(capture, store, IngestConfig.from_dict(SMALL_INGEST), "run-vanish")
    victims = {}

    def mutate(planned):
        units = [u for g in planned.state.groups for u in g.units if u.primary.role in ("raw", "jpeg")]
        gone, changed = units[0].primary.path, units[1].primary.path
        s3.client.delete_object(Bucket=bucket, Key=f"capture/{gone}")
        s3.client.put_object(Bucket=bucket, Key=f"capture/{changed}", Body=b"\xff\xd8\xff truncated")
        victims.update(gone=gone, changed=changed)

    with StoreSession(store, job.run_id) as session:
        summary = execute(job, session, SerialExecutor(), on_plan=mutate)
    assert summary["status"] == "completed_with_failures"
    failures = {
        r["path"]: r
        for r in Manifests(as_location(store) / "manifests").read("failures").to_pylist()
        if r["error_type"] == "InputReadError"
    }
    assert set(failures) == {victims["gone"], victims["changed"]}
    assert "disappeared" in failures[victims["gone"]]["message"]
    assert f"s3://{bucket}/capture/{victims['changed']}" in failures[victims["changed"]]["message"]
    assert verify_store(store).ok


def test_two_runs_started_at_once_on_one_s3_store(s3, small_capture, tmp_path):
    """One takes the lease; the other refuses with who holds it (exit 4) — or, with --wait, runs after it and
    finds nothing left to do. The store verifies and holds each row once. In process (``--serial``): the lease
    is the library's, whichever executor runs the units."""
    from piv3etl.store.verify import verify_store

    bucket = s3.bucket("twice")
    capture = s3.upload(small_capture, bucket, "capture")
    store = f"s3://{bucket}/store"
    args = ["ingest", capture, "--store", store, "--serial", "--no-clip-limits"]
    procs = [
        subprocess.Popen([PIV3ETL, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)
    ]
    results = [(p.wait(900), p.stdout.read() + p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [3, 4], results
    refused = " ".join(next(text for code, text in results if code == 4).split())
    assert "store is in use by run" in refused and "--wait" in refused
    report = verify_store(store)
    assert report.ok, report.problems
    waiting = [
        subprocess.Popen([PIV3ETL, *args, "--wait", "600"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    assert sorted(p.wait(900) for p in waiting) == [3, 3]  # both ran (one after the other); old failures persist
    rows = Manifests(as_location(store) / "manifests")
    assert len(rows.read("runs").to_pylist()) == 3
    assert verify_store(store).ok
    paths = rows.read("arrays", ["path"]).column("path").to_pylist()
    assert len(paths) == len(set(paths))


def test_lost_and_temporary_files_are_cleaned_on_workers(tmp_path, s3):
    """An input directory left by a SIGKILLed worker process is removed by the next one on that host."""
    from piv3etl.ingest.inputs import TEMP_PARENT, LocalInputs

    bucket = s3.bucket("tmp")
    s3.client.put_object(Bucket=bucket, Key="cap/a.txt", Body=b"abc")
    child = (
        "import sys, os, signal\nfrom piv3etl.ingest.inputs import LocalInputs\n"
        "with LocalInputs(sys.argv[1], [('a.txt', None, 3)], tmp_dir=sys.argv[2]) as d:\n"
        "    print(d, flush=True); os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", child, f"s3://{bucket}/cap", str(tmp_path)], capture_output=True, text=True
    )
    left = Path(proc.stdout.strip())
    assert proc.returncode == -9 and (left / "a.txt").read_bytes() == b"abc"
    with LocalInputs(f"s3://{bucket}/cap", [("a.txt", None, 3)], tmp_dir=tmp_path) as here:
        assert (here / "a.txt").read_bytes() == b"abc" and not left.exists()
    assert not here.exists() and list((tmp_path / TEMP_PARENT).iterdir()) == []
    shutil.rmtree(tmp_path / TEMP_PARENT)


INGEST_TABLES = (
    "arrays",
    "images",
    "videos",
    "frames",
    "alignment",
    "depth",
    "poses",
    "calibration",
    "inputs",
    "failures",
)


def test_cluster_shaped_run_shares_only_the_bucket(s3, s3_demo, prefect_api_url, tmp_path):
    """Client, scheduler and 2 workers (own folders and TMPDIR) share nothing but the bucket: the capture exists
    only in S3. A worker SIGKILLed mid-task changes nothing; the task runs are on the Prefect server."""
    import threading

    from flows.ingest import ingest_on_dask
    from piv3etl.config import IngestConfig
    from tests.flows.prefect_api import flow_run_and_tasks
    from tests.flows.test_ingest_flow import _poll
    from tests.services import dask_cluster, kill_a_busy_worker

    bucket = s3.bucket("cluster")
    # the capture: copied within S3 from the demo bucket, never from a local folder
    for key in s3.keys(s3_demo["bucket"], "capture/"):
        s3.client.copy_object(Bucket=bucket, Key=key, CopySource={"Bucket": s3_demo["bucket"], "Key": key})
    capture, store = f"s3://{bucket}/capture", f"s3://{bucket}/store"
    workdir = tmp_path / "dask"
    workdir.mkdir()
    with dask_cluster(workdir, n_workers=2) as address:
        outcome = {}
        runner = threading.Thread(
            target=lambda: outcome.update(
                ingest_on_dask(capture, store, dask_address=address, config=IngestConfig.from_dict(SMALL_INGEST))
            )
        )
        runner.start()
        kill_a_busy_worker(address)
        runner.join(900)
    assert outcome.get("status") == "completed_with_failures", outcome
    local_rows = rows_of(s3_demo["stores"]["local"], s3_demo["captures"]["local"])
    cluster_rows = rows_of(store, capture)
    for table in INGEST_TABLES:
        assert cluster_rows[table] == local_rows[table], (
            table,
            _differing_columns(local_rows[table], cluster_rows[table]),
        )
    streamed = [w / "tmp" / "piv3etl-inputs" for w in workdir.iterdir() if w.name.startswith("w")]
    assert any(d.is_dir() for d in streamed), "inputs were streamed into the workers' own TMPDIR"
    assert all(not any(d.iterdir()) for d in streamed if d.is_dir()), "workers left input copies behind"

    def on_server():
        flow, tasks = flow_run_and_tasks(outcome["run_id"])
        done = {t.name for t in tasks if t.state and t.state.is_completed() and t.name.startswith("ingest-")}
        # The killed worker's task ran again on the other worker under the same task run, so every group ends
        # Completed on the server.
        return flow and flow.state.is_completed() and len(done) == outcome["counts"]["groups"]

    def seen():
        flow, tasks = flow_run_and_tasks(outcome["run_id"])
        return flow and flow.state_name, sorted((t.name, t.state_name) for t in tasks)

    assert _poll(on_server, timeout=180), (
        "the flow run and one completed task per group are on the server",
        outcome["counts"]["groups"],
        seen(),
    )


def test_the_docs_s3_reader_block_runs_against_the_bucket(s3, s3_demo):
    readme = (Path(__file__).resolve().parents[2] / "docs" / "operations.md").read_text()
    block = next(b.split("```", 1)[0] for b in readme.split("```python\n")[1:] if "http://minio.lab:9000" in b)
    code = block.replace("http://minio.lab:9000", s3.endpoint).replace(
        "s3://datasets/piv3cams", s3_demo["stores"]["s3"]
    )
    scope: dict = {}
    exec(compile(code, "docs/operations.md", "exec"), scope)  # noqa: S102
    assert scope["frames"].ndim == 4 and scope["frames"].dtype == np.uint8
    assert scope["n_frames"] == Manifests(as_location(s3_demo["stores"]["s3"]) / "manifests").read("frames").num_rows
    assert scope["ds"][scope["videos"].array[0].rsplit("/", 1)[1]].shape[1:] == scope["frames"].shape[1:]


def test_nvs_trains_and_evaluates_from_the_s3_store_with_loader_workers(s3_demo, tmp_path):
    """The torch datasets read frames, depth and poses from the bucket in 2 DataLoader worker processes."""
    import pyarrow.parquet as pq

    store = s3_demo["stores"]["s3"]
    config = tmp_path / "nvs.json"
    config.write_text(
        json.dumps(
            {
                "image_size": 32,
                "base_channels": 8,
                "points": 16,
                "batch_size": 4,
                "short_side": 32,
                "checkpoint_every": 10,
                "vgg_weight": 0.0,
                "loader_workers": 2,
            }
        )
    )
    run = tmp_path / "run"
    cli("nvs", "train", "--store", store, "--variant", "nd-tgt", "--out", run, "--config", config, "--steps", "3")
    assert [r["step"] for r in pq.read_table(run / "metrics.parquet").to_pylist()] == [1, 2, 3]
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["source"] == {"store": store} and TEST_SECRET not in json.dumps(recorded)
    cli("nvs", "eval", "--runs", run, "--store", store, "--out", tmp_path / "eval")
    rows = pq.read_table(tmp_path / "eval" / "eval.parquet").to_pylist()
    assert rows and all(r["pairs"] > 0 for r in rows)


def test_the_s3_server_going_away_mid_run_stops_the_run_cleanly_and_a_rerun_completes(s3, s3_demo, tmp_path):
    """The endpoint disappears while the run writes (a proxy in front of moto is cut), then comes back: the run
    stops with exit 1 and a line naming the cause, no traceback; the store verifies (no row points at a missing
    array); a rerun ends with the rows of an uninterrupted run."""
    import time

    from piv3etl.store.verify import verify_store
    from tests.netproxy import TcpProxy

    proxy = TcpProxy(int(s3.endpoint.rsplit(":", 1)[1]))
    bucket = s3.bucket("outage")
    for key in s3.keys(s3_demo["bucket"], "capture/"):
        s3.client.copy_object(Bucket=bucket, Key=key, CopySource={"Bucket": s3_demo["bucket"], "Key": key})
    capture, store = f"s3://{bucket}/capture", f"s3://{bucket}/store"
    env = {**os.environ, "AWS_ENDPOINT_URL": proxy.url}
    proc = subprocess.Popen(
        [PIV3ETL, "ingest", capture, "--store", store, "--workers", "1", "--no-clip-limits"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    deadline = time.monotonic() + 120
    while not s3.keys(bucket, "store/data.zarr/images/") and time.monotonic() < deadline:
        time.sleep(0.2)  # cut once arrays are being written
    proxy.cut()
    out, err = proc.communicate(timeout=600)
    text = " ".join((out + err).split())
    assert proc.returncode == 1, text
    assert "cannot be reached" in text and "Traceback" not in text, text
    proxy.resume()
    report = verify_store(store)
    assert report.ok, report.problems
    rerun = cli(
        "ingest",
        capture,
        "--store",
        store,
        "--serial",
        "--no-clip-limits",
        check_codes=(3,),
        env={"AWS_ENDPOINT_URL": proxy.url},
    )
    assert "Traceback" not in rerun.stderr
    local_rows = rows_of(s3_demo["stores"]["local"], s3_demo["captures"]["local"])
    rows = rows_of(store, capture)
    for table in INGEST_TABLES:
        assert rows[table] == local_rows[table], (table, _differing_columns(local_rows[table], rows[table]))
    proxy.cut()


def test_view_writes_the_same_recording_from_the_bucket_as_from_the_local_store(s3_demo, tmp_path):
    pytest.importorskip("rerun", reason="the view extra (rerun-sdk) is not installed")
    from piv3etl.view.recording import ViewOptions
    from piv3etl.view.run import write_recording

    options = ViewOptions(every=20, max_side=128)
    local = write_recording(s3_demo["stores"]["local"], tmp_path / "local.rrd", options=options)
    remote = write_recording(s3_demo["stores"]["s3"], tmp_path / "s3.rrd", options=options)
    assert remote.logged == local.logged and remote.sets == local.sets and remote.pairs == local.pairs
    assert remote.logged and remote.problems == local.problems
