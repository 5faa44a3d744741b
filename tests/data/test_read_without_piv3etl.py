"""A reader with zarr (and imagecodecs) but no piv3etl reads the store's arrays bit for bit: zarr alone the arrays
with zarr's own codecs, and the default JPEG-XL frames through the few lines docs/training.md gives. Run in the
readers' venv (make readers), where piv3etl is not installed, from a directory it cannot be imported from."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zarr

from piv3etl.config import StoreConfig
from piv3etl.data.selection import StoreSelection
from piv3etl.store.zarr_store import ArrayStore
from tests.export.readers import readers_python
from tests.store.test_tiles import frame_array

DOC = Path(__file__).resolve().parents[2] / "docs" / "training.md"
SAVE = """
import sys
import numpy as np
import zarr
out = {}
for i, path in enumerate(sys.argv[3:]):
    out[f"a{i}"] = np.asarray(zarr.open_array(store=sys.argv[1], path=path, mode="r")[...])
np.savez(sys.argv[2], **out)
"""


def doc_reader() -> str:
    """The reader of docs/training.md, up to where it opens the store (its codec and registration)."""
    text = DOC.read_text()
    body = text.split("cat > read_without_piv3etl.py <<'EOF'\n", 1)[1].split("\nEOF\n", 1)[0]
    return body.split("frames = zarr.open_array", 1)[0]


def run(tmp_path: Path, script: str, *args: object) -> subprocess.CompletedProcess:
    python = readers_python()
    path = tmp_path / "reader.py"
    path.write_text(script)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    assert subprocess.run([str(python), "-c", "import piv3etl"], cwd=tmp_path, env=env, capture_output=True).returncode
    return subprocess.run(
        [str(python), str(path), *map(str, args)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def arrays(small_store, tmp_path_factory):
    """(store's data.zarr, {name: (path, values)}): the ZED frames (JPEG-XL), depth (Blosc), confidence, and a
    Canon-sized frame stream written with the portable codec (``store.rgb_codec = "blosc"``) beside them."""
    selection = StoreSelection(small_store)
    rec = selection.zed_recording(selection.sets[0])
    store = ArrayStore(small_store)
    named = {
        "frames (piv3etl.jpegxl)": rec.left,
        "depth (Blosc)": rec.depth,
        "confidence (Zstandard)": rec.confidence,
    }
    values = {name: (path, np.asarray(store.open_array(path)[...])) for name, path in named.items()}
    portable = tmp_path_factory.mktemp("portable") / "data.zarr"
    zarr.open_group(str(portable), mode="w")
    frames = values["frames (piv3etl.jpegxl)"][1][:6]
    frame_array(str(portable / "zstd_frames"), frames, StoreConfig(rgb_codec="blosc", frame_tile_px=64))
    return small_store / "data.zarr", portable, values, frames


def test_zarr_alone_reads_every_array_written_with_zarrs_own_codecs(arrays, tmp_path):
    data, portable, values, frames = arrays
    plain = [values[n][0] for n in ("depth (Blosc)", "confidence (Zstandard)")]
    done = run(tmp_path, SAVE, data, tmp_path / "plain.npz", *plain)
    assert done.returncode == 0, done.stderr[-2000:]
    with np.load(tmp_path / "plain.npz") as got:
        for i, name in enumerate(("depth (Blosc)", "confidence (Zstandard)")):
            assert np.array_equal(got[f"a{i}"], values[name][1]), name
    done = run(tmp_path, SAVE, portable, tmp_path / "zstd.npz", "zstd_frames")
    assert done.returncode == 0, done.stderr[-2000:]
    with np.load(tmp_path / "zstd.npz") as got:
        assert np.array_equal(got["a0"], frames)
    # and, honestly, what it cannot read alone: the default JPEG-XL frames, with an error naming the codec
    done = run(tmp_path, SAVE, data, tmp_path / "x.npz", values["frames (piv3etl.jpegxl)"][0])
    assert done.returncode != 0 and "piv3etl.jpegxl" in done.stderr


def test_the_documented_lines_let_zarr_and_imagecodecs_read_the_jpegxl_frames(arrays, tmp_path):
    data, _, values, _ = arrays
    path, expect = values["frames (piv3etl.jpegxl)"]
    done = run(tmp_path, doc_reader() + SAVE, data, tmp_path / "jxl.npz", path)
    assert done.returncode == 0, done.stderr[-2000:]
    with np.load(tmp_path / "jxl.npz") as got:
        assert got["a0"].dtype == np.uint8 and np.array_equal(got["a0"], expect)
