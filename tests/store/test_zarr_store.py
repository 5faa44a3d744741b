import hashlib
import json

import numpy as np
import pytest
import zarr

from piv3etl.config import StoreConfig
from piv3etl.errors import StoreLayoutError
from piv3etl.hashing import sha256_array
from piv3etl.store.checksums import stored_files_sha256
from piv3etl.store.chunking import chunk_layout
from piv3etl.store.zarr_store import ArrayStore

CFG = StoreConfig()


def test_chunk_layout_small_and_large():
    assert chunk_layout((300, 400, 3), CFG) == ((300, 400, 3), None)
    # Tiles that divide the image exactly (no padded edge chunks): Canon 5D IV, P20, 1080p, 4K.
    chunks, shards = chunk_layout((4480, 6720, 3), CFG)
    assert chunks == (448, 480, 3) and shards == (4480, 6720, 3)
    assert chunk_layout((3840, 5120, 3), CFG) == ((480, 512, 3), (3840, 5120, 3))
    assert chunk_layout((1080, 1920, 3), CFG)[0] == (360, 480, 3)
    assert chunk_layout((2160, 3840, 3), CFG)[0] == (432, 480, 3)
    chunks, shards = chunk_layout((448, 1000), CFG)
    assert chunks == (448, 500) and shards == (448, 1000)
    # No divisor in [256, 512] (a prime side): 512 tiles, the shard padded to a multiple.
    chunks, shards = chunk_layout((1031, 700, 3), CFG)
    assert chunks == (512, 350, 3) and shards == (1536, 700, 3)


def test_staged_group_round_trips_bit_exactly_and_is_invisible_until_commit(tmp_path):
    store = ArrayStore.open(tmp_path / "s")
    data = np.random.default_rng(0).integers(0, 65535, size=(1100, 1300), dtype=np.uint16)
    staged = store.stage("images/canon/000001/x-0123456789", {"camera": "canon"}, CFG)
    info = staged.write("mosaic", data, kind="mosaic", dims=("y", "x"))
    assert not store.is_committed("images/canon/000001/x-0123456789")
    staged.commit()
    assert store.is_committed("images/canon/000001/x-0123456789")
    back = store.open_array("images/canon/000001/x-0123456789/mosaic")[...]
    assert np.array_equal(back, data)
    assert info.sha256 == sha256_array(data) and info.shards == [1536, 1300] and info.stored_bytes > 0
    array_dir = tmp_path / "s" / "data.zarr" / "images/canon/000001/x-0123456789/mosaic"
    assert info.stored_bytes == sum(
        f.stat().st_size for f in array_dir.rglob("*") if f.is_file() and f.name != "zarr.json"
    )
    assert [g.path for g in store.groups()] == ["images/canon/000001/x-0123456789"]


def test_exception_while_staging_leaves_nothing(tmp_path):
    store = ArrayStore.open(tmp_path / "s")
    with pytest.raises(RuntimeError):
        with store.stage("images/p20/1/y-0123456789", {}, CFG) as staged:
            staged.write("image", np.zeros((10, 10, 3), np.uint8), kind="image", dims=("y", "x", "c"))
            raise RuntimeError("boom")
    assert not store.is_committed("images/p20/1/y-0123456789")
    assert store.groups() == []


def test_a_group_left_incomplete_is_rewritten_in_place_and_completes(tmp_path):
    """A crash after some chunks leaves an incomplete group (no zarr.json); the next run writes the same path
    (same cache key) and completes it — no second copy, no rename."""
    store = ArrayStore.open(tmp_path / "s")
    data = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3)
    store.stage("images/zed/1/z-0123456789", {}, CFG).write("image", data, kind="image", dims=("y", "x", "c"))
    assert [(g.path, g.complete) for g in store.groups()] == [("images/zed/1/z-0123456789", False)]
    with store.stage("images/zed/1/z-0123456789", {"again": True}, CFG) as staged:
        info = staged.write("image", data, kind="image", dims=("y", "x", "c"))
        staged.commit()
    assert [(g.path, g.complete) for g in store.groups()] == [("images/zed/1/z-0123456789", True)]
    assert np.array_equal(store.open_array("images/zed/1/z-0123456789/image")[...], data)
    assert info.sha256 == sha256_array(data)


def test_leftovers_of_an_earlier_attempt_go_when_its_array_is_written_again(tmp_path):
    """A first attempt wrote a larger array (more chunk files) and died: the second attempt's array has exactly
    the files a fresh store gets, and its checksum and size count only those."""
    path = "images/zed/1/z-0123456789"
    cfg = StoreConfig(chunk_px=256, shard_images=False)  # one file per tile: the first attempt leaves several
    first = ArrayStore.open(tmp_path / "crashed")
    first.stage(path, {}, cfg).write("mosaic", np.ones((900, 1100), np.uint16), kind="mosaic", dims=("y", "x"))
    small = np.arange(300 * 200, dtype=np.uint16).reshape(300, 200)
    for root in ("crashed", "fresh"):
        with ArrayStore.open(tmp_path / root).stage(path, {}, cfg) as staged:
            info = staged.write("mosaic", small, kind="mosaic", dims=("y", "x"))
            staged.commit()
        files = sorted(p.relative_to(tmp_path / root).as_posix() for p in (tmp_path / root).rglob("*") if p.is_file())
        if root == "crashed":
            crashed_files, crashed_info = files, info
    assert crashed_files == files and crashed_info == info
    back = ArrayStore(tmp_path / "crashed").open_array(f"{path}/mosaic")[...]
    assert np.array_equal(back, small)


