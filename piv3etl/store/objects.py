"""The object-IO boundary: the few operations a store needs, for a local directory and for an S3 bucket.

Every byte piv3etl reads from or writes to a store or an input tree outside the array and table libraries goes
through one of these two classes (``LocalObjects``, ``S3Objects``), which pass the same contract suite
(``tests/store/test_objects.py``). The operations are the ones object storage offers natively — whole-object put
(visible when complete), conditional put (``If-None-Match`` / ``If-Match``), get, ranged streaming, list, delete —
so nothing above this layer relies on ``rename`` or ``O_EXCL``. Keys are ``/``-separated; for ``LocalObjects``
they are absolute paths.
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

from piv3etl.errors import StorageAccessError

Names = list[str]  # (a class's own `list` method would shadow the builtin in its annotations)

CHUNK = 8 << 20  # streaming block: large enough for S3 throughput, small enough to keep worker memory flat


@dataclass(frozen=True)
class ObjectMeta:
    key: str
    size: int
    mtime_ns: int
    etag: str


class LocalObjects:
    """A local directory as an object store (atomic puts through a temporary file and ``os.replace``)."""

    is_local = True

    def __init__(self, fsync: bool = True):
        self.fsync = fsync

    def get(self, key: str) -> bytes:
        return Path(key).read_bytes()

    def iter_chunks(self, key: str, chunk: int = CHUNK) -> Iterator[bytes]:
        with open(key, "rb") as fh:
            while block := fh.read(chunk):
                yield block

    def _temporary(self, path: Path, data: bytes) -> Path:
        """``data`` in a (flushed) temporary file beside ``path``."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        with open(tmp, "wb") as fh:
            fh.write(data)
            if self.fsync:
                fh.flush()
                os.fsync(fh.fileno())
        return tmp

    def put(self, key: str, data: bytes) -> str:
        path = Path(key)
        os.replace(self._temporary(path, data), path)
        return _local_etag(path.stat())

    def put_file(self, key: str, source: Path) -> str:
        """A copy of the local file ``source``, appearing whole (copied beside, then renamed)."""
        path = Path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        shutil.copyfile(source, tmp)
        os.replace(tmp, path)
        return _local_etag(path.stat())

    def put_if_absent(self, key: str, data: bytes) -> str | None:
        """The whole content appears at once or not at all: written to a temporary file, then hard-linked into
        place (``link`` fails if the name exists — the local ``If-None-Match: *``)."""
        path = Path(key)
        tmp = self._temporary(path, data)
        try:
            os.link(tmp, path)
        except FileExistsError:
            return None
        finally:
            tmp.unlink()
        return _local_etag(path.stat())

    def put_if_match(self, key: str, data: bytes, etag: str) -> str | None:
        """Replace ``key`` only if it is still the version ``etag`` (compare-and-swap under an ``flock``)."""
        path = Path(key)
        guard = path.with_name(f".{path.name}.guard")
        with open(guard, "a") as gh:
            fcntl.flock(gh, fcntl.LOCK_EX)
            try:
                current = path.stat()
            except FileNotFoundError:
                return None
            if _local_etag(current) != etag:
                return None
            return self.put(key, data)

    def head(self, key: str) -> ObjectMeta | None:
        try:
            st = os.stat(key)
        except (FileNotFoundError, NotADirectoryError):
            return None
        if not os.path.isfile(key):
            return None
        return ObjectMeta(key, st.st_size, st.st_mtime_ns, _local_etag(st))

    def list(self, prefix: str) -> Iterator[ObjectMeta]:
        root = Path(prefix)
        if not root.is_dir():
            return
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            for name in sorted(filenames):
                p = os.path.join(dirpath, name)
                try:
                    st = os.stat(p)
                except FileNotFoundError:
                    continue
                yield ObjectMeta(p, st.st_size, st.st_mtime_ns, _local_etag(st))

    def list_dir(self, prefix: str) -> tuple[Names, Names]:
        root = Path(prefix)
        if not root.is_dir():
            return [], []
        entries = sorted(root.iterdir())
        return [e.name for e in entries if e.is_dir()], [e.name for e in entries if e.is_file()]

    def delete(self, key: str) -> None:
        Path(key).unlink(missing_ok=True)

    def delete_prefix(self, prefix: str) -> int:
        root = Path(prefix)
        if not root.exists():
            return 0
        count = sum(len(files) for _, _, files in os.walk(root))
        shutil.rmtree(root, ignore_errors=True)
        return count

    def download(self, key: str, target: Path) -> None:
        shutil.copyfile(key, target)


def _local_etag(st: os.stat_result) -> str:
    return f"{st.st_size:x}-{st.st_mtime_ns:x}-{st.st_ino:x}"


