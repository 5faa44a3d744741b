"""Registration accuracy and time per pair, ours against bare OpenCV, in one run:

    python bench/register.py [--seed 0] [--large]

The sweep of ``tests/registration_sweep.py``: real photos (the shared corpus's developed DNGs, a TUM frame, a
Middlebury view, scikit-image's photos; ``--large`` adds the 4128-px Blackmagic DNG) re-rendered as a second
camera through known homographies, scale 0.5–2× both ways, rotation, perspective, JPEG 60–95, noise σ 1–8, a gain
per channel. Each pair is registered by

- ours: ``register_pair`` (SIFT at analysis size, MAGSAC++, least squares, colour-matched ECC kept only when the
  split-half check says it is surer, overlap, photometric agreement, residual-parallax flow);
- bare: SIFT on both full-resolution images + ratio test + ``findHomography(USAC_MAGSAC, 1.0)``.

Prints the corner error per scale (median and max; A's four corners and centre against the truth), wall and CPU
seconds of both and their ratios, how the quality score ranks the true error, then the cost of patch pairs
generated on the fly against warping whole images once.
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
from tests.conftest import CORPUS  # noqa: E402
from tests.registration_sweep import SCALES, photos, run_sweep, score_agreement, table_by_scale  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--large", action="store_true", help="add the 4128 × 2176 Blackmagic DNG (slow)")
    ap.add_argument("--small", action="store_true", help="a tiny smoke run (the test suite runs it), not the figure")
    args = ap.parse_args()
    images = photos()
    if args.small:  # the photo the patch-pair table below uses
        images = {"astronaut": images["astronaut"]}
    if args.large and (CORPUS / "dng" / "Blackmagic.dng").is_file():
        import rawpy

        with rawpy.imread(str(CORPUS / "dng" / "Blackmagic.dng")) as raw:
            images["blackmagic"] = raw.postprocess(output_bps=8)
    results = run_sweep(args.seed, images=images, scales=(0.7, 1.5) if args.small else SCALES)
    sizes = ", ".join(f"{k} {v.shape[1]}×{v.shape[0]}" for k, v in images.items())
    print(f"{len(results)} pairs from {len(images)} photos: {sizes}")
    print(table_by_scale(results))
    ours = np.array([r.seconds for r in results])
    bare = np.array([r.bare_seconds for r in results])
    print(
        f"ours: {ours[:, 0].sum():.1f} s wall, {ours[:, 1].sum():.1f} s CPU; bare: {bare[:, 0].sum():.1f} s wall, "
        f"{bare[:, 1].sum():.1f} s CPU; ours/bare {ours[:, 0].sum() / bare[:, 0].sum():.2f}× wall, "
        f"{ours[:, 1].sum() / bare[:, 1].sum():.2f}× CPU"
    )
    ratio = np.array([r.error / r.bare_error for r in results])
    print(
        f"ours/bare corner error per pair: median {np.median(ratio):.2f}, max {ratio.max():.2f}; "
        f"statuses {dict(zip(*np.unique([r.ours.status for r in results], return_counts=True)))}"
    )
    print("quality score vs true error: " + ", ".join(f"{k} {v:.3f}" for k, v in score_agreement(results).items()))
    print("| photo | scale | JPEG | noise | status | ours px | uncertainty px | bare px | ours s | bare s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(
            f"| {r.photo} | {r.scale:g} | {r.quality} | {r.noise:.1f} | {r.ours.status} | {r.error:.3f} | "
            f"{r.ours.uncertainty_px or float('nan'):.3f} | {r.bare_error:.3f} | {r.seconds[0]:.2f} | "
            f"{r.bare_seconds[0]:.2f} |"
        )
    patches(images["astronaut"])


def patches(a: np.ndarray) -> None:
    import shutil
    import tempfile
    from datetime import datetime

    from piv3etl.register.pairs import PatchPairs
    from piv3etl.register.run import register_in_process
    from piv3etl.sample.views import second_view
    from tests.known_store import KnownImage, build_store

    a = cv2.resize(a, (1600, 1600), interpolation=cv2.INTER_CUBIC)
    b, _ = second_view(a, 1.2)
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
        print(
            f"patch pairs on the fly: {per_patch * 1000:.1f} ms per 256² pair ({len(ds)} pairs); warping both "
            f"whole images once: {whole * 1000:.0f} ms ({whole / max(len(ds), 1) * 1000:.1f} ms per pair), "
            "plus storing them"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