@pytest.mark.slow  # a moto server
def test_on_s3_an_array_costs_two_requests_its_metadata_and_its_shard(s3):
    """zarr's own checks (every ancestor's metadata, the array's prefix, the shard it is about to write) are
    answered by the staging store: on S3 each would be a HEAD plus a LIST."""
    bucket = s3.bucket("requests")
    store = ArrayStore.open(f"s3://{bucket}/store")
    rng = np.random.default_rng(3)
    image = rng.integers(0, 255, (448, 672, 3), np.uint8)  # both sharded: zarr reads a shard before writing it
    mosaic = rng.integers(0, 65535, (600, 1000), np.uint16)
    with s3.recording() as staging:
        staged = store.stage("images/canon/000001/x-0123456789", {"camera": "canon"}, CFG)
    with s3.recording() as writes:
        staged.write("image", image, kind="image", dims=("y", "x", "c"))
        staged.write("mosaic", mosaic, kind="mosaic", dims=("y", "x"))
    staged.commit()
    assert [r["method"] for r in staging] == ["GET"]  # one listing of the group
    assert sorted((r["method"], r["url"].rsplit("/x-0123456789/", 1)[-1]) for r in writes) == [
        ("PUT", "image/c/0/0/0"),
        ("PUT", "image/zarr.json"),
        ("PUT", "mosaic/c/0/0"),
        ("PUT", "mosaic/zarr.json"),
    ]
    reader = ArrayStore(f"s3://{bucket}/store")
    assert reader.is_committed("images/canon/000001/x-0123456789")
    assert np.array_equal(reader.open_array("images/canon/000001/x-0123456789/image")[...], image)
    assert np.array_equal(reader.open_array("images/canon/000001/x-0123456789/mosaic")[...], mosaic)


def test_layout_version_is_checked(tmp_path):
    store = ArrayStore.open(tmp_path / "s")
    meta = store.data.path / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["piv3etl_layout"] = 99
    meta.write_text(json.dumps(doc))
    with pytest.raises(StoreLayoutError, match="version 99"):
        ArrayStore.open(tmp_path / "s")


def test_consolidated_metadata_lists_committed_arrays(tmp_path):
    store = ArrayStore.open(tmp_path / "s")
    with store.stage("images/canon/a/b-0123456789", {}, CFG) as staged:
        staged.write("image", np.ones((8, 8, 3), np.uint8), kind="image", dims=("y", "x", "c"))
        staged.commit()
    store.consolidate()
    group = zarr.open_group(store.data.path, mode="r", use_consolidated=True)
    assert group["images/canon/a/b-0123456789/image"].shape == (8, 8, 3)


