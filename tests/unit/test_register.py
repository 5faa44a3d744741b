"""Cross-camera registration: sub-pixel corner accuracy on real photos warped by known homographies, failures on
unrelated or textureless pairs, the store run, aligned patch pairs (enhancement and super-resolution), export."""

from __future__ import annotations

import html
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from piv3etl.config import RegisterConfig
from piv3etl.errors import ConfigError
from piv3etl.register.homography import corners_error, register_pair
from piv3etl.register.pairs import PatchPairs, export_pairs
from piv3etl.register.run import register_in_process
from piv3etl.report import render_report
from piv3etl.sample.views import PHOTOS, other_camera, photo, random_homography
from piv3etl.store.manifest import Manifests
from tests.known_store import registration_store

PIV3ETL = str(Path(sys.executable).parent / "piv3etl")
def test_corner_error_on_real_photos_warped_by_known_homographies():
    rng = np.random.default_rng(7)
    errors, statuses = [], []
    for name in PHOTOS:
        image = photo(name)
        h, w = image.shape[:2]
        for _ in range(4):
            H = random_homography(w, h, rng)
            reg = register_pair(image, other_camera(image, H, rng))
            statuses.append(reg.status)
            errors += list(corners_error(reg.H, H, w, h)) if reg.H is not None else [np.inf] * 4
    errors = np.asarray(errors)
    print(f"corner error over {len(statuses)} pairs: median {np.median(errors):.3f} px, "
          f"95th percentile {np.percentile(errors, 95):.3f} px, statuses {sorted(set(statuses))}")
    assert np.median(errors) <= 0.5 and np.percentile(errors, 95) <= 1.0
    assert "failed" not in statuses


def test_unrelated_and_textureless_pairs_fail_with_a_reason():
    for a, b in (("astronaut", "coffee"), ("chelsea", "rocket"), ("coffee", "motorcycle")):
        reg = register_pair(photo(a), photo(b))
        assert reg.status == "failed" and reg.reason, (a, b, reg)
    flat = np.full((300, 400, 3), 128, np.uint8)
    reg = register_pair(flat, photo("coffee"))
    assert reg.status == "failed" and "too few features" in reg.reason
    blurred = cv2.GaussianBlur(photo("coffee"), (0, 0), 25)
    assert register_pair(photo("coffee"), blurred).status == "failed"


def test_store_run_pairs_and_export(tmp_path):
    root = tmp_path / "store"
    H_true, high = registration_store(root)
    summary = register_in_process(root, RegisterConfig(pairs=(("zed", "canon"),)))
    assert (summary["pairs"], summary.get("ok", 0), summary.get("failed", 0)) == (2, 1, 1)
    rows = {r["scene"]: r for r in Manifests(root / "manifests").read("registration").to_pylist()}
    assert rows["000002"]["status"] == "failed" and rows["000002"]["reason"]  # a mismatched pairing index
    H = np.asarray(rows["000001"]["homography"]).reshape(3, 3)
    assert corners_error(H, H_true, 360, 360).max() < 0.5 and rows["000001"]["scale"] == pytest.approx(2.0, abs=0.01)
    again = register_in_process(root, RegisterConfig(pairs=(("zed", "canon"),)))
    assert again["pairs"] == 0 and again["skipped_done"] == 2
    section = render_report(root).split('<section id="registration">')[1].split("</section>")[0]
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", section)
    assert cells[:6] == ["image", "zed → canon", "2", "1", "0", "1"], cells  # pairs, ok, weak, failed
    assert float(cells[6]) == pytest.approx(rows["000001"]["reprojection_px"], rel=1e-3)
    assert "000002" in cells and html.escape(rows["000002"]["reason"]) in section  # the failed pair, with why

    sr = PatchPairs(root, "zed", "canon", patch=128, mode="sr", exclude_parallax=False)
    assert len(sr) > 0 and sr.pairs[0].low_factor == 2
    low, hi, meta = sr[0]
    assert low.shape == (3, 64, 64) and hi.shape == (3, 128, 128) and meta["scene"] == "000001"
    down = torch.nn.functional.avg_pool2d(hi[None], 2)[0]
    assert float((down - low).abs().mean()) > 0.03  # the zed's colours differ …
    normalised = PatchPairs(root, "zed", "canon", patch=128, mode="sr", exclude_parallax=False,
                            colour_normalise=True)
    low_n, hi_n, meta_n = normalised[0]
    assert float((torch.nn.functional.avg_pool2d(hi_n[None], 2)[0] - low_n).abs().mean()) < 0.03  # … until mapped
    gains = [c[0] for c in meta_n["colour"]]
    assert gains == pytest.approx([1 / 0.8, 1.0, 1 / 1.1], rel=0.05)
    enhance = PatchPairs(root, "zed", "canon", patch=64, mode="enhance", exclude_parallax=False)
    low, hi, meta = enhance[len(enhance) // 2]
    assert low.shape == hi.shape == (3, 64, 64) and meta["frame_scale"] == pytest.approx(0.5, abs=0.01)
    shift, _ = cv2.phaseCorrelate(low.mean(0).numpy().astype(np.float64), hi.mean(0).numpy().astype(np.float64))
    assert np.hypot(*shift) < 0.5
    loader = DataLoader(enhance, batch_size=4, num_workers=2)
    first = next(iter(loader))
    assert torch.equal(first[0][1], enhance[1][0])
    with pytest.raises(ConfigError, match="multiple of the scale"):
        PatchPairs(root, "zed", "canon", patch=99, mode="sr")

    n = export_pairs(enhance, tmp_path / "pairs")
    assert n == len(enhance) and len(list((tmp_path / "pairs" / "low").glob("*.png"))) == n
    cli = subprocess.run([PIV3ETL, "pairs", str(root), "--from", "zed", "--to", "canon", "--out",
                          str(tmp_path / "cli"), "--patch", "64", "--keep-parallax"], capture_output=True, text=True)
    assert cli.returncode == 0 and f"wrote {n} pairs" in cli.stdout, cli.stderr
