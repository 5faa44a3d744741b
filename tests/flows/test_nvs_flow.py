"""NVS end to end: the CLI trains and resumes exactly, the Prefect flow trains Baseline and ND-Tgt on a generated
RGB-D sequence and evaluates them on held-out frames (ND-Tgt, warping with true depth, must win)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from piv3etl.nvs.train import load_checkpoint
from piv3etl.sample.rgbd import write_rgbd_sequence

pytestmark = [pytest.mark.flow, pytest.mark.slow]
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")
SMALL = {
    "image_size": 32,
    "base_channels": 8,
    "points": 16,
    "batch_size": 8,
    "short_side": 32,
    "checkpoint_every": 10,
    "vgg_weight": 0.0,
}
EXACT = {**SMALL, "threads": 1}  # bit-for-bit reproducible runs (see NVSConfig.threads)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    return write_rgbd_sequence(tmp_path_factory.mktemp("rgbd") / "seq", frames=20, size=(64, 48), seed=1)


def test_cli_trains_resumes_and_resuming_equals_training_straight(sequence, tmp_path):
    config = tmp_path / "nvs.json"
    config.write_text(json.dumps(EXACT))
    run = tmp_path / "run"
    args = [
        PIV3ETL,
        "nvs",
        "train",
        "--rgbd",
        str(sequence),
        "--variant",
        "nd-tgt",
        "--out",
        str(run),
        "--config",
        str(config),
    ]
    first = subprocess.run([*args, "--steps", "10"], capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    again = subprocess.run([*args, "--steps", "20"], capture_output=True, text=True)  # resumes at step 10
    assert again.returncode == 0, again.stderr
    metrics = pq.read_table(run / "metrics.parquet").to_pylist()
    assert [r["step"] for r in metrics] == list(range(1, 21))
    straight = tmp_path / "straight"
    whole = subprocess.run(
        [*args[:-4], "--out", str(straight), "--config", str(config), "--steps", "20"], capture_output=True, text=True
    )
    assert whole.returncode == 0, whole.stderr
    a, b = load_checkpoint(run)["generator"], load_checkpoint(straight)["generator"]
    assert all(torch.equal(a[k], b[k]) for k in a), "resume ≠ straight run"
    other = subprocess.run([*args[:-2], "--steps", "5"], capture_output=True, text=True)  # another config
    assert other.returncode == 1 and "another config" in other.stderr


def test_flow_trains_variants_and_eval_ranks_nd_tgt_above_baseline(prefect_api_url, sequence, tmp_path):
    from flows.nvs import run_nvs_train

    rows = run_nvs_train({"rgbd": [str(sequence)]}, tmp_path / "runs", ["baseline", "nd-tgt"], steps=40, config=EXACT)
    by = {r["variant"]: r for r in rows}
    print(json.dumps(rows, indent=1))
    assert by["nd-tgt"]["l1"] < by["baseline"]["l1"] and by["nd-tgt"]["ssim"] > by["baseline"]["ssim"]
    assert all(r["pairs"] > 0 and r["dataset"] == "rgbd:seq" for r in rows)
    out = tmp_path / "runs" / "eval"
    assert (out / "examples.png").read_bytes()[:4] == b"\x89PNG" and "| nd-tgt |" in (out / "eval.md").read_text()
    cli = subprocess.run(
        [
            PIV3ETL,
            "nvs",
            "eval",
            "--runs",
            str(tmp_path / "runs" / "baseline"),
            "--rgbd",
            str(sequence),
            "--out",
            str(tmp_path / "cli-eval"),
            "--format",
            "jsonl",
        ],
        capture_output=True,
        text=True,
    )
    assert cli.returncode == 0, cli.stderr
    assert pq.read_table(tmp_path / "cli-eval" / "eval.parquet").num_rows == 1
    (printed,) = [json.loads(line) for line in cli.stdout.splitlines()]  # the rows, as every command prints them
    assert (
        printed["variant"] == "baseline"
        and printed["l1"] == pq.read_table(tmp_path / "cli-eval" / "eval.parquet").to_pylist()[0]["l1"]
    )
