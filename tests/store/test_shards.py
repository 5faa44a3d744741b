"""The shard encoder stores exactly the bytes zarr's own writer stores, for every kind of array the store writes."""

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import zarr
from zarr.codecs import BloscCodec, BytesCodec, ShardingCodec

from piv3etl.config import StoreConfig
from piv3etl.sample.rig import Rig
from piv3etl.store.chunking import ARRAY_CONFIG, array_codecs, array_layout
from piv3etl.store.shards import ShardEncoder, shard_coords_of
from piv3etl.store.zarr_store import ArrayStore

GROUP = "images/canon/000001/x-0123456789"


@pytest.fixture
def encoded(monkeypatch):
    """The shapes of the blocks the store handed to the shard encoder."""
    shapes = []
    encode = ShardEncoder.encode

    def counting(self, block):
        shapes.append(block.shape)
        return encode(self, block)

    monkeypatch.setattr(ShardEncoder, "encode", counting)
    return shapes


def _smooth(shape, dtype, seed=3):
    """Image-like data (a ramp, texture and noise), so the codecs have something to compress."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[: shape[0], : shape[1]]
    base = (np.sin(x / 37.0) + np.cos(y / 23.0) + 2) * (1000 if dtype == np.uint16 else 60)
    if len(shape) == 3:
        base = base[..., None] * np.array([1.0, 0.8, 0.6])[: shape[2]]
    return (base + rng.normal(0, 3, shape)).clip(0, np.iinfo(dtype).max).astype(dtype)


def _files(root: Path) -> dict[str, bytes]:
    """Every stored chunk or shard under ``root`` (not the metadata), by relative path."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "zarr.json"
    }


def _zarrs_own(tmp_path: Path, data: np.ndarray, cfg: StoreConfig) -> dict[str, bytes]:
    root = tmp_path / "by-zarr"
    ref = zarr.create_array(store=str(root), **array_layout(data.shape, data.dtype, cfg))
    ref[...] = data
    return _files(root)