def test_frame_stream_writes_whole_shards_and_round_trips(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    store = ArrayStore.open(tmp_path / "s")
    frames = np.random.default_rng(1).integers(0, 255, size=(23, 70, 90, 3), dtype=np.uint8)
    with ThreadPoolExecutor(1) as writer, store.stage("videos/canon/set01/v-0123456789", {}, CFG) as staged:
        stream = staged.stream(
            "frames", (70, 90, 3), kind="frames", dims=("t", "y", "x", "c"), frames_per_shard=10, writer=writer
        )
        for f in frames:
            stream.append(f)
        info = stream.close()
        staged.commit()
    back = store.open_array("videos/canon/set01/v-0123456789/frames")
    assert back.shape == (23, 70, 90, 3) and back.shards == (10, 70, 90, 3) and back.chunks == (1, 70, 90, 3)
    assert np.array_equal(back[...], frames)
    # Frames are checksummed over their stored files, each shard hashed by the thread that wrote it; the result
    # equals the digest recomputed from scratch after commit (hashing decoded frames would cost ~10 % of ingest).
    path = store.data.path / "videos/canon/set01/v-0123456789/frames"
    assert info.checksum_of == "stored_files" and info.shape == [23, 70, 90, 3]
    assert info.sha256 == stored_files_sha256(path)
    # 3 shard files: 10 + 10 + 3 frames, each written once
    shards = sorted(p for p in path.rglob("*") if p.is_file() and p.name != "zarr.json")
    assert len(shards) == 3
    lines = "".join(f"{p.relative_to(path).as_posix()} {hashlib.sha256(p.read_bytes()).hexdigest()}\n" for p in shards)
    assert info.sha256 == hashlib.sha256(lines.encode()).hexdigest(), "the definition in the arrays schema"
    data = bytearray(shards[1].read_bytes())
    data[-1] ^= 1
    shards[1].write_bytes(bytes(data))
    assert stored_files_sha256(path) != info.sha256


def test_verify_still_checks_the_older_whole_bytes_checksum_of_frames(tmp_path):
    """Stores written before ``stored_files`` carry ``checksum_of = stored_bytes``: verify keeps checking them."""
    from deltalake import write_deltalake

    from piv3etl.store.checksums import stored_sha256
    from piv3etl.store.manifest import Manifests
    from piv3etl.store.schema import to_table
    from piv3etl.store.verify import verify_store
    from tests.known_store import KnownVideo, build_store

    root = tmp_path / "store"
    frames = np.random.default_rng(5).integers(0, 256, (20, 48, 64, 3), dtype=np.uint8)
    build_store(root, [], [KnownVideo("set01", "canon", frames)])
    manifests = Manifests(root / "manifests")
    (path,) = [r["path"] for r in manifests.read("arrays").to_pylist() if r["kind"] == "frames"]
    rows = manifests.read("arrays").to_pylist()
    for r in rows:
        if r["path"] == path:
            assert r["checksum_of"] == "stored_files"
            r["checksum_of"], r["sha256"] = "stored_bytes", stored_sha256(root / "data.zarr" / path)
    # Rewrite the table as such a store holds it (one overwrite commit).
    write_deltalake(manifests.tables.uri("arrays"), to_table("arrays", rows), mode="overwrite")
    assert verify_store(root).ok
    shard = next(p for p in (root / "data.zarr" / path / "c").rglob("*") if p.is_file())
    blob = bytearray(shard.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    shard.write_bytes(bytes(blob))
    problems = verify_store(root).problems
    # the array, and the chunk that fails as a loader would name it (piv3etl.store.tiles)
    assert len(problems) == 2 and all(path in p for p in problems), problems
    assert "does not decode with codec" in problems[1]


def test_a_strided_view_is_stored_and_hashed_as_its_contiguous_copy(tmp_path):
    """The ingest stores a raw's mosaic as a view of the visible area inside LibRaw's larger buffer: the arrays,
    their checksums and their files are those of a C-order copy."""
    rng = np.random.default_rng(3)
    buffer = rng.integers(0, 1 << 14, size=(1300, 1700), dtype=np.uint16)  # a sensor's rows with margins
    view = buffer[11:1291, 37:1661]
    view.flags.writeable = False
    assert not view.flags.c_contiguous
    store = ArrayStore.open(tmp_path / "s")
    infos = {}
    for name, data in (("view", view), ("copy", view.copy())):
        with store.stage(f"images/canon/{name}/k-0123456789", {}, CFG) as staged:
            infos[name] = staged.write("mosaic", data, kind="mosaic", dims=("y", "x"))
            staged.commit()
    assert infos["view"].sha256 == infos["copy"].sha256 == sha256_array(view.copy())
    assert infos["view"].stored_bytes == infos["copy"].stored_bytes
    stored = store.open_array("images/canon/view/k-0123456789/mosaic")[...]
    assert np.array_equal(stored, view)


def test_objects_of_arrays_checksummed_by_their_values_are_sized_but_not_hashed_again(tmp_path, monkeypatch):
    """A lossless array's checksum is its values' sha256; hashing its stored objects too would be unused work
    (0.04 s per 30 MP raw). A lossy array's checksum is that of its stored files, which are then hashed."""
    hashed = []
    real = hashlib.sha256

    def counting(data=b""):
        hashed.append(memoryview(data).nbytes)
        return real(data)

    monkeypatch.setattr("piv3etl.store.zarr_store.hashlib.sha256", counting)
    rng = np.random.default_rng(5)
    image = rng.integers(0, 255, size=(700, 900, 3), dtype=np.uint8)
    store = ArrayStore.open(tmp_path / "s")
    infos = {}
    for name, cfg in (("lossless", CFG), ("lossy", StoreConfig(jpegxl_distance=1.0))):
        hashed.clear()
        with store.stage(f"images/canon/{name}/k-0123456789", {}, cfg) as staged:
            infos[name] = staged.write("image", image, kind="image", dims=("y", "x", "c"))
            staged.commit()
        infos[name + " objects hashed"] = list(hashed)
    assert infos["lossless"].checksum_of == "values" and infos["lossless"].sha256 == sha256_array(image)
    assert infos["lossless objects hashed"] == [image.nbytes]  # its values, once; not its stored shard
    assert infos["lossy"].checksum_of == "stored_files"
    # Its one shard, then the short list of '<file> <sha256>' lines that is its checksum.
    assert infos["lossy objects hashed"][0] == infos["lossy"].stored_bytes
    files = tmp_path / "s" / "data.zarr" / "images/canon/lossless/k-0123456789/image"
    assert infos["lossless"].stored_bytes == sum(
        f.stat().st_size for f in files.rglob("*") if f.is_file() and f.name != "zarr.json"
    )
