"""Stereo geometry and depth on synthetic scenes with exact ground truth: rectification round trip through
distortion and rotation, depth from a rendered layered scene, validity codes, confidence range."""

import cv2
import numpy as np
import pytest

from piv3etl.config import StereoConfig
from piv3etl.decode.zed_calib import CalibrationError, Intrinsics, StereoCalibration
from piv3etl.derive.stereo import (
    NO_MATCH,
    TOO_FAR,
    TOO_NEAR,
    VALID,
    compute_depth,
    depth_mm,
    num_disparities_for,
    rectification,
    rectify_pair,
)
from piv3etl.sample.stereo import make_spec, render_pair

CALIB = StereoCalibration(
    "HD",
    1280,
    720,
    Intrinsics(700.4, 700.1, 652.3, 361.8, -0.17, 0.027, 0.0004, -0.0002, 0.0),
    Intrinsics(699.2, 699.6, 640.9, 355.2, -0.168, 0.026, -0.0003, 0.0001, 0.0),
    baseline_mm=119.997,
    ty_mm=0.35,
    tz_mm=-0.6,
    rotation=(-0.0012, 0.0078, -0.0006),
)


def test_rectification_round_trip_puts_matches_on_one_row_at_the_right_disparity():
    rect = rectification(CALIB)
    assert abs(rect.baseline_mm - np.linalg.norm(CALIB.T)) < 1e-6
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1500, 1500, 400), rng.uniform(-800, 800, 400), rng.uniform(800, 12000, 400)])
    left, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), CALIB.left.matrix, CALIB.left.distortion)
    rvec = np.asarray(CALIB.rotation)
    right, _ = cv2.projectPoints(points, rvec, CALIB.T, CALIB.right.matrix, CALIB.right.distortion)
    inside = (
        (left[:, 0, 0] > 0)
        & (left[:, 0, 0] < 1280)
        & (right[:, 0, 0] > 0)
        & (right[:, 0, 0] < 1280)
        & (np.abs(left[:, 0, 1] - 360) < 360)
    )
    exact = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)  # invert the distortion fully
    # OpenCV 4 takes the iteration criteria through undistortPointsIter
    rl = cv2.undistortPointsIter(left[inside], CALIB.left.matrix, CALIB.left.distortion, rect.R1, rect.P1, exact)[:, 0]
    rr = cv2.undistortPointsIter(right[inside], CALIB.right.matrix, CALIB.right.distortion, rect.R2, rect.P2, exact)[
        :, 0
    ]
    assert np.max(np.abs(rl[:, 1] - rr[:, 1])) < 0.01, "epipolar lines are image rows"
    z_rect = (rect.R1 @ points[inside].T)[2]
    expected = rect.focal_px * rect.baseline_mm / z_rect
    assert np.max(np.abs((rl[:, 0] - rr[:, 0]) - expected)) < 0.01, "disparity = f·B/Z"


def test_depth_of_a_rendered_scene():
    f, b = 700.0, 120.0
    spec = make_spec(5, size=(640, 360), focal_px=f, baseline_mm=b)
    left, right, truth = render_pair(spec)
    res = compute_depth(left, right, f, b, StereoConfig())
    assert res.depth_left.dtype == np.uint16 and res.confidence.dtype == np.uint8
    valid = res.depth_left > 0
    matchable = np.zeros_like(valid)
    matchable[:, res.num_disparities :] = True  # left of this no right-image pixel can match
    assert valid[matchable].mean() > 0.8, valid[matchable].mean()
    rel = np.abs(res.depth_left[valid] - truth[valid]) / truth[valid]
    print(f"synthetic layered scene: median |rel. error| {np.median(rel):.4f}, valid {valid.mean():.2f}")
    # SGBM's sub-pixel step is biased towards whole pixels (~0.3 px here, 17–34 px disparities): 1–2 %
    assert np.median(rel) < 0.02
    assert np.all((res.validity_left == VALID) == valid), "0 depth ⇔ a validity code saying why"
    nearest = truth == min(layer["depth_mm"] for layer in spec["layers"])
    assert np.median(res.depth_left[nearest & valid]) == pytest.approx(truth[nearest][0], rel=0.02)
    matched = compute_depth(left, right, f, b, StereoConfig(right_depth="match"))
    both = (matched.depth_right > 0) & (res.depth_right > 0)
    assert np.median(np.abs(matched.depth_right[both].astype(float) - res.depth_right[both])) == 0, (
        "warped and matched right depth agree"
    )
    matchable_right = np.zeros_like(valid)
    matchable_right[:, res.num_disparities : -64] = True  # seen by the left camera's matchable part
    assert res.depth_right.dtype == np.uint16 and (res.depth_right > 0)[matchable_right].mean() > 0.8


def test_depth_range_and_validity_codes():
    cfg = StereoConfig()
    d = np.array([[np.nan, 0.0, 200.0, 84.0, 2.0]], np.float32)  # f·B = 84000: 420 mm, 1 m, 42 m
    depth, validity = depth_mm(d, 700.0, 120.0, cfg)
    assert validity.tolist() == [[NO_MATCH, NO_MATCH, TOO_NEAR, VALID, TOO_FAR]]
    assert depth.tolist() == [[0, 0, 0, 1000, 0]]
    assert num_disparities_for(1400.0, 120.0, cfg) == 320, "capped"
    assert num_disparities_for(700.0, 120.0, cfg) == 176, "reaches 0.5 m: 700·120/500 = 168 → 176"


def test_bad_pairs_get_clear_errors():
    rect = rectification(CALIB)
    with pytest.raises(CalibrationError, match="calibration is for 1280×720"):
        rectify_pair(np.zeros((376, 672, 3), np.uint8), np.zeros((376, 672, 3), np.uint8), rect)
    with pytest.raises(CalibrationError, match="differ in size"):
        compute_depth(np.zeros((100, 200, 3), np.uint8), np.zeros((100, 201, 3), np.uint8), 700, 120, StereoConfig())
    with pytest.raises(Exception, match="odd"):
        StereoConfig(block_size=4)
