"""The JPEG-XL chunk codec: lossless and visually lossless round trips, read back by plain zarr in a fresh
process (the codec is found through its entry point), chosen in config, recorded in the manifest, verified."""

import json
import subprocess
import sys

import numpy as np
import pytest
import zarr

from piv3etl.config import IngestConfig, StoreConfig
from piv3etl.errors import ConfigError
from piv3etl.ingest.run import ingest_in_process
from piv3etl.sample.rig import Rig
from piv3etl.store.chunking import array_codecs
from piv3etl.store.codecs import JpegXLCodec
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store


def _frames(n=4, size=(320, 180)):
    rig = Rig.make(7, duration_s=4)
    return np.stack([rig.view(1 + i / 30, size) for i in range(n)])


def _write(path, frames, codec):
    a = zarr.create_array(
        store=str(path),
        shape=frames.shape,
        dtype=np.uint8,
        chunks=(1, *frames.shape[1:]),
        shards=frames.shape,
        serializer=codec,
        compressors=None,
        fill_value=0,
    )
    a[:] = frames
    return a


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255**2 / mse)


def test_lossless_and_visually_lossless_round_trips(tmp_path):
    frames = _frames()
    exact = _write(tmp_path / "lossless", frames, JpegXLCodec(distance=0.0, effort=1))
    assert np.array_equal(exact[:], frames)
    near = _write(tmp_path / "visually", frames, JpegXLCodec(distance=1.0))
    assert _psnr(near[:], frames) > 40.0
    size = sum(f.stat().st_size for f in (tmp_path / "visually").rglob("c/*") if f.is_file())
    assert size < frames.nbytes / 10, "visually lossless is at least 10× smaller than raw frames"


def test_plain_zarr_reads_it_in_a_fresh_process(tmp_path):
    frames = _frames(2)
    arr = _write(tmp_path / "a", frames, JpegXLCodec(distance=1.0))
    expected = arr[:]
    script = (
        "import json, sys, numpy as np, zarr\n"
        "a = zarr.open_array(sys.argv[1], mode='r')\n"
        "v = a[:]\n"
        "print(json.dumps({'sum': int(v.astype(np.int64).sum()), 'shape': list(v.shape)}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "a")], capture_output=True, text=True, check=True, cwd=tmp_path
    )
    got = json.loads(out.stdout)
    assert got["shape"] == list(frames.shape) and got["sum"] == int(expected.astype(np.int64).sum())
    assert '"piv3etl.jpegxl"' in (tmp_path / "a" / "zarr.json").read_text()


def test_codec_choice_applies_to_8_bit_rgb_only():
    cfg = StoreConfig(rgb_codec="jpegxl")
    assert array_codecs(np.uint8, (10, 1080, 1920, 3), cfg).lossy
    assert not array_codecs(np.uint16, (4480, 6720), cfg).lossy, "mosaics stay lossless"
    assert not array_codecs(np.uint16, (100, 100, 3), cfg).lossy, "linear16 stays lossless"
    assert not array_codecs(np.uint8, (100, 100, 3), StoreConfig(rgb_codec="jpegxl", jpegxl_distance=0)).lossy
    with pytest.raises(ConfigError):
        StoreConfig(rgb_codec="webp")
    with pytest.raises(ConfigError):
        StoreConfig(rgb_codec="jpegxl", jpegxl_distance=30)
    with pytest.raises(ValueError, match="8-bit"):
        zarr.create_array(
            store={},
            shape=(2, 8, 8, 3),
            dtype=np.uint16,
            chunks=(1, 8, 8, 3),
            serializer=JpegXLCodec(),
            compressors=None,
        )


@pytest.mark.slow
def test_ingest_with_jpegxl_is_recorded_and_verified(sample_capture, tmp_path):
    capture, _ = sample_capture
    store = tmp_path / "store"
    ingest_in_process(capture, store, IngestConfig.from_dict({"store": {"rgb_codec": "jpegxl"}}))
    arrays = {r["kind"]: r for r in Manifests(store / "manifests").read("arrays").to_pylist()}
    assert arrays["frames"]["lossy"] and arrays["frames"]["checksum_of"] == "stored_files"
    assert json.loads(arrays["frames"]["codec"])[0]["name"] == "piv3etl.jpegxl"
    assert not arrays["mosaic"]["lossy"] and arrays["mosaic"]["checksum_of"] == "values"
    report = verify_store(store)
    assert report.ok, report.problems
    shard = next((store / "data.zarr" / arrays["frames"]["path"] / "c").rglob("*"))
    while shard.is_dir():
        shard = next(shard.iterdir())
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    report = verify_store(store)
    assert not report.ok and any(arrays["frames"]["path"] in p for p in report.problems)
