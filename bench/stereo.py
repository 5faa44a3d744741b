"""Stereo depth throughput on 1920×1080 pairs, in one run:

    python bench/stereo.py [--frames 5] [--right-depth warp|match]

- ours: ``rectify_pair`` + ``compute_depth`` (SGBM, left and right depth in uint16 mm with validity codes,
  confidence 1–100);
- bare: ``cv2.remap`` of both eyes with the same maps + ``StereoSGBM.compute`` with the same parameters.

Goal from the issue: ours ≥ 0.9× bare, confidence included. Pairs are rendered (textured planes at 1–6 m, seen
through a ZED FHD calibration's geometry), so the run needs no data.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piv3etl.config import StereoConfig  # noqa: E402
from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration  # noqa: E402
from piv3etl.derive.stereo import compute_depth, num_disparities_for, rectification, rectify_pair, sgbm_matcher  # noqa: E402

FHD = StereoCalibration(
    "FHD",
    1920,
    1080,
    Intrinsics(1060.0, 1060.0, 960.0, 540.0),
    Intrinsics(1060.0, 1060.0, 960.0, 540.0),
    120.0,
    0.0,
    0.0,
    (0.0, 0.0, 0.0),
)


def pair(seed: int, f: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    w, h = 1920, 1080
    texture = cv2.GaussianBlur(rng.integers(0, 256, (h, w + 400, 3)).astype(np.uint8), (5, 5), 0)
    depth = np.full((h, w), 6000.0)
    for _ in range(6):  # boxes at 1–5 m
        x0, y0 = rng.integers(0, w - 400), rng.integers(0, h - 300)
        depth[y0 : y0 + 300, x0 : x0 + 400] = rng.uniform(1000, 5000)
    disparity = f * b / depth
    xs = np.arange(w, dtype=np.float32)[None, :] + disparity.astype(np.float32)
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    left = cv2.remap(texture, xs + 200, ys, cv2.INTER_LINEAR)  # left(x) shows texture(x + d): right(x) = tex(x)
    right = texture[:, 200 : 200 + w].copy()
    return left, right


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--right-depth", default="warp", choices=("warp", "match"))
    ap.add_argument("--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure")
    args = ap.parse_args()
    if args.small:
        args.frames = 1
    cfg = StereoConfig(right_depth=args.right_depth)
    rect = rectification(FHD)
    n = num_disparities_for(rect.focal_px, rect.baseline_mm, cfg)
    pairs = [pair(i, rect.focal_px, rect.baseline_mm) for i in range(args.frames)]
    matcher = sgbm_matcher(n, cfg, 3)  # the same parameters, built once as a bare user would

    def bare() -> float:
        t = time.perf_counter()
        for left, right in pairs:
            l_rect = cv2.remap(left, *rect.left_maps, cv2.INTER_LINEAR)
            r_rect = cv2.remap(right, *rect.right_maps, cv2.INTER_LINEAR)
            matcher.compute(l_rect, r_rect)
        return time.perf_counter() - t

    def ours() -> float:
        t = time.perf_counter()
        for left, right in pairs:
            res = compute_depth(*rectify_pair(left, right, rect), rect.focal_px, rect.baseline_mm, cfg)
            assert res.depth_left.dtype == np.uint16 and res.confidence.max() <= 100
        return time.perf_counter() - t

    b, o = min(bare() for _ in range(2)), min(ours() for _ in range(2))
    print(
        f"{args.frames} pairs of 1920×1080, {n} disparities (0.5 m at f={rect.focal_px:.0f} px, "
        f"B={rect.baseline_mm:.0f} mm), mode {cfg.mode}, right depth by {cfg.right_depth}"
    )
    print(f"bare remap + StereoSGBM.compute: {b / args.frames:.2f} s/pair")
    print(f"ours (remap, SGBM, left+right depth mm, validity, confidence): {o / args.frames:.2f} s/pair")
    print(f"ours vs bare: {b / o:.2f}× (goal ≥ 0.9)")


if __name__ == "__main__":
    main()