class S3Objects:
    """One bucket through obstore (Rust ``object_store``): each call is one or a few HTTP requests."""

    is_local = False

    def __init__(self, bucket: str, store: Any, url: str):
        self.bucket, self._store, self.url = bucket, store, url

    def _call(self, fn: Callable[..., Any], key: str | list[str], *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(self._store, key, *args, **kwargs)
        except FileNotFoundError as exc:
            if "NoSuchBucket" in str(exc):
                raise StorageAccessError(
                    f"s3://{self.bucket}: the bucket does not exist (create it, or check the URL and the endpoint)"
                ) from exc
            raise
        except Exception as exc:
            raise classify(exc, f"s3://{self.bucket}/{key}") from exc

    def get(self, key: str) -> bytes:
        import obstore

        return bytes(self._call(obstore.get, key).bytes())

    def iter_chunks(self, key: str, chunk: int = CHUNK) -> Iterator[bytes]:
        import obstore

        result = self._call(obstore.get, key)
        try:
            for block in result.stream(min_chunk_size=chunk):
                yield bytes(block)
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise classify(exc, f"s3://{self.bucket}/{key}") from exc

    def put(self, key: str, data: bytes) -> str:
        import obstore

        return self._call(obstore.put, key, data)["e_tag"]

    def put_file(self, key: str, source: Path) -> str:
        """The local file ``source``, streamed (a multipart upload when large: memory stays a few parts)."""
        import obstore

        return self._call(obstore.put, key, Path(source))["e_tag"]

    def put_if_absent(self, key: str, data: bytes) -> str | None:
        import obstore
        from obstore.exceptions import AlreadyExistsError, PreconditionError

        try:
            return obstore.put(self._store, key, data, mode="create")["e_tag"]
        except (AlreadyExistsError, PreconditionError):
            return None
        except Exception as exc:
            raise classify(exc, f"s3://{self.bucket}/{key}") from exc

    def put_if_match(self, key: str, data: bytes, etag: str) -> str | None:
        import obstore
        from obstore.exceptions import PreconditionError

        try:
            return obstore.put(self._store, key, data, mode={"e_tag": etag})["e_tag"]
        except (PreconditionError, FileNotFoundError):
            return None
        except Exception as exc:
            raise classify(exc, f"s3://{self.bucket}/{key}") from exc

    def head(self, key: str) -> ObjectMeta | None:
        import obstore

        try:
            meta = self._call(obstore.head, key)
        except FileNotFoundError:
            return None
        return _meta(meta)

    def list(self, prefix: str) -> Iterator[ObjectMeta]:
        import obstore

        prefix = prefix.rstrip("/") + "/" if prefix else ""
        try:
            for batch in obstore.list(self._store, prefix, chunk_size=1000):
                for meta in batch:
                    yield _meta(meta)
        except FileNotFoundError as exc:
            if "NoSuchBucket" in str(exc):
                raise StorageAccessError(f"s3://{self.bucket}: the bucket does not exist") from exc
            return
        except StorageAccessError:
            raise
        except Exception as exc:
            raise classify(exc, f"s3://{self.bucket}/{prefix}") from exc

    def list_dir(self, prefix: str) -> tuple[Names, Names]:
        import obstore

        prefix = prefix.rstrip("/") + "/" if prefix else ""
        listed = self._call(obstore.list_with_delimiter, prefix)
        dirs = sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in listed["common_prefixes"])
        files = sorted(o["path"].rsplit("/", 1)[-1] for o in listed["objects"])
        return dirs, files

    def delete(self, key: str) -> None:
        import obstore

        try:
            self._call(obstore.delete, key)
        except FileNotFoundError:
            pass

    def delete_prefix(self, prefix: str) -> int:
        import obstore

        keys = [m.key for m in self.list(prefix)]
        for start in range(0, len(keys), 1000):  # S3 DeleteObjects takes 1000 keys a request
            self._call(obstore.delete, keys[start : start + 1000])
        return len(keys)

    def download(self, key: str, target: Path) -> None:
        """Stream ``key`` into ``target`` block by block (never the whole object in memory)."""
        with open(target, "wb") as fh:
            for block in self.iter_chunks(key):
                fh.write(block)


def _meta(meta: Any) -> ObjectMeta:  # obstore's ObjectMeta (a TypedDict)
    return ObjectMeta(
        meta["path"], int(meta["size"]), int(meta["last_modified"].timestamp() * 1e9), str(meta.get("e_tag") or "")
    )


# The status code as the clients print it ("403 Forbidden", "(403)"), never digits inside another number: a failed
# request's message carries its elapsed time ("in 5.403811ms"), its port and its key, and a bare "403" substring
# once turned an unreachable endpoint into "access denied" in CI.
_HTTP_403 = re.compile(r"(?<![\w.:/])403(?![\w.])")


@overload
def classify(exc: BaseException, url: str, *, known_only: Literal[False] = False) -> StorageAccessError: ...


@overload
def classify(exc: BaseException, url: str, *, known_only: bool) -> StorageAccessError | None: ...


def classify(exc: BaseException, url: str, *, known_only: bool = False) -> StorageAccessError | None:
    """A ``StorageAccessError`` that names ``url`` and says which of the usual causes this is (None with
    ``known_only`` when it is none of them)."""
    text = str(exc)
    low = text.lower()
    forbidden = _HTTP_403.search(text) is not None
    if (
        any(s in text for s in ("InvalidAccessKeyId", "SignatureDoesNotMatch", "ExpiredToken"))
        or forbidden
        and "signature" in low
    ):
        cause = "the credentials were refused (check AWS_ACCESS_KEY_ID / AWS_PROFILE / --storage-option)"
    elif "AccessDenied" in text or forbidden or "forbidden" in low:
        cause = "access denied: these credentials may not read or write here"
    elif "NoSuchBucket" in text:
        cause = "the bucket does not exist"
    elif any(
        s in low
        for s in (
            "connection refused",
            "error sending request",
            "dns error",
            "timed out",
            "connect error",
            "tcp connect",
            "could not connect",
            "connection reset",
        )
    ):
        cause = "the endpoint cannot be reached (is the server up, and AWS_ENDPOINT_URL right?)"
    elif known_only:
        return None
    else:
        cause = f"{type(exc).__name__}: {text.splitlines()[0][:300] if text else ''}"
    return StorageAccessError(f"{url}: {cause}")