CASES = {
    # A mosaic: Blosc-Zstandard with bit-shuffle; 4480 x 6720 / 8 keeps the tiles' exact division.
    "mosaic uint16": (_smooth((560, 840), np.uint16), StoreConfig(chunk_px=128)),
    # The developed image: lossless JPEG-XL, the default for 8-bit RGB.
    "image uint8 RGB, JPEG-XL lossless": (_smooth((384, 512, 3), np.uint8), StoreConfig(chunk_px=128)),
    # Tiles that cannot divide the image (1001 = 7 x 11 x 13): zarr pads the edge chunks with the fill value.
    "padded edges, JPEG-XL": (_smooth((1001, 333, 3), np.uint8), StoreConfig(chunk_px=256)),
    "padded edges, Blosc": (_smooth((1001, 333), np.uint16), StoreConfig(chunk_px=256)),
    # Plain Zstandard on 8-bit RGB (rgb_codec="blosc" with nothing to shuffle).
    "image uint8 RGB, Zstandard": (_smooth((384, 512, 3), np.uint8), StoreConfig(chunk_px=128, rgb_codec="blosc")),
    # A single-channel 8-bit map (confidence), and linear16 RGB.
    "confidence uint8": (_smooth((300, 420), np.uint8), StoreConfig(chunk_px=128)),
    "linear16 RGB": (_smooth((256, 384, 3), np.uint16), StoreConfig(chunk_px=128)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_written_image_is_stored_byte_for_byte_as_zarr_stores_it(tmp_path, case, encoded):
    data, cfg = CASES[case]
    store = ArrayStore.open(tmp_path / "s")
    staged = store.stage(GROUP, {}, cfg)
    staged.write("a", data, kind="image", dims=("y", "x", "c")[: data.ndim])
    staged.commit()
    assert encoded == [data.shape], "the store wrote this array through zarr, not the encoder"
    arr = zarr.open_array(str(tmp_path / "s" / "data.zarr" / GROUP / "a"), mode="r")

    ours = _files(tmp_path / "s" / "data.zarr" / GROUP / "a")
    assert ours == _zarrs_own(tmp_path, data, cfg)
    np.testing.assert_array_equal(arr[...], data)


@pytest.mark.parametrize("rgb_lossless", [True, False], ids=["lossless tiles", "lossy whole frames"])
def test_a_frame_stream_with_a_partial_last_shard_is_stored_as_zarr_stores_it(tmp_path, rgb_lossless, encoded):
    cfg = StoreConfig(chunk_px=128, jpegxl_distance=0.0 if rgb_lossless else 1.0)
    rig = Rig.make(5, duration_s=2)
    frames = np.stack([rig.view(1 + i / 30, (300, 200)) for i in range(11)])  # 4 + 4 + 3 frames
    store = ArrayStore.open(tmp_path / "s")
    path = "videos/canon/set01/v-0123456789"
    with ThreadPoolExecutor(1) as writer, store.stage(path, {}, cfg) as staged:
        stream = staged.stream(
            "frames", frames.shape[1:], kind="frames", dims=("t", "y", "x", "c"), frames_per_shard=4, writer=writer
        )
        for frame in frames:
            stream.append(frame)
        stream.close()
        staged.commit()
    assert [shape[0] for shape in encoded] == [4, 4, 3]
    written = zarr.open_array(str(tmp_path / "s" / "data.zarr" / path / "frames"), mode="r")

    ref_root = tmp_path / "by-zarr"
    ref = zarr.create_array(
        store=str(ref_root),
        shape=frames.shape,
        dtype=np.uint8,
        chunks=written.chunks,
        shards=written.shards,
        fill_value=0,
        config=ARRAY_CONFIG,
        **array_codecs(np.uint8, frames.shape[1:], cfg).kwargs,
    )
    for start in range(0, len(frames), 4):
        ref[start : start + 4] = frames[start : start + 4]
    assert _files(tmp_path / "s" / "data.zarr" / path / "frames") == _files(ref_root)
    assert len(_files(ref_root)) == 3


def test_an_index_at_the_start_of_the_shard_is_encoded_as_zarr_does(tmp_path):
    data = _smooth((256, 384), np.uint16)
    sharding = ShardingCodec(
        chunk_shape=(64, 128),
        codecs=[BytesCodec(), BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle", typesize=2)],
        index_location="start",
    )
    ref = zarr.create_array(
        store=str(tmp_path / "z"), shape=data.shape, dtype=data.dtype, chunks=data.shape, serializer=sharding,
        compressors=None, fill_value=0, config=ARRAY_CONFIG,
    )  # fmt: skip
    ref[...] = data
    encoder = ShardEncoder.for_array(ref)
    assert encoder is not None
    assert encoder.encode(data) == (tmp_path / "z" / "c" / "0" / "0").read_bytes()


def test_arrays_the_encoder_cannot_write_are_left_to_zarr(tmp_path):
    plain = zarr.create_array(store=str(tmp_path / "plain"), shape=(64, 64), dtype=np.uint8, chunks=(32, 32))
    assert ShardEncoder.for_array(plain) is None  # not sharded
    dropping = zarr.create_array(
        store=str(tmp_path / "drop"), shape=(64, 64), dtype=np.uint8, chunks=(32, 32), shards=(64, 64),
        config={"write_empty_chunks": False},
    )  # fmt: skip
    assert ShardEncoder.for_array(dropping) is None  # zarr would leave all-fill chunks out; the encoder stores them
    # An image smaller than one chunk is not sharded: the store still writes and reads it back.
    store = ArrayStore.open(tmp_path / "s")
    staged = store.stage(GROUP, {}, StoreConfig())
    small = _smooth((100, 120, 3), np.uint8)
    staged.write("small", small, kind="image", dims=("y", "x", "c"))
    staged.commit()
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "s" / "data.zarr" / GROUP / "small"))[...], small)


def test_a_block_must_fit_its_shard_and_start_at_a_shard_boundary(tmp_path):
    arr = zarr.create_array(
        store=str(tmp_path / "z"), shape=(128, 128), dtype=np.uint16, chunks=(32, 32), shards=(64, 64),
        config=ARRAY_CONFIG,
    )  # fmt: skip
    encoder = ShardEncoder.for_array(arr)
    assert encoder is not None
    with pytest.raises(ValueError, match="does not fit a shard"):
        encoder.encode(np.zeros((65, 64), np.uint16))
    with pytest.raises(ValueError, match="not the start of a shard"):
        shard_coords_of((32, 0), encoder.shard_shape)
    assert shard_coords_of((64, 0), encoder.shard_shape) == (1, 0)
