"""Export throughput of one 1080p ZED recording to nerfstudio and LeRobot, against the bare work, in one run:

    python bench/export.py [--width 1920 --height 1080] [--repeat N] [--small]

The store: the sample capture's one video set ingested, then its frames arrays (ZED left, right, depth and the
Canon and P20 clips) rewritten at WIDTH×HEIGHT — each sample frame upscaled (smooth content, like a real
recording) — with the same codecs, shard length and 480×360 tiles. The rows stay the ingest's (240 ZED frames,
8 s); the exporters read the arrays' shapes, and scale the rectified intrinsics to them, as for a store ingested
at that size. The P20 is written at the same size (the rig's 4K would only make both sides slower alike).

- nerfstudio, ours: ``export_nerfstudio`` (left and right eyes, depth, right depth re-projected, transforms.json);
  bare: the same arrays read shard by shard and the same PNGs written with ``cv2.imwrite`` on 2 threads, as ours
  writes them (no re-projection: the right depth PNG is the left's);
- LeRobot, ours: ``export_lerobot`` (4 MP4s, depth PNGs into the data parquet, stats, metadata);
  bare: the same frames read and encoded with PyAV (libx264, crf 15, g 2, yuv420p) and the depth PNGs encoded.

Each runs in a fresh process (wall, CPU seconds with its children, peak RSS; bench/_measure.py) started from a
small parent (the store is built in a child of its own: a forked child's peak RSS starts at its parent's), bare
before ours,
``--repeat`` times; the ratio is bare / ours (goal ≥ 0.85). RSS flatness: nerfstudio with ``--every 4`` (a quarter
of the frames) against all of them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _measure import run_child  # noqa: E402

ENV = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "2"}

NERFSTUDIO = r"""
import sys
from piv3etl.export.nerfstudio import NerfstudioOptions, export_nerfstudio
r = export_nerfstudio(sys.argv[1], sys.argv[2], options=NerfstudioOptions(every=int(sys.argv[3])))
print(sum(r.written.values()))
"""

LEROBOT = r"""
import sys
from piv3etl.export.lerobot import export_lerobot
r = export_lerobot(sys.argv[1], sys.argv[2])
print(r.files)
"""

BARE_PNG = r"""
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
import cv2, numpy as np, zarr
from piv3etl.data.selection import StoreSelection, frames_in_order
sel = StoreSelection(sys.argv[1]); rec = sel.zed_recording("set01"); out = Path(sys.argv[2]); out.mkdir()
every = int(sys.argv[3])
kept = [f for f in rec.frames if rec.poses.get(f["frame_index"]) is not None][::every]
idx = [f["array_index"] for f in kept]
arrays = (("l", rec.left), ("r", rec.right), ("d", rec.depth))
streams = {k: frames_in_order(sel.store.open_array(p), idx) for k, p in arrays}
params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
with ThreadPoolExecutor(2) as pool:
    pending = []
    for n in range(len(idx)):
        l, r, d = (next(streams[k])[1] for k in "lrd")
        for name, img in (("l", l[..., ::-1]), ("r", r[..., ::-1]), ("dl", d), ("dr", d)):
            pending.append(pool.submit(cv2.imwrite, str(out / f"{name}{n:06d}.png"), np.ascontiguousarray(img), params))
        if len(pending) > 48:
            [f.result() for f in pending[:24]]; pending = pending[24:]
    [f.result() for f in pending]
