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
from piv3etl.errors import ConfigError, NoPatchPairsError
from piv3etl.register import homography
from piv3etl.register.homography import corners_error, register_pair
from piv3etl.register.pairs import PatchPairs, export_pairs
from piv3etl.register.refine import Refined, scaled
from piv3etl.register.run import register_in_process
from piv3etl.report import render_report
from piv3etl.sample.views import photo, second_view
from piv3etl.store.manifest import Manifests
from tests.known_store import registration_store
from tests.registration_sweep import photos, run_sweep, score_agreement, table_by_scale

PIV3ETL = str(Path(sys.executable).parent / "piv3etl")


@pytest.mark.slow
def test_the_sweep_is_as_accurate_as_bare_opencv_and_the_score_tracks_the_error():
    """Issue 16: ok pairs within 0.5 px, never more than 1.5× the bare SIFT + MAGSAC error on the same pair, and a
    quality score that ranks the true error and is in the same pixels."""
    results = run_sweep(seed=0)
    agreement = score_agreement(results)
    print("\n" + table_by_scale(results) + "\n" + ", ".join(f"{k} {v:.3f}" for k, v in agreement.items()))
    assert len({r.photo for r in results}) >= 3 and {r.scale for r in results} >= {0.5, 2.0}
    for r in results:
        label = f"{r.photo} at {r.scale}× (JPEG {r.quality}, noise {r.noise:.1f}): {r.ours}"
        assert r.ours.status != "failed", label
        assert r.ours.status != "ok" or r.error <= 0.5, label
        assert r.error <= 1.5 * r.bare_error, label
    assert agreement["spearman_pooled"] >= 0.8
    # The score is the error's own size, not only its rank (split-half theory: ratio 1).
    assert 0.5 <= agreement["error_per_uncertainty_kept"] <= 2.0
    assert 0.5 <= agreement["error_per_uncertainty_features"] <= 2.0


def test_a_resize_matrix_maps_points_exactly():
    """The half-pixel and per-axis rounding terms of a resize: a blob's centroid lands where S says."""
    h, w = 2176, 4128  # the Blackmagic DNG's size: rounding makes the two axes' factors differ
    y, x = np.mgrid[0:h, 0:w]
    cx, cy = 3001.3, 1700.6
    blob = (255 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 12.0**2))).astype(np.float32)
    small, S = scaled(blob, 1600)
    assert S[0, 0] != S[1, 1]
    ys, xs = np.mgrid[0 : small.shape[0], 0 : small.shape[1]]
    found = np.array([(small * xs).sum(), (small * ys).sum()]) / small.sum()
    assert np.linalg.norm(found - (S @ [cx, cy, 1.0])[:2]) < 0.01


def test_ecc_is_kept_only_when_an_independent_check_says_it_improved(monkeypatch):
    image = photo("astronaut")
    b, H_true = second_view(image, 1.5)
    baseline = register_pair(image, b)
    assert baseline.ecc_refined and corners_error(baseline.H, H_true, 512, 512).max() < 0.2
    off = np.array([[1, 0, 4.0], [0, 1, -3.0], [0, 0, 1]]) @ H_true  # a confident ECC in a wrong basin
    monkeypatch.setattr(homography, "refine_ecc", lambda *a: Refined(off, 0.01, 512))
    wrong = register_pair(image, b)
    assert not wrong.ecc_refined and "not kept" in " ".join(wrong.notes) and wrong.ecc_uncertainty_px == 0.01
    assert np.allclose(wrong.H, register_pair(image, b, RegisterConfig(ecc=False)).H)
    unsure = Refined(H_true, 10.0, 512)  # right, but no surer than the features
    monkeypatch.setattr(homography, "refine_ecc", lambda *a: unsure)
    assert not register_pair(image, b).ecc_refined


@pytest.mark.slow
def test_unrelated_and_textureless_pairs_fail_with_a_reason():
    for a, b in (("astronaut", "coffee"), ("chelsea", "rocket"), ("coffee", "motorcycle")):
        reg = register_pair(photo(a), photo(b))
        assert reg.status == "failed" and reg.reason, (a, b, reg)
    flat = np.full((300, 400, 3), 128, np.uint8)
    reg = register_pair(flat, photo("coffee"))
    assert reg.status == "failed" and "too few features" in reg.reason
    blurred = cv2.GaussianBlur(photo("coffee"), (0, 0), 25)
    assert register_pair(photo("coffee"), blurred).status == "failed"
    others = list(photos().items())  # the sweep's photos (the corpus's too, when it is there), none of one scene
    for (name_a, a), (name_b, b) in zip(others, others[1:] + others[:1]):
        assert register_pair(a, b).status != "ok", (name_a, name_b)


@pytest.mark.slow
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
    assert float(cells[6]) == pytest.approx(rows["000001"]["uncertainty_px"], rel=1e-3)  # the score in pixels
    assert rows["000001"]["ecc_refined"] and rows["000001"]["uncertainty_px"] < 0.15
    assert "000002" in cells and html.escape(rows["000002"]["reason"]) in section  # the failed pair, with why

    sr = PatchPairs(root, "zed", "canon", patch=128, mode="sr", exclude_parallax=False)
    assert len(sr) > 0 and sr.pairs[0].low_factor == 2
    low, hi, meta = sr[0]
    assert low.shape == (3, 64, 64) and hi.shape == (3, 128, 128) and meta["scene"] == "000001"
    down = torch.nn.functional.avg_pool2d(hi[None], 2)[0]
    assert float((down - low).abs().mean()) > 0.03  # the zed's colours differ …
    normalised = PatchPairs(root, "zed", "canon", patch=128, mode="sr", exclude_parallax=False, colour_normalise=True)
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

    progress = []
    n = export_pairs(enhance, tmp_path / "pairs", progress=lambda done, total: progress.append((done, total)))
    assert n == len(enhance) and len(list((tmp_path / "pairs" / "low").glob("*.png"))) == n
    assert progress == [(i, n) for i in range(n)]  # what `piv3etl pairs` draws its bar from
    cli = subprocess.run(
        [
            PIV3ETL,
            "pairs",
            str(root),
            "--from",
            "zed",
            "--to",
            "canon",
            "--out",
            str(tmp_path / "cli"),
            "--patch",
            "64",
            "--keep-parallax",
        ],
        capture_output=True,
        text=True,
    )
    assert cli.returncode == 0 and f"wrote {n} pairs" in cli.stdout, cli.stderr

    # An empty selection is an error that says why and what to change, never a silent "0 pairs" (issue 41).
    with pytest.raises(NoPatchPairsError, match=r"largest that fits: \d+ px\); choose a patch of \d+ px"):
        PatchPairs(root, "zed", "canon", patch=1024, exclude_parallax=False)
    with pytest.raises(NoPatchPairsError, match=r"a stride of \d+ px finds some"):
        PatchPairs(root, "zed", "canon", patch=64, stride=4096, exclude_parallax=False)
    with pytest.raises(NoPatchPairsError, match=r"register the pair first \(piv3etl register STORE --pair canon:zed\)"):
        PatchPairs(root, "canon", "zed")
    too_big = [PIV3ETL, "pairs", str(root), "--pair", "zed:canon", "--out", str(tmp_path / "big"), "--patch", "1024"]
    big = subprocess.run(too_big, capture_output=True, text=True)
    assert big.returncode == 1 and "--patch" in big.stderr and "wrote" not in big.stdout, (big.stdout, big.stderr)
