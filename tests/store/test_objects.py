"""One contract for the object-IO boundary: a local directory and an S3 bucket (moto's real HTTP server) pass the
same tests, as zarr-python runs one store suite against every store."""

import http.server
import re
import threading

import pytest

from piv3etl.errors import ConfigError, StorageAccessError
from piv3etl.store.location import Location, as_location
from piv3etl.store.objects import classify


@pytest.fixture(params=["local", pytest.param("s3", marks=pytest.mark.slow)])  # s3: a moto server
def root(request, tmp_path) -> Location:
    if request.param == "local":
        return as_location(tmp_path / "root")
    s3 = request.getfixturevalue("s3")
    return as_location(f"s3://{s3.bucket('objects')}/some/prefix")


def test_put_get_head_and_missing(root):
    obj = root / "a" / "b.bin"
    assert obj.head() is None and not obj.exists()
    with pytest.raises(FileNotFoundError):
        obj.read_bytes()
    etag = obj.write_bytes(b"hello")
    meta = obj.head()
    assert meta.size == 5 and meta.etag == etag and obj.read_bytes() == b"hello"
    assert obj.write_bytes(b"hello again") != etag  # a new version, a new etag


def test_create_is_exclusive_under_concurrency(root):
    """Of many writers racing for one key exactly one wins (If-None-Match: * / O_EXCL)."""
    obj = root / "lease.json"
    results = []
    barrier = threading.Barrier(8)

    def race(i):
        barrier.wait()
        results.append((i, obj.create(f"writer {i}".encode())))

    threads = [threading.Thread(target=race, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    winners = [i for i, etag in results if etag is not None]
    assert len(winners) == 1
    assert obj.read_bytes() == f"writer {winners[0]}".encode()


def test_replace_if_is_a_compare_and_swap(root):
    obj = root / "x.json"
    first = obj.write_bytes(b"1")
    second = obj.replace_if(b"2", first)
    assert second is not None and obj.read_bytes() == b"2"
    assert obj.replace_if(b"3", first) is None  # stale version: refused
    assert obj.read_bytes() == b"2"
    assert (root / "absent").replace_if(b"x", second) is None


def test_listing_walk_list_dir_and_removal(root):
    for key in ("t/a/1", "t/a/2", "t/b/3", "t/top", "other"):
        (root / key).write_bytes(key.encode())
    assert [rel for rel, _ in (root / "t").walk()] == ["a/1", "a/2", "b/3", "top"]
    assert (root / "t").list_dir() == (["a", "b"], ["top"])
    assert (root / "t").is_dir() and not (root / "nothing").is_dir()
    assert (root / "nothing").list_dir() == ([], [])
    assert (root / "t" / "a").remove_tree() == 2
    assert [rel for rel, _ in (root / "t").walk()] == ["b/3", "top"]
    (root / "t" / "top").unlink()
    (root / "t" / "top").unlink()  # idempotent
    assert (root / "other").read_bytes() == b"other"


def test_streaming_read_in_blocks(root, tmp_path):
    data = bytes(range(256)) * 40_000  # ~10 MB: more than one streaming block
    obj = root / "big.bin"
    obj.write_bytes(data)
    assert b"".join(obj.iter_chunks()) == data
    target = tmp_path / "copy.bin"
    obj.download(target)
    assert target.read_bytes() == data


def test_location_names_joins_and_urls(tmp_path):
    local = as_location(tmp_path)
    assert local.is_local and local.url == str(tmp_path.resolve())
    assert as_location(f"file://{tmp_path}") == local
    remote = as_location("s3://bucket/a/b/")
    assert remote.url == "s3://bucket/a/b" and (remote / "c" / "d").url == "s3://bucket/a/b/c/d"
    assert (remote / "c").relative_to(remote) == "c" and (remote / "c").parent == remote
    assert (remote / "c").name == "c"
    for bad in ("gs://bucket/x", "s3:///nobucket", "file://host/x"):
        with pytest.raises(ConfigError):
            as_location(bad)


def test_missing_bucket_and_unreachable_endpoint_are_named(s3, monkeypatch):
    with pytest.raises(StorageAccessError, match=r"s3://piv3etl-no-such-bucket.*does not exist"):
        (as_location("s3://piv3etl-no-such-bucket/p") / "x").write_bytes(b"1")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # discard port: nothing listens
    with pytest.raises(StorageAccessError, match="cannot be reached") as err:
        as_location("s3://any-bucket/p").list_dir()
    assert s3.env["AWS_SECRET_ACCESS_KEY"] not in str(err.value)

    # The client's message carries the elapsed time; a run whose digits happen to hold "403" is still unreachable.
    text = str(err.value.__cause__)
    assert re.search(r"\d+\.\d+m?s", text), text
    unlucky = re.sub(r"(\d+)\.(\d+)(m?s)", r"\1.\g<2>403\3", text)
    assert "cannot be reached" in str(classify(RuntimeError(unlucky), "s3://any-bucket/p"))


class _Forbidding(http.server.BaseHTTPRequestHandler):
    """An S3 endpoint that refuses everything as AWS does for a bucket policy's deny: 403 with AccessDenied."""

    def _refuse(self) -> None:
        body = b"<?xml version='1.0'?><Error><Code>AccessDenied</Code><Message>Access Denied</Message></Error>"
        self.send_response(403, "Forbidden")
        self.send_header("Content-Length", "0" if self.command == "HEAD" else str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    do_GET = do_HEAD = do_PUT = do_POST = do_DELETE = _refuse

    def log_message(self, *args: object) -> None:
        pass


def test_a_forbidding_endpoint_is_access_denied_for_every_operation(monkeypatch):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Forbidding)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{server.server_port}")
        monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIDEXAMPLE")
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "not-a-real-secret")
        root = as_location("s3://guarded/p")
        operations = {
            "get": lambda: (root / "a.json").read_bytes(),
            "put": lambda: (root / "a.json").write_bytes(b"{}"),
            "list": root.list_dir,
        }
        for name, operation in operations.items():
            with pytest.raises(StorageAccessError, match=r"s3://guarded/p.*access denied") as err:
                operation()
            assert "not-a-real-secret" not in str(err.value), name
    finally:
        server.shutdown()