print(len(idx))
"""

BARE_MP4 = r"""
import sys
from fractions import Fraction
import av, cv2, numpy as np
from piv3etl.data.selection import StoreSelection, frames_in_order
sel = StoreSelection(sys.argv[1]); vs = sel.video_set("set01"); out = sys.argv[2]
n = 0
for key, (cam, name) in (("canon", ("canon", "frames")), ("p20", ("p20", "frames")),
                         ("zl", ("zed", "frames")), ("zr", ("zed", "right"))):
    t = vs.tracks[cam]
    path = t.array if name == "frames" else t.array.rsplit("/", 1)[0] + "/right"
    arr = sel.store.open_array(path)
    with av.open(f"{out}-{key}.mp4", "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=30); s.width, s.height = arr.shape[2], arr.shape[1]
        s.pix_fmt = "yuv420p"; s.time_base = Fraction(1, 30); s.options = {"crf": "15", "g": "2"}
        for i, (_, rgb) in enumerate(frames_in_order(arr, [r["array_index"] for r in t.rows()])):
            f = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24"); f.pts = i
            c.mux(s.encode(f)); n += 1
        c.mux(s.encode(None))
depth = sel.store.open_array(vs.tracks["zed"].array.rsplit("/", 1)[0] + "/depth")
for _, d in frames_in_order(depth, [r["array_index"] for r in vs.tracks["zed"].rows()]):
    cv2.imencode(".png", d, [cv2.IMWRITE_PNG_COMPRESSION, 1])
print(n)
"""


def build_store(root: Path, width: int, height: int) -> Path:
    import cv2
    import numpy as np
    import zarr

    from piv3etl.config import IngestConfig
    from piv3etl.data.selection import StoreSelection
    from piv3etl.ingest.run import ingest_in_process
    from piv3etl.sample import make_sample

    make_sample(root / "capture", scenes=1, seed=3, video_sets=1, zed_pairs=0)
    store = root / "store"
    no_limits = IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}})
    ingest_in_process(root / "capture", store, no_limits)
    sel = StoreSelection(store)
    vs, rec = sel.video_set("set01"), sel.zed_recording("set01")
    group = rec.left.rsplit("/", 1)[0]
    paths = [vs.tracks["canon"].array, vs.tracks["p20"].array, rec.left, f"{group}/right", f"{group}/depth"]
    for path in paths:
        old = sel.store.open_array(path)
        data = np.asarray(old[...])
        interp = cv2.INTER_NEAREST if data.dtype == np.uint16 else cv2.INTER_CUBIC
        big = np.stack([cv2.resize(f, (width, height), interpolation=interp) for f in data])
        shard = old.shards[0] if old.shards else old.chunks[0]
        tile = (1, min(360, height), min(480, width), *big.shape[3:])
        new = zarr.create_array(
            store=str(store / "data.zarr" / path),
            shape=big.shape,
            dtype=big.dtype,
            chunks=tile,
            shards=(shard, height, width, *big.shape[3:]),
            compressors=old.compressors,
            filters=old.filters,
            serializer=old.serializer,
            attributes=dict(old.attrs),
            overwrite=True,
        )
        new[...] = big
    return store


def measure(code: str, args: list[str]) -> dict[str, float]:
    run = run_child([sys.executable, "-c", code, *args], env=ENV)
    return {"wall_s": run.wall_s, "cpu_s": run.cpu_s, "rss_mib": run.peak_rss_mib}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--small", action="store_true", help="smoke mode: 320×180 frames")
    parser.add_argument("--build-store", type=Path, help=argparse.SUPPRESS)  # the child that makes the store
    args = parser.parse_args()
    if args.small:
        args.width, args.height = 320, 180
    if args.build_store:
        build_store(args.build_store, args.width, args.height)
        return
    with tempfile.TemporaryDirectory(prefix="bench-export-") as tmp:
        root = Path(tmp)
        # In a child: Linux starts a forked child's peak RSS at its parent's, so this process must stay small.
        size = ["--width", str(args.width), "--height", str(args.height)]
        run_child([sys.executable, __file__, "--build-store", str(root), *size], env=ENV)
        store = str(root / "store")
        results: dict[str, list[dict[str, float]]] = {}
        for r in range(args.repeat):
            for name, code, extra in (
                ("nerfstudio bare", BARE_PNG, ["1"]),
                ("nerfstudio ours", NERFSTUDIO, ["1"]),
                ("nerfstudio ours, every 4", NERFSTUDIO, ["4"]),
                ("lerobot bare", BARE_MP4, []),
                ("lerobot ours", LEROBOT, []),
            ):
                out = root / f"out-{r}-{name.replace(' ', '_').replace(',', '')}"
                results.setdefault(name, []).append(measure(code, [store, str(out), *extra]))
                shutil.rmtree(out, ignore_errors=True)
        best = {k: min(v, key=lambda m: m["wall_s"]) for k, v in results.items()}
        print(f"store: 240 ZED frames at {args.width}×{args.height} (left, right, depth) + Canon, P20 clips")
        print(f"{'run':28} {'wall s':>8} {'CPU s':>8} {'peak RSS MiB':>13}")
        for k, m in best.items():
            print(f"{k:28} {m['wall_s']:8.2f} {m['cpu_s']:8.2f} {m['rss_mib']:13.0f}")
        for layout in ("nerfstudio", "lerobot"):
            bare, ours = best[f"{layout} bare"], best[f"{layout} ours"]
            wall, cpu = bare["wall_s"] / ours["wall_s"], bare["cpu_s"] / ours["cpu_s"]
            print(f"{layout}: bare/ours wall {wall:.2f}×, CPU {cpu:.2f}× (goal ≥ 0.85×)")
        quarter, full = best["nerfstudio ours, every 4"], best["nerfstudio ours"]
        print(f"nerfstudio peak RSS, ¼ of the frames vs all: {quarter['rss_mib']:.0f} vs {full['rss_mib']:.0f} MiB")
        print(json.dumps(best))


if __name__ == "__main__":
    main()
