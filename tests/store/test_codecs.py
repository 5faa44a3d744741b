"""The JPEG-XL chunk codec: lossless and visually lossless round trips, read back by plain zarr in a fresh
process (the codec is found through its entry point), chosen in config, recorded in the manifest, verified."""

import json
import subprocess
import sys
from pathlib import Path

import imagecodecs
import numpy as np
import pytest
import zarr
from zarr.codecs import ZstdCodec

from piv3etl.config import IngestConfig, StoreConfig
from piv3etl.errors import ConfigError
from piv3etl.ingest.run import ingest_in_process
from piv3etl.sample.rig import Rig
from piv3etl.store.chunking import array_codecs
from piv3etl.store.codecs import JpegXLCodec, encode_lossless
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from tests.helpers_video import psnr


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


def test_lossless_and_visually_lossless_round_trips(tmp_path):
    frames = _frames()
    exact = _write(tmp_path / "lossless", frames, JpegXLCodec(distance=0.0, effort=1))
    assert np.array_equal(exact[:], frames)
    near = _write(tmp_path / "visually", frames, JpegXLCodec(distance=1.0))
    assert psnr(near[:], frames) > 40.0
    size = sum(f.stat().st_size for f in (tmp_path / "visually").rglob("c/*") if f.is_file())
    assert size < frames.nbytes / 10, "visually lossless is at least 10× smaller than raw frames"


def _bursts_on_flat_grey(seed, size=256, bursts=400, length=16):
    """A flat, slightly noisy grey image crossed by short horizontal bursts of random colour. Found by search:
    libjxl 0.11.2's effort-1 encoder (imagecodecs') loses bits on a few such images in a hundred (seeds 35, 69,
    71, 76 and 115 of the first 120 here), where its bit writer meets a full 64-bit word (upstream issue 4026)."""
    rng = np.random.default_rng(seed)
    image = (128 + rng.integers(0, 4, (size, size, 3))).astype(np.uint8)
    rows, columns = rng.integers(0, size, bursts), rng.integers(0, size - length, bursts)
    colours = rng.integers(0, 256, (bursts, length, 3), dtype=np.uint8)
    for y, x, colour in zip(rows, columns, colours, strict=True):
        image[y, x : x + length] = colour
    return image


def _bare_imagecodecs_loses(image):
    try:
        encoded = imagecodecs.jpegxl_encode(image, lossless=True, effort=1, numthreads=1)
        back = np.asarray(imagecodecs.jpegxl_decode(encoded)).reshape(image.shape)
    except imagecodecs.JpegxlError:  # the same bug also writes streams that do not decode at all
        return True
    return not np.array_equal(back, image)


def _takes_the_avx2_path():
    cpuinfo = Path("/proc/cpuinfo")
    return cpuinfo.exists() and "avx2" in cpuinfo.read_text().split()


def test_lossless_is_exact_on_the_content_that_breaks_libjxl_0_11_effort_1(tmp_path):
    images = np.stack([_bursts_on_flat_grey(seed) for seed in range(120)])
    stored = _write(tmp_path / "bursts", images, JpegXLCodec(distance=0.0, effort=1))
    back = stored[:]
    assert [i for i in range(len(images)) if not np.array_equal(back[i], images[i])] == []
    broken_bare = [i for i in range(len(images)) if _bare_imagecodecs_loses(images[i])]
    if imagecodecs.jpegxl_version().startswith("0.11") and _takes_the_avx2_path():
        # Without this the test above would prove nothing: the images must be ones the old path gets wrong.
        assert broken_bare, "these images no longer break imagecodecs' libjxl 0.11 at effort 1: find new ones"
    else:
        print(f"imagecodecs' libjxl {imagecodecs.jpegxl_version()} broke {len(broken_bare)} of these images")


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_encode_lossless_takes_every_channel_count_and_any_strides(channels):
    rng = np.random.default_rng(channels)
    image = rng.integers(0, 256, (61, 97, channels), dtype=np.uint8)
    for view in (image, np.asfortranarray(image), image[::-1, ::2]):
        back = np.asarray(imagecodecs.jpegxl_decode(encode_lossless(view, effort=1))).reshape(view.shape)
        assert np.array_equal(back, view)
    with pytest.raises(ValueError, match="uint8 with C in 1, 3, 4"):
        encode_lossless(image.astype(np.uint16), effort=1)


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


def test_without_piv3etls_entry_point_zarr_refuses_a_jpegxl_array_and_names_the_codec(tmp_path):
    """docs/operations.md: a reader outside our code needs the piv3etl package installed for JPEG-XL arrays (its
    entry point registers the codec) and nothing for Zstandard ones. The child hides our entry point from zarr, as
    an environment without piv3etl would."""
    frames = _frames(1)
    _write(tmp_path / "jxl", frames, JpegXLCodec())
    zstd = zarr.create_array(store=str(tmp_path / "zstd"), shape=frames.shape, dtype=np.uint8, compressors=ZstdCodec())
    zstd[:] = frames
    script = (
        "import importlib.metadata as md, sys\n"
        "everything = md.EntryPoints(e for d in md.distributions() for e in d.entry_points)\n"
        "md.entry_points = lambda **kw: md.EntryPoints("
        "e for e in everything.select(**kw) if 'piv3etl' not in e.value)\n"
        "import zarr\n"
        "print(int(zarr.open_array(sys.argv[2], mode='r')[:].sum()))\n"
        "zarr.open_array(sys.argv[1], mode='r')[:]\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "jxl"), str(tmp_path / "zstd")], capture_output=True, text=True
    )
    assert out.stdout.strip() == str(int(frames.astype(np.int64).sum()))  # Zstandard: plain zarr reads it
    assert out.returncode != 0 and "piv3etl.jpegxl" in out.stderr  # JPEG-XL: refused, naming the codec


