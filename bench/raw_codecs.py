"""Lossless codecs for a raw photo's two stored arrays, by CPU and bytes: the store's default against the others it
can be set to, on the same full-resolution synthetic DNGs as ``bench/raw_ingest.py``, or on the raws given (e.g. the
shared corpus's real DNGs, whose noise and content a synthetic scene only imitates).

    python bench/raw_codecs.py [--files 8] [--repeat 2] [--small] [DNG ...]

Each file is developed once (LibRaw, the store's parameters); then the mosaic (uint16) and the developed image
(8-bit RGB) are encoded into the bytes the store would write (its own shard encoder, its chunk layout, the codecs
``piv3etl.store.chunking.array_codecs`` picks for each ``StoreConfig`` below), each candidate in turn, best of
``--repeat``. CPU is the process's user + system time on one thread (OMP, Blosc and zarr's pool at 1, as in a
worker of a 2-worker run), so it does not depend on what else this shared machine runs. The bare loop's CPU per
file (``rawpy.postprocess``, same files, same run) puts each codec's cost in the units of issue 18's goal.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from raw_ingest import _subprocess, bare_loop, make_inputs  # noqa: E402  (bench/ is not a package)

# (array, label, StoreConfig overrides); the first of each array is the store's default.
CANDIDATES = [
    ("mosaic", "Blosc zstd-1, bit-shuffle (default)", {}),
    ("mosaic", "Blosc lz4-1, bit-shuffle", {"codec": "lz4", "clevel": 1}),
    ("mosaic", "Blosc lz4-5, bit-shuffle", {"codec": "lz4", "clevel": 5}),
    ("mosaic", "Blosc zstd-1, byte-shuffle", {"shuffle": "shuffle"}),
    ("mosaic", "Blosc zstd-3, bit-shuffle", {"clevel": 3}),
    ("image", "JPEG-XL lossless, effort 1 (default)", {}),
    ("image", "JPEG-XL lossless, effort 2", {"jpegxl_effort": 2}),
    ("image", "Zstandard 1", {"rgb_codec": "blosc"}),
    ("image", "Blosc lz4-1", {"rgb_codec": "blosc", "codec": "lz4", "clevel": 1}),
]

ENCODE = r"""
import dataclasses, json, sys, time
import numpy as np, rawpy
from _stored_bytes import encode_as_stored
from piv3etl.config import IngestConfig
from piv3etl.decode.raw import develop_params, postprocess_kwargs
cfg = IngestConfig()
kw = postprocess_kwargs(develop_params(cfg.raw))
files = json.loads(sys.argv[1])
CANDIDATES, REPEAT = json.loads(sys.argv[2])
out = []
for f in files:
    with rawpy.imread(f) as raw:
        arrays = {"mosaic": np.array(raw.raw_image_visible), "image": raw.postprocess(**kw)}
    for name, label, overrides in CANDIDATES:
        arr = arrays[name]
        store_cfg = dataclasses.replace(cfg.store, **overrides)
        best = float("inf")
        for _ in range(REPEAT):
            c = time.process_time()
            stored = encode_as_stored(arr, store_cfg)
            best = min(best, time.process_time() - c)
        out.append({"file": f, "array": name, "label": label, "cpu": best, "stored": stored, "raw": arr.nbytes})
print(json.dumps(out))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=2, help="encodes per candidate and file; the best counts")
    ap.add_argument("--small", action="store_true", help="2 files of 1/10 size, once each (smoke run, not the figure)")
    ap.add_argument("dngs", nargs="*", type=Path, help="raws to use instead of the synthetic ones")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "piv3etl-bench-raw")
    args = ap.parse_args()
    if args.small:
        args.files, args.repeat = 2, 1
    root = args.workdir / ("inputs-codecs-small" if args.small else "inputs")  # not raw_ingest.py's small set
    files = args.dngs or make_inputs(root, args.files, small=args.small)
    _, bare_cpu, _ = bare_loop(files, threads=1)
    bare_per_file = bare_cpu / len(files)
    rows = json.loads(_subprocess(ENCODE, files, 1, json.dumps([CANDIDATES, args.repeat])))

    kind = "given" if args.dngs else "synthetic"
    print(f"{len(files)} raws ({kind}); bare rawpy loop, 1 thread: {bare_per_file:.3f} s CPU per file")
    print(
        f"\n{'array':7s} {'codec':38s} {'CPU s/file':>10s} {'vs bare':>8s} {'stored MB/file':>15s} {'ratio':>7s} "
        f"{'CPU, bytes vs the default':>26s}"
    )
    default: dict[str, tuple[float, float]] = {}
    for array, label, _ in CANDIDATES:
        mine = [r for r in rows if r["array"] == array and r["label"] == label]
        cpu = sum(r["cpu"] for r in mine) / len(mine)
        stored = sum(r["stored"] for r in mine) / len(mine)
        ratio = sum(r["raw"] for r in mine) / sum(r["stored"] for r in mine)
        base_cpu, base_stored = default.setdefault(array, (cpu, stored))  # the first of each array
        print(
            f"{array:7s} {label:38s} {cpu:10.3f} {cpu / bare_per_file:7.1%} {stored / 1e6:15.2f} {ratio:5.2f}:1 "
            f"{cpu / base_cpu:17.2f}×, {stored / base_stored:.3f}×"
        )


if __name__ == "__main__":
    main()
