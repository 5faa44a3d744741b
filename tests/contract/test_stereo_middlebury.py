"""Depth and confidence on real stereo pairs with ground-truth disparity: the eight Middlebury 2001/2003 pairs
and the 2014 Motorcycle pair in the corpus.

- bad-2.0 (share of pixels given a disparity whose error exceeds 2 px) no worse than bare OpenCV SGBM with
  sensible parameters (P1/P2 scaled to the block size, uniqueness 10, LR check 1, speckle filter);
- the confidence ranks errors among the pixels given a disparity: AUC of (100 − confidence) vs |error| > 2 px
  ≥ 0.8 on every pair, above the plain left-right check."""

import cv2
import numpy as np
import pytest

from piv3etl.config import StereoConfig
from piv3etl.derive.stereo import confidence, disparities, lr_difference

SCALE = {"barn2": 8, "bull": 8, "cones": 4, "poster": 8, "sawtooth": 8, "teddy": 4, "tsukuba": 16, "venus": 8}


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counted half (Mann–Whitney U)."""
    from scipy.stats import rankdata

    ranks = rankdata(score)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _pair(corpus, name):
    root = corpus / "stereo" / "middlebury" / name
    left = cv2.cvtColor(cv2.imread(str(root / "im2.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(root / "im6.png")), cv2.COLOR_BGR2RGB)
    gt = cv2.imread(str(root / "disp2.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / SCALE[name]
    gt[gt == 0] = np.nan
    return left, right, gt


def _motorcycle(corpus):
    root = corpus / "stereo"
    left = cv2.cvtColor(cv2.imread(str(root / "motorcycle_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(root / "motorcycle_right.png")), cv2.COLOR_BGR2RGB)
    gt = np.load(root / "motorcycle_disp.npz")["arr_0"].astype(np.float32)
    gt[~np.isfinite(gt)] = np.nan  # +inf marks "no ground truth" in this copy
    return left, right, gt


def _bare_sgbm(left, right, n, block=5):
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=n,
        blockSize=block,
        P1=8 * 3 * block**2,
        P2=32 * 3 * block**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
    )
    d = matcher.compute(left, right).astype(np.float32) / 16
    d[d < 0] = np.nan
    return d


def _bad2(d, gt):
    known = ~np.isnan(gt) & ~np.isnan(d)
    return float(np.mean(np.abs(d[known] - gt[known]) > 2.0)), float(known.sum() / (~np.isnan(gt)).sum())


@pytest.mark.parametrize("name", [*SCALE, "motorcycle"])
def test_depth_accuracy_and_confidence_ranking(corpus, name):
    left, right, gt = _motorcycle(corpus) if name == "motorcycle" else _pair(corpus, name)
    n = int(np.ceil((np.nanmax(gt) + 8) / 16) * 16)
    cfg = StereoConfig()
    d_left, d_right = disparities(left, right, n, cfg)
    ours, density = _bad2(d_left, gt)
    bare, bare_density = _bad2(_bare_sgbm(left, right, n), gt)
    print(f"{name}: bad-2.0 ours {ours:.4f} (density {density:.2f}), bare SGBM {bare:.4f} ({bare_density:.2f})")
    assert ours <= bare + 1e-9, (ours, bare)

    conf = confidence(left, right, d_left, d_right)
    assert conf.dtype == np.uint8 and conf.min() >= 1 and conf.max() <= 100
    assert np.all(conf[np.isnan(d_left)] == 100), "no disparity → least trustworthy"
    given = ~np.isnan(d_left) & ~np.isnan(gt)
    wrong = np.abs(d_left[given] - gt[given]) > 2.0
    ours_auc = auc(conf[given].astype(np.float64), wrong)
    lr_auc = auc(np.nan_to_num(lr_difference(d_left, d_right, -1)[given], nan=1.0), wrong)
    print(f"{name}: confidence AUC {ours_auc:.3f} (plain LR check {lr_auc:.3f})")
    assert ours_auc >= 0.8 and ours_auc > lr_auc


@pytest.mark.parametrize("name", ["cones", "teddy", "motorcycle"])
def test_confidence_without_right_matching_and_warped_right_disparity(corpus, name):
    """The default (right_depth = warp): one SGBM; confidence still ≥ 0.8 AUC; the warped right disparity
    agrees with the right view's ground truth where both exist (Middlebury ships disp6 for the right view)."""
    from piv3etl.derive.stereo import left_disparity, warp_to_right

    left, right, gt = _motorcycle(corpus) if name == "motorcycle" else _pair(corpus, name)
    n = int(np.ceil((np.nanmax(gt) + 8) / 16) * 16)
    d_left = left_disparity(left, right, n, StereoConfig())
    conf = confidence(left, right, d_left, None)
    given = ~np.isnan(d_left) & ~np.isnan(gt)
    assert auc(conf[given].astype(np.float64), np.abs(d_left[given] - gt[given]) > 2.0) >= 0.8
    if name != "motorcycle":
        gt_right = (
            cv2.imread(str(corpus / "stereo" / "middlebury" / name / "disp6.png"), cv2.IMREAD_GRAYSCALE).astype(
                np.float32
            )
            / SCALE[name]
        )
        gt_right[gt_right == 0] = np.nan
        d_right = warp_to_right(d_left)
        both = ~np.isnan(d_right) & ~np.isnan(gt_right)
        assert both.mean() > 0.6
        assert np.mean(np.abs(d_right[both] - gt_right[both]) > 2.0) < 0.1