def test_codec_choice_applies_to_8_bit_rgb_only():
    cfg = StoreConfig(rgb_codec="jpegxl", jpegxl_distance=1.0)
    assert array_codecs(np.uint8, (10, 1080, 1920, 3), cfg).lossy
    assert not array_codecs(np.uint16, (4480, 6720), cfg).lossy, "mosaics stay lossless"
    assert not array_codecs(np.uint16, (100, 100, 3), cfg).lossy, "linear16 stays lossless"
    assert not array_codecs(np.uint8, (1080, 1920), cfg).lossy, "single-channel maps stay lossless"
    default = array_codecs(np.uint8, (1080, 1920, 3), StoreConfig())
    assert isinstance(default.serializer, JpegXLCodec) and default.serializer.effort == 1 and not default.lossy
    assert isinstance(array_codecs(np.uint8, (1080, 1920, 3), StoreConfig(rgb_codec="blosc")).compressors, ZstdCodec)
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
    ingest_in_process(capture, store, IngestConfig.from_dict({"store": {"rgb_codec": "jpegxl", "jpegxl_distance": 1}}))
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


# Columns that name the run or the machine's clock, and the runs row's own parameters (the codec is one of them).
_PER_RUN = {"run_id", "started_at", "finished_at", "duration_s", "failed_at", "aligned_at", "computed_at"}
_PER_STORE = {"runs": {"params", "store", "table_versions"}}


def _rows(manifests: Manifests, table: str) -> list[str]:
    dropped = _PER_RUN | _PER_STORE.get(table, set())
    rows = []
    for row in manifests.read(table).to_pylist():
        if table == "runs":  # its counts, without the stage timings
            counts = json.loads(row["counts"])
            row["counts"] = {k: v for k, v in counts.items() if not k.endswith("_seconds")}
        if table == "arrays":
            # How the bytes are coded: the codec, its output size and, where the checksum is of the stored files
            # (frames, always), that checksum. Everything else about an array must stay.
            dropped_here = {"codec", "stored_bytes"} | ({"sha256"} if row["checksum_of"] == "stored_files" else set())
        else:
            dropped_here = set()
        rows.append(json.dumps({k: v for k, v in row.items() if k not in dropped | dropped_here}, default=str))
    return sorted(rows)


@pytest.mark.slow
def test_the_jpegxl_default_changes_nothing_stored_but_the_codec(small_capture, tmp_path):
    """Issue 18: the same capture ingested with the old default (Zstandard) and the new (lossless JPEG-XL) gives
    the same rows in every table (up to run ids and times) and bit-identical arrays, in fewer bytes."""
    from piv3etl.store.schema import TABLES
    from tests.conftest import SMALL_INGEST

    stores = {}
    for name, store_cfg in (("zstd", {"rgb_codec": "blosc"}), ("default", {})):
        stores[name] = tmp_path / name
        cfg = IngestConfig.from_dict({**SMALL_INGEST, "store": store_cfg})
        ingest_in_process(small_capture, stores[name], cfg)
    old, new = (Manifests(stores[n] / "manifests") for n in ("zstd", "default"))
    for table in TABLES:
        assert _rows(new, table) == _rows(old, table), table

    arrays = {r["path"]: r for r in old.read("arrays").to_pylist()}
    coded = {r["path"]: r for r in new.read("arrays").to_pylist()}
    assert arrays.keys() == coded.keys()
    rgb = [p for p, r in arrays.items() if r["dtype"] == "uint8" and r["shape"][-1] == 3]
    assert {arrays[p]["kind"] for p in rgb} >= {"frames", "image", "jpeg"}, "every kind of 8-bit RGB array is here"
    for path in arrays:
        before = zarr.open_array(stores["zstd"] / "data.zarr" / path, mode="r")
        after = zarr.open_array(stores["default"] / "data.zarr" / path, mode="r")
        assert (after.chunks, after.shards) == (before.chunks, before.shards), path
        assert np.array_equal(after[...], before[...]), f"{path}: the values changed"
        names = [c["name"] for c in json.loads(coded[path]["codec"])]
        assert ("piv3etl.jpegxl" in names) == (path in rgb), (path, names)
    assert sum(coded[p]["stored_bytes"] for p in rgb) < sum(arrays[p]["stored_bytes"] for p in rgb)
    report = verify_store(stores["default"])
    assert report.ok, report.problems
