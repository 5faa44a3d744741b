"""Large objects go to a local disk with O_DIRECT: the same bytes, atomically, past the page cache; and the buffered
write wherever O_DIRECT is refused."""

import ctypes
import errno
import fcntl
import mmap
import os
from pathlib import Path

import numpy as np
import pytest
from zarr.core.buffer import cpu, default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import LocalStore
from zarr.testing.store import StoreTests

from piv3etl.config import StoreConfig
from piv3etl.store import direct_io
from piv3etl.store.direct_io import ALIGN, DirectLocalStore, aligned_join, write_file
from piv3etl.store.zarr_store import ArrayStore

pytestmark = pytest.mark.anyio  # zarr's store contract tests are coroutines
O_DIRECT = getattr(os, "O_DIRECT", 0)


def _takes_o_direct(folder: Path) -> bool:
    if not O_DIRECT:
        return False
    try:
        fd = os.open(folder / ".probe", os.O_WRONLY | os.O_CREAT | O_DIRECT)
    except OSError:
        return False
    os.close(fd)
    (folder / ".probe").unlink()
    return True


def _pages_in_page_cache(path: Path) -> int:
    """How many of the file's pages the page cache holds: mincore(2) over a mapping of it, which reads nothing."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.POINTER(ctypes.c_ubyte)]
    size = path.stat().st_size
    vec = (ctypes.c_ubyte * -(-size // mmap.PAGESIZE))()
    with open(path, "rb") as fh:
        mapped = mmap.mmap(fh.fileno(), size, prot=mmap.PROT_READ)
    try:
        view = np.frombuffer(mapped, dtype=np.uint8)
        address = view.ctypes.data
        del view  # an exported buffer would keep the mapping from closing
        if libc.mincore(address, size, vec) != 0:
            raise OSError(ctypes.get_errno(), "mincore")
    finally:
        mapped.close()
    return sum(v & 1 for v in vec)


def _payload(n: int, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def _buffer(data: bytes) -> cpu.Buffer:
    return default_buffer_prototype().buffer.from_bytes(data)


@pytest.mark.parametrize("n", [0, 1, ALIGN - 1, ALIGN, ALIGN + 1, 3 * ALIGN, (1 << 20) + 7, (40 << 20) + 5])
@pytest.mark.parametrize("aligned", [True, False])
@pytest.mark.parametrize("direct", [True, False])
def test_every_length_and_alignment_round_trips(tmp_path, n, aligned, direct):
    data = _payload(n, seed=n)
    # Unaligned: from one byte into a bytes object, an odd address; aligned: what the shard encoder hands over.
    source = aligned_join([data]) if aligned else memoryview(b"\0" + data)[1:]
    used = write_file(tmp_path / "c" / "0" / "0", source, direct=direct)
    assert (tmp_path / "c" / "0" / "0").read_bytes() == data
    assert sorted(p.name for p in (tmp_path / "c" / "0").iterdir()) == ["0"]  # no temporary file stays
    assert used == (direct and _takes_o_direct(tmp_path))


def test_aligned_join_is_bytes_join_in_aligned_memory():
    parts = [_payload(100, 1), memoryview(_payload(5000, 2)), np.frombuffer(_payload(7, 3), np.uint8), b""]
    joined = aligned_join(parts)
    assert joined.tobytes() == b"".join(bytes(memoryview(p)) for p in parts)
    assert np.frombuffer(joined, np.uint8).ctypes.data % ALIGN == 0


def test_a_large_object_bypasses_the_page_cache(tmp_path):
    if not _takes_o_direct(tmp_path):
        pytest.skip(f"{tmp_path}'s file system refuses O_DIRECT")
    data = _payload((8 << 20) + 123)
    sync(LocalStore(tmp_path / "buffered").set("c/0", _buffer(data)))
    sync(DirectLocalStore(tmp_path / "direct").set("c/0", _buffer(data)))
    pages = -(-len(data) // mmap.PAGESIZE)
    # The buffered write leaves the file in the page cache: the measurement sees pages where they are.
    assert _pages_in_page_cache(tmp_path / "buffered" / "c" / "0") == pages
    # The direct one leaves at most the page of its tail, written buffered.
    assert _pages_in_page_cache(tmp_path / "direct" / "c" / "0") <= 1
    assert (tmp_path / "direct" / "c" / "0").read_bytes() == data


@pytest.mark.parametrize("direct_writes", [True, False])
def test_a_staged_array_bypasses_the_page_cache_unless_configured_not_to(tmp_path, direct_writes):
    if not _takes_o_direct(tmp_path):
        pytest.skip(f"{tmp_path}'s file system refuses O_DIRECT")
    data = np.random.default_rng(5).integers(0, 2**16, (2048, 2048), dtype=np.uint16)  # ~8 MB, incompressible
    cfg = StoreConfig(direct_writes=direct_writes)
    store = ArrayStore.open(tmp_path / "store")
    with store.stage("images/canon/000001/x-0123456789", {}, cfg) as staged:
        info = staged.write("mosaic", data, kind="mosaic", dims=("y", "x"))
        staged.commit()
    shard = next(p for p in (store.data.path / info.path).rglob("*") if p.is_file() and p.name != "zarr.json")
    pages = -(-shard.stat().st_size // mmap.PAGESIZE)
    assert pages > 1000
    cached = _pages_in_page_cache(shard)
    assert cached <= 1 if direct_writes else cached == pages
    np.testing.assert_array_equal(store.open_array(info.path)[...], data)


def test_small_objects_are_written_buffered(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(direct_io, "write_file", lambda *a, **k: calls.append(a))
    store = DirectLocalStore(tmp_path)
    sync(store.set("zarr.json", _buffer(b"{}")))
    store.set_sync("c/1", _buffer(_payload(direct_io.MIN_DIRECT_BYTES - 1)))
    assert calls == []
    assert (tmp_path / "zarr.json").read_bytes() == b"{}"


def test_set_sync_writes_large_objects_direct_too(tmp_path, monkeypatch):
    used = []
    real = direct_io.write_file
    monkeypatch.setattr(direct_io, "write_file", lambda *a, **k: used.append(real(*a, **k)) or used[-1])
    data = _payload(direct_io.MIN_DIRECT_BYTES + 1)
    DirectLocalStore(tmp_path).set_sync("c/0", _buffer(data))
    assert (tmp_path / "c" / "0").read_bytes() == data
    assert used == [_takes_o_direct(tmp_path)]


def _refusing_open(monkeypatch, opened: list[int]) -> None:
    real_open = os.open

    def open_(path, flags, mode=0o777):
        opened.append(flags)
        if flags & O_DIRECT:
            raise OSError(errno.EINVAL, "Invalid argument", str(path))
        return real_open(path, flags, mode)

    monkeypatch.setattr(direct_io.os, "open", open_)


@pytest.mark.skipif(not O_DIRECT, reason="no O_DIRECT on this platform: every write is buffered")
def test_a_file_system_refusing_o_direct_gets_buffered_writes_and_is_not_asked_again(tmp_path, monkeypatch):
    opened: list[int] = []
    _refusing_open(monkeypatch, opened)
    store = DirectLocalStore(tmp_path)
    first, second = _payload((2 << 20) + 1, 1), _payload(3 << 20, 2)
    sync(store.set("c/0", _buffer(first)))
    assert [bool(f & O_DIRECT) for f in opened] == [True, False]
    sync(store.set("c/1", _buffer(second)))
    assert len(opened) == 2  # zarr's own buffered write, which does not go through direct_io
    assert (tmp_path / "c" / "0").read_bytes() == first
    assert (tmp_path / "c" / "1").read_bytes() == second


@pytest.mark.skipif(not O_DIRECT, reason="no O_DIRECT on this platform: every write is buffered")
def test_a_refusal_is_logged_once_per_file_system_not_once_per_store(tmp_path, monkeypatch, caplog):
    _refusing_open(monkeypatch, [])
    monkeypatch.setattr(direct_io, "_REPORTED_DEVICES", set())
    caplog.set_level("INFO", logger=direct_io.__name__)
    for name in ("a", "b"):  # two stores on one file system, as two ArrayStores of one worker open
        sync(DirectLocalStore(tmp_path / name).set("c/0", _buffer(_payload(2 << 20))))
    refusals = [r for r in caplog.records if "not with O_DIRECT" in r.getMessage()]
    assert len(refusals) == 1
    assert str(tmp_path / "a") in refusals[0].getMessage() and "refused" in refusals[0].getMessage()


def _has_o_direct(fd: int) -> bool:
    return bool(fcntl.fcntl(fd, fcntl.F_GETFL) & O_DIRECT)


def test_a_write_refused_with_einval_starts_again_buffered(tmp_path, monkeypatch):
    if not _takes_o_direct(tmp_path):
        pytest.skip(f"{tmp_path}'s file system refuses O_DIRECT")
    real_write = os.write

    def write(fd, data):
        if _has_o_direct(fd):  # a device with blocks larger than ALIGN refuses the first direct write
            raise OSError(errno.EINVAL, "Invalid argument")
        return real_write(fd, data)

    monkeypatch.setattr(direct_io.os, "write", write)
    data = _payload((1 << 20) + 9)
    assert write_file(tmp_path / "x", aligned_join([data]), direct=True) is False
    assert (tmp_path / "x").read_bytes() == data


def test_a_short_write_inside_a_block_is_finished_buffered(tmp_path, monkeypatch):
    if not _takes_o_direct(tmp_path):
        pytest.skip(f"{tmp_path}'s file system refuses O_DIRECT")
    real_write = os.write
    sizes = []

    def write(fd, data):
        direct = _has_o_direct(fd)
        sizes.append((direct, len(data)))
        if direct and len(sizes) == 1:
            # A write may stop early; one that stops inside a block cannot go on with O_DIRECT. (Written
            # buffered here: O_DIRECT itself would refuse the partial block.)
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~O_DIRECT)
            try:
                return real_write(fd, memoryview(data)[: ALIGN + 100])
            finally:
                fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | O_DIRECT)
        return real_write(fd, data)

    monkeypatch.setattr(direct_io.os, "write", write)
    data = _payload((3 << 20) + 17)
    assert write_file(tmp_path / "x", aligned_join([data]), direct=True) is True
    assert (tmp_path / "x").read_bytes() == data
    assert [d for d, _ in sizes] == [True, False]  # after the short write, the rest in one buffered write


def test_a_failed_write_leaves_the_old_object_and_no_temporary_file(tmp_path, monkeypatch):
    (tmp_path / "x").write_bytes(b"before")

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(direct_io.os, "write", full)
    with pytest.raises(OSError, match="No space"):
        write_file(tmp_path / "x", aligned_join([_payload(1 << 20)]), direct=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]
    assert (tmp_path / "x").read_bytes() == b"before"


class _EveryObjectDirect(DirectLocalStore):
    min_direct_bytes = 0


class TestDirectLocalStoreContract(StoreTests[DirectLocalStore, cpu.Buffer]):
    """zarr's own contract suite for stores, with every object (even an empty one) written through O_DIRECT."""

    store_cls = _EveryObjectDirect
    buffer_cls = cpu.Buffer

    async def set(self, store, key, value):
        path = Path(store.root) / key
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(value.to_bytes())

    async def get(self, store, key):
        return self.buffer_cls.from_bytes((Path(store.root) / key).read_bytes())

    @pytest.fixture
    def store_kwargs(self, tmp_path):
        return {"root": tmp_path}

    # Synchronous fixtures: the suite's own are coroutines for pytest-asyncio, and its synchronous tests use them too.
    @pytest.fixture
    def store(self, open_kwargs):
        return sync(self.store_cls.open(**open_kwargs))

    @pytest.fixture
    def store_not_open(self, store_kwargs):
        return self.store_cls(**store_kwargs)

    def test_store_repr(self, store):
        assert str(store.root) in repr(store)

    def test_store_supports_writes(self, store):
        assert store.supports_writes

    def test_store_supports_listing(self, store):
        assert store.supports_listing
