"""NVS on the corpus' real 5-frame RGB-D sequence (Open3D test data, poses in a .log): ground-truth depth and
poses warp one frame onto another, and both Baseline and ND-Tgt train and evaluate on it (rows printed)."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch

from piv3etl.config import NVSConfig
from piv3etl.nvs.data import RGBDPairs, folder_sequences, read_tum_trajectory
from piv3etl.nvs.evaluate import evaluate
from piv3etl.nvs.train import train
from piv3etl.nvs.warp import inverse_warp

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

K = [[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1.0]]


def test_ground_truth_warp_on_real_frames(corpus):
    root = corpus / "rgbd" / "open3d_rgbd"
    ds = RGBDPairs(functools.partial(folder_sequences, [root], K=np.array(K)), size=256, max_gap=1)
    assert len(ds) == 8  # 5 frames, neighbours both ways
    item = ds[0]
    warped, valid = inverse_warp(
        item["src"][None],
        (item["depth_tgt"] * item["valid_tgt"])[None],
        torch.linalg.inv(item["T_src_to_tgt"])[None],
        item["K"][None],
    )
    err = ((warped - item["tgt"][None]).abs().mean(1, keepdim=True))[valid > 0]
    identity = (item["src"] - item["tgt"]).abs().mean(0)[valid[0, 0] > 0]
    print(f"real pair: warp median |error| {float(err.median()):.4f}, unwarped {float(identity.median()):.4f}")
    # measured 0.0042 vs 0.0092 (the camera moves 23 mm between frames: small, real parallax)
    assert float(valid.mean()) > 0.7 and float(err.median()) < 0.6 * float(identity.median())


def test_baseline_and_nd_tgt_train_and_evaluate_on_real_frames(corpus, tmp_path):
    source = {"rgbd": [str(corpus / "rgbd" / "open3d_rgbd")], "K": K}
    small = {
        "image_size": 64,
        "base_channels": 8,
        "points": 16,
        "batch_size": 4,
        "short_side": 64,
        "held_out": 0.4,
        "vgg_weight": 0.0,
        "checkpoint_every": 10,
    }
    runs = []
    for variant in ("baseline", "nd-tgt"):
        train(tmp_path / variant, source, NVSConfig.from_dict({**small, "variant": variant}), 20)
        runs.append(tmp_path / variant)
    rows = evaluate(runs, tmp_path / "eval")
    print(json.dumps(rows, indent=1))
    assert [r["variant"] for r in rows] == ["baseline", "nd-tgt"]
    assert all(r["pairs"] == 2 and np.isfinite(r["l1"]) and 0 < r["ssim"] <= 1 for r in rows)


def test_tum_trajectory_reader(tmp_path):
    path = tmp_path / "groundtruth.txt"
    s = float(np.sqrt(0.5))
    path.write_text(f"# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 1 2 3 0 0 {s!r} {s!r}\n")
    first, second = read_tum_trajectory(path)
    assert np.allclose(first, np.eye(4))
    assert np.allclose(second[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]]) and np.allclose(second[:3, 3], [1, 2, 3])
