"""Registration time per pair, in one run:

    python bench/register.py [--size 1600] [--pairs 10]

- ours: ``register_pair`` (SIFT at analysis size, ratio test, MAGSAC++, ECC refinement, overlap, photometric
  agreement and residual-parallax flow);
- bare: ``SIFT.detectAndCompute`` on both + ``BFMatcher.knnMatch`` + ratio test + ``findHomography(RANSAC)``, as
  a notebook would do it, on the same images.

Images: scikit-image's real photos scaled to ``--size`` on the long side, warped by random homographies with
colour changes, noise and JPEG. Prints the time of each, the ratio and both corner errors against the truth.

Then the cost of generating aligned patch pairs on the fly (``PatchPairs``: a window read from Zarr and one warp
per 256² patch) against warping the whole image once and slicing (what storing aligned pairs would cost up front).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piv3etl.config import RegisterConfig  # noqa: E402
from piv3etl.register.homography import corners_error, register_pair  # noqa: E402
from piv3etl.sample.views import PHOTOS, other_camera, photo, random_homography  # noqa: E402


def bare(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    sift = cv2.SIFT_create(nfeatures=4000)
    ga, gb = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)
    ka, da = sift.detectAndCompute(ga, None)
    kb, db = sift.detectAndCompute(gb, None)
    good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    H, _ = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
    return H


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=1600)
    ap.add_argument("--pairs", type=int, default=10)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cases = []
    for k in range(args.pairs):
        image = photo(PHOTOS[k % len(PHOTOS)])
        s = args.size / max(image.shape[:2])
        image = cv2.resize(image, (round(image.shape[1] * s), round(image.shape[0] * s)), interpolation=cv2.INTER_CUBIC)
        H = random_homography(image.shape[1], image.shape[0], rng)
        cases.append((image, other_camera(image, H, rng), H))
    cfg = RegisterConfig(analysis_px=args.size * 2, ecc_px=args.size * 2)  # full resolution for both paths
    ours_t, bare_t, ours_e, bare_e = [], [], [], []
    for a, b, H in cases:  # interleaved, so drift of the machine hits both
        t0 = time.perf_counter()
        reg = register_pair(a, b, cfg)
        ours_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        Hb = bare(a, b)
        bare_t.append(time.perf_counter() - t0)
        w, h = a.shape[1], a.shape[0]
        ours_e += list(corners_error(reg.H, H, w, h)) if reg.H is not None else [np.inf] * 4
        bare_e += list(corners_error(Hb, H, w, h)) if Hb is not None else [np.inf] * 4
    print(f"{args.pairs} pairs, long side {args.size} px")
    print(f"ours: {np.median(ours_t):.2f} s per pair (median), corner error median {np.median(ours_e):.3f} px, "
          f"95th pct {np.percentile(ours_e, 95):.3f} px")
    print(f"bare: {np.median(bare_t):.2f} s per pair (median), corner error median {np.median(bare_e):.3f} px, "
          f"95th pct {np.percentile(bare_e, 95):.3f} px")
    print(f"time ours/bare: {np.median(ours_t) / np.median(bare_t):.2f}×")
    patches(cases[0])


def patches(case) -> None:
    import shutil
    import tempfile
    from datetime import datetime

    from piv3etl.register.pairs import PatchPairs
    from piv3etl.register.run import register_in_process
    from tests.known_store import KnownImage, build_store

    a, b, _ = case
    work = Path(tempfile.mkdtemp(prefix="piv3etl-bench-register-"))
    try:
        when = datetime(2019, 7, 12, 10)
        build_store(work / "store", [KnownImage("000001", "p20", a, when), KnownImage("000001", "canon", b, when)])
        register_in_process(work / "store", RegisterConfig(pairs=(("p20", "canon"),)))
        ds = PatchPairs(work / "store", "p20", "canon", patch=256, min_status="weak", exclude_parallax=False)
        t0 = time.perf_counter()
        for i in range(len(ds)):
            ds[i]
        per_patch = (time.perf_counter() - t0) / max(len(ds), 1)
        g = ds.pairs[0]
        S = np.diag([g.frame_scale, g.frame_scale, 1.0])
        t0 = time.perf_counter()
        size = (round(b.shape[1] * g.frame_scale), round(b.shape[0] * g.frame_scale))
        cv2.warpPerspective(a, S @ g.H, size)
        cv2.warpPerspective(b, S, size)
        whole = time.perf_counter() - t0
        print(f"patch pairs on the fly: {per_patch * 1000:.1f} ms per 256² pair ({len(ds)} pairs); warping both "
              f"whole images once: {whole * 1000:.0f} ms ({whole / max(len(ds), 1) * 1000:.1f} ms per pair), "
              "plus storing them")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
