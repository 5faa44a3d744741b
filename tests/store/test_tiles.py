"""``TiledArray`` reads exactly what zarr reads, for every layout the store writes (frames, depth, images; JPEG-XL,
Zstandard, Blosc; tiles that divide the frame and padded edge tiles), over a local store and over the store
interface a remote store uses; errors name the array, its shape, and a damaged chunk with its codec."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from zarr.storage import LocalStore, MemoryStore, WrapperStore

from piv3etl.config import StoreConfig
from piv3etl.errors import ArrayReadError, WindowError
from piv3etl.store.chunking import ARRAY_CONFIG, array_codecs, chunk_layout, frame_layout
from piv3etl.store.tiles import ByteCache, TiledArray


def _smooth(rng: np.random.Generator, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """Camera-like content (gradients plus noise): compresses as frames do, so JPEG-XL runs its real paths."""
    yy, xx = np.mgrid[0 : shape[1], 0 : shape[2]]
    base = (yy * 0.3 + xx * 0.2)[None, ..., None] if len(shape) == 4 else (yy * 0.3 + xx * 0.2)[None]
    noise = rng.integers(0, 40, size=shape)
    top = 255 if dtype == np.uint8 else 20000
    return ((base + noise + np.arange(shape[0]).reshape(-1, *([1] * (len(shape) - 1))) * 7) % top).astype(dtype)


def frame_array(store, data: np.ndarray, cfg: StoreConfig, per_shard: int = 3) -> zarr.Array:
    """``data`` (T, H, W[, C]) laid out as the store lays out a frame stream under ``cfg``."""
    chunks, shards = frame_layout(data.shape[1:], data.dtype, cfg)
    array = zarr.create_array(
        store=store,
        shape=data.shape,
        dtype=data.dtype,
        chunks=(1, *chunks),
        shards=(per_shard, *(shards or data.shape[1:])),
        fill_value=0,
        config=ARRAY_CONFIG,
        dimension_names=("t", "y", "x", "c")[: data.ndim],
        **array_codecs(data.dtype, data.shape[1:], cfg).kwargs,
    )
    array[...] = data
    return array


LAYOUTS = {
    "RGB frames, JPEG-XL lossless, tiles divide": ((5, 216, 240 * 2, 3), np.uint8, StoreConfig(frame_tile_px=128)),
    # frames as stores before 2026-12-25 tiled them (~512 px tiles; 1080p → 360×480): still read tile by tile
    "RGB frames, the layout before": ((3, 360, 960, 3), np.uint8, StoreConfig(frame_tile_px=512)),
    "RGB frames, JPEG-XL, padded edge tiles": ((4, 150, 230, 3), np.uint8, StoreConfig(frame_tile_px=64)),
    "RGB frames, Zstandard": ((4, 200, 256, 3), np.uint8, StoreConfig(frame_tile_px=64, rgb_codec="blosc")),
    "depth uint16, Blosc": ((4, 180, 200), np.uint16, StoreConfig(frame_tile_px=64)),
    "confidence uint8, Zstandard": ((3, 130, 170), np.uint8, StoreConfig(frame_tile_px=64)),
}


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, tuple[np.ndarray, Path]]:
    rng = np.random.default_rng(7)
    root = tmp_path_factory.mktemp("tiles")
    out = {}
    for k, (name, (shape, dtype, cfg)) in enumerate(LAYOUTS.items()):
        data = _smooth(rng, shape, dtype)
        frame_array(str(root / f"a{k}"), data, cfg)
        out[name] = (data, root / f"a{k}")
    return out


@pytest.mark.parametrize("name", list(LAYOUTS))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_windows_equal_the_stored_frames_bit_for_bit_across_tile_edges(written, name, data):
    frames, root = written[name]
    store = LocalStore(str(root), read_only=True)
    tiled = TiledArray(zarr.open_array(store, mode="r"), store, "", ByteCache(1 << 20))
    assert tiled.layout is not None, "the store's layouts are read tile by tile, not through zarr"
    t = data.draw(st.integers(0, frames.shape[0] - 1))
    y0 = data.draw(st.integers(0, frames.shape[1] - 1))
    y1 = data.draw(st.integers(y0 + 1, frames.shape[1]))
    x0 = data.draw(st.integers(0, frames.shape[2] - 1))
    x1 = data.draw(st.integers(x0 + 1, frames.shape[2]))
    got = tiled.read(t, (y0, y1, x0, x1))
    assert got.dtype == frames.dtype and np.array_equal(got, frames[t, y0:y1, x0:x1])


class CountingStore(WrapperStore):
    """The store interface as a remote store serves it (no local fast path), counting the requests."""

    gets = 0

    async def get(self, key, prototype, byte_range=None):
        CountingStore.gets += 1
        return await self._store.get(key, prototype, byte_range)


def test_the_remote_path_reads_the_same_and_coalesces_a_crops_tiles_into_few_requests():
    rng = np.random.default_rng(1)
    frames = _smooth(rng, (6, 256, 512, 3), np.uint8)
    memory = MemoryStore()
    frame_array(memory, frames, StoreConfig(frame_tile_px=64))
    store = CountingStore(memory)
    tiled = TiledArray(zarr.open_array(store, mode="r"), store, "", ByteCache(16 << 20))
    assert tiled._local is None
    CountingStore.gets = 0
    requests = [(k, (10 + k, 200 + k, 30, 300)) for k in range(6)]  # 4 × 5 tiles each, 6 frames in 2 shards
    for (k, (y0, y1, x0, x1)), got in zip(requests, tiled.read_many(requests), strict=True):
        assert np.array_equal(got, frames[k, y0:y1, x0:x1])
    # 2 shard indexes + at most one range per shard: 120 tiles in ≤ 4 requests, not 122
    assert CountingStore.gets <= 4, CountingStore.gets
    before = CountingStore.gets
    tiled.read(0, (0, 64, 0, 64))
    assert CountingStore.gets == before, "the tile and its index were cached"


def test_images_without_a_frame_axis_and_never_written_chunks(tmp_path):
    rng = np.random.default_rng(2)
    image = _smooth(rng, (1, 300, 420, 3), np.uint8)[0]
    cfg = StoreConfig(chunk_px=128)
    chunks, shards = chunk_layout(image.shape, cfg)
    array = zarr.create_array(
        store=str(tmp_path / "img"),
        shape=image.shape,
        dtype=np.uint8,
        chunks=chunks,
        shards=shards,
        fill_value=0,
        dimension_names=("y", "x", "c"),
        **array_codecs(np.dtype(np.uint8), image.shape, cfg).kwargs,
    )
    array[:150] = image[:150]  # the rest never written: zarr reads the fill value
    expect = np.zeros_like(image)
    expect[:150] = image[:150]
    store = LocalStore(str(tmp_path / "img"), read_only=True)
    tiled = TiledArray(zarr.open_array(store, mode="r"), store, "")
    assert tiled.layout is not None and tiled.layout.lead == 0
    assert np.array_equal(tiled.read(None, (100, 290, 7, 400)), expect[100:290, 7:400])
    assert np.array_equal(tiled.read(None), np.asarray(zarr.open_array(store, mode="r")[...]))


def test_a_layout_it_does_not_know_is_read_through_zarr(tmp_path):
    data = np.arange(4 * 50 * 60, dtype=np.uint16).reshape(4, 50, 60)
    array = zarr.create_array(store=str(tmp_path / "plain"), shape=data.shape, dtype=data.dtype, chunks=(1, 25, 30))
    array[...] = data
    tiled = TiledArray(array, array.store, "plain")
    assert tiled.layout is None and "read through zarr" in repr(tiled)
    assert np.array_equal(tiled.read(2, (3, 40, 5, 59)), data[2, 3:40, 5:59])


def test_a_window_outside_the_frame_names_the_array_and_its_shape(written):
    frames, root = written["depth uint16, Blosc"]
    store = LocalStore(str(root), read_only=True)
    tiled = TiledArray(zarr.open_array(store, mode="r"), store, "videos/zed/set01/x/depth")
    for frame, window in [(0, (0, 181, 0, 10)), (0, (-1, 5, 0, 5)), (0, (5, 5, 0, 5)), (4, None), (None, None)]:
        with pytest.raises(WindowError) as err:
            tiled.read(frame, window)
        assert "videos/zed/set01/x/depth" in str(err.value)
        assert "(4, 180, 200)" in str(err.value) or "read it with" in str(err.value)


def test_a_damaged_chunk_names_its_array_shard_chunk_and_codec(written, tmp_path):
    import shutil

    _, root = written["RGB frames, JPEG-XL lossless, tiles divide"]
    path = "videos/canon/s/frames"
    shutil.copytree(root, tmp_path / path)
    store = LocalStore(str(tmp_path))
    tiled = TiledArray(zarr.open_array(store, path=path, mode="r"), store, path)
    index = tiled._fetch_indexes([(0, 0, 0, 0)])[0]
    offset, length = (int(v) for v in index[1, 0, 1, 0])  # frame 1, tile row 0, column 1
    shard = tmp_path / path / "c" / "0" / "0" / "0" / "0"
    raw = bytearray(shard.read_bytes())
    raw[offset + 8 : offset + length] = bytes(length - 8)  # the codestream's body zeroed
    shard.write_bytes(bytes(raw))
    with pytest.raises(ArrayReadError) as err:
        tiled.read(1, (0, 50, 130, 200))
    message = str(err.value)
    assert "videos/canon/s/frames" in message and "(1, 0, 1, 0)" in message and "piv3etl.jpegxl" in message
    assert "frame 1, tile row 0, column 1" in message
    tiled.read(0, (0, 50, 130, 200))  # the other chunks still read


def test_the_cache_stays_within_its_bound_and_evicts_the_least_recent():
    cache = ByteCache(100)
    for k in range(10):
        cache.put(k, bytes(30))
        assert cache.size <= 100
    assert cache.get(0) is None and cache.get(9) is not None
    cache.get(7)
    cache.put("new", bytes(30))
    assert cache.get(7) is not None and cache.get(8) is None  # 8 was the least recently used
    cache.put("too big", bytes(101))
    assert cache.get("too big") is None
    assert ByteCache(0).max_bytes == 0


def test_a_1080p_frame_stream_is_tiled_216_by_240_and_its_arrays_row_says_so(tmp_path):
    """The layout is what the store writes by default, recorded where readers look (the ``arrays`` row)."""
    from piv3etl.store.zarr_store import ArrayStore

    rng = np.random.default_rng(3)
    frames = _smooth(rng, (3, 1080, 1920, 3), np.uint8)
    store = ArrayStore.open(tmp_path / "store")
    with store.stage("videos/canon/set01/clip-0123456789", {}, StoreConfig(fsync=False)) as staged:
        stream = staged.stream(
            "frames",
            (1080, 1920, 3),
            kind="frames",
            dims=("t", "y", "x", "c"),
            frames_per_shard=2,
            attributes={},
            writer=None,
        )
        for frame in frames:
            stream.append(frame)
        info = stream.close()
        staged.commit()
    assert list(info.chunks) == [1, 216, 240, 3] and list(info.shards) == [2, 1080, 1920, 3]
    assert "piv3etl.jpegxl" in info.codec
    array = store.open_array(info.path)
    assert tuple(array.metadata.codecs[0].chunk_shape) == (1, 216, 240, 3)
    tiled = TiledArray(array, store.zarr_store(read_only=True), info.path)
    assert np.array_equal(tiled.read(2, (200, 700, 1000, 1500)), frames[2, 200:700, 1000:1500])


def test_verify_names_the_damaged_chunk_a_loader_stops_at(small_store, tmp_path):
    """The loader's error and ``piv3etl verify`` point at the same chunk, so a user can go from one to the other."""
    import shutil

    from piv3etl.data.selection import StoreSelection
    from piv3etl.store.verify import verify_store
    from piv3etl.store.zarr_store import ArrayStore

    store_root = tmp_path / "store"
    shutil.copytree(small_store, store_root)
    selection = StoreSelection(store_root)
    path = selection.zed_recording(selection.sets[0]).left
    store = ArrayStore(store_root)
    zstore = store.zarr_store(read_only=True)
    tiled = TiledArray(store.open_array(path), zstore, path)
    index = tiled._fetch_indexes([(0, 0, 0, 0)])[0]
    offset, length = (int(v) for v in index[4, 0, 0, 0])  # frame 4, the first tile
    shard = store_root / "data.zarr" / path / "c" / "0" / "0" / "0" / "0"
    raw = bytearray(shard.read_bytes())
    raw[offset + 8 : offset + length] = bytes(length - 8)
    shard.write_bytes(bytes(raw))
    with pytest.raises(ArrayReadError) as err:
        TiledArray(store.open_array(path), zstore, path).read(4)
    report = verify_store(store_root)
    assert not report.ok
    assert str(err.value) in report.problems, report.problems
