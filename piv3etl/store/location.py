"""Where a store or an input tree lives: a local directory, a ``file://`` URL or ``s3://bucket/prefix``.

``as_location(x)`` is the one door: every function that takes a store or input root accepts a path, a URL string
or a ``Location`` and calls it first. A ``Location`` joins like a path (``loc / "manifests"``), reads and writes
objects through ``piv3etl.store.objects``, and hands the right settings to each library that opens it: zarr
(``zarr_store``), delta-rs (``delta_uri`` / ``delta_options``) and DuckDB (``duckdb_secret``).

Options given on the command line (``--storage-option``) are remembered per bucket in this process
(``register_options``), so a URL that reaches a flow as a plain string finds them again; a ``Location`` pickled
to a Dask worker carries them in memory. Neither ``str`` nor ``repr`` of a ``Location`` ever shows them.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import unquote, urlsplit

from piv3etl.errors import ConfigError
from piv3etl.store.credentials import S3Settings, redact, resolve_s3
from piv3etl.store.objects import LocalObjects, ObjectMeta, S3Objects

_OPTIONS: dict[str, dict[str, str]] = {}  # bucket → --storage-option values given in this process
_CLIENTS: dict[tuple[Any, ...], Any] = {}  # (pid, bucket, settings) → client; per process (clients do not survive fork)
_CLIENTS_LOCK = threading.Lock()
# obstore's runtime does not survive fork(): a child forked after its parent used obstore (a torch DataLoader
# worker, say) hangs in it, even through a store it creates itself (checked with obstore 0.12). Such children read
# arrays through s3fs instead, whose event loop is reset after a fork. A child forked from a process that never
# used obstore (a fork server's: piv3etl.data.loader starts its workers so) and spawned processes (Dask workers)
# use obstore as any process does.
_OBSTORE_USED = False  # this process has created an obstore client
_FORKED = False  # forked from a process that had: obstore is unsafe here


def _after_fork_in_child() -> None:
    global _FORKED, _OBSTORE_USED
    _FORKED = _FORKED or _OBSTORE_USED
    _OBSTORE_USED = False
    _CLIENTS.clear()


def _obstore_used() -> None:
    global _OBSTORE_USED
    _OBSTORE_USED = True


os.register_at_fork(after_in_child=_after_fork_in_child)


def register_options(url: str, options: dict[str, str]) -> None:
    """Remember ``options`` for every later ``Location`` of ``url``'s bucket in this process."""
    split = urlsplit(str(url))
    if split.scheme == "s3" and options:
        _OPTIONS[split.netloc] = dict(options)


def is_url(text: str | os.PathLike[str]) -> bool:
    return isinstance(text, str) and "://" in text


class Location:
    """A store or input root (see module doc). Immutable; cheap to create and to pickle."""

    __slots__ = ("scheme", "bucket", "key", "_options", "_settings")

    def __init__(self, scheme: str, bucket: str, key: str, options: dict[str, str] | None = None):
        self.scheme, self.bucket, self.key = scheme, bucket, key.strip("/") if scheme == "s3" else key
        self._options = dict(options if options is not None else _OPTIONS.get(bucket, {}))
        self._settings: S3Settings | None = None

    # -- identity --------------------------------------------------------------------------------------------------

    @property
    def is_local(self) -> bool:
        return self.scheme == "file"

    @property
    def url(self) -> str:
        """The canonical name: an absolute path for a local location, ``s3://bucket/key`` otherwise."""
        if self.is_local:
            return self.key
        return f"s3://{self.bucket}/{self.key}" if self.key else f"s3://{self.bucket}"

    @property
    def path(self) -> Path:
        """The local directory (local locations only)."""
        if not self.is_local:
            raise ConfigError(f"{self.url} is on object storage; this operation needs a local path")
        return Path(self.key)

    @property
    def name(self) -> str:
        return PurePosixPath(self.key).name

    @property
    def parent(self) -> Location:
        return self._derive(str(PurePosixPath(self.key).parent) if self.key not in ("", "/") else self.key)

    def __truediv__(self, part: str) -> Location:
        part = str(part).strip("/")
        if not part:
            return self
        key = f"{self.key.rstrip('/')}/{part}" if self.key else part
        return self._derive(key)

    def _derive(self, key: str) -> Location:
        loc = Location(self.scheme, self.bucket, key, self._options)
        loc._settings = self._settings
        return loc

    def at(self, url: str) -> Location:
        """Another object of the same bucket (or disk) by its URL, sharing this location's resolved settings."""
        other = as_location(url, self._options)
        if (other.scheme, other.bucket) == (self.scheme, self.bucket):
            return self._derive(other.key)
        return other

    def relative_to(self, other: Location) -> str:
        base = other.key.rstrip("/") + "/"
        if self.scheme != other.scheme or self.bucket != other.bucket or not (self.key + "/").startswith(base):
            raise ValueError(f"{self.url} is not under {other.url}")
        return self.key[len(base) :]

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"Location({self.url!r})"

    def __fspath__(self) -> str:
        return str(self.path)  # local only: a remote location used as a path fails loudly

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Location) and (self.scheme, self.bucket, self.key) == (
            other.scheme,
            other.bucket,
            other.key,
        )

    def __hash__(self) -> int:
        return hash((self.scheme, self.bucket, self.key))

    def __getstate__(self) -> tuple[Any, ...]:
        return (self.scheme, self.bucket, self.key, self._options)

    def __setstate__(self, state: tuple[Any, ...]) -> None:
        self.scheme, self.bucket, self.key, self._options = state
        self._settings = None

    # -- settings for the libraries --------------------------------------------------------------------------------

    @property
    def settings(self) -> S3Settings:
        if self.is_local:
            raise ConfigError(f"{self.url} is local: no S3 settings")
        if self._settings is None:
            self._settings = resolve_s3(self._options, self.url)
        return self._settings

    def secrets(self) -> list[str]:
        return [] if self.is_local or self._settings is None else self._settings.secrets()

    def redact(self, text: str) -> str:
        return redact(text, self.secrets())

    @property
    def objects(self) -> LocalObjects | S3Objects:
        if self.is_local:
            return _LOCAL
        if _FORKED:
            raise ConfigError(
                f"{self.url}: store objects cannot be read in a forked process (obstore does not "
                "survive fork); read the manifests before forking, or use the 'spawn' start method"
            )
        settings = self.settings
        ident = (os.getpid(), self.bucket, settings)
        with _CLIENTS_LOCK:
            client = _CLIENTS.get(ident)
            if client is None:
                from obstore.store import S3Store

                _obstore_used()
                client = _CLIENTS[ident] = S3Objects(
                    self.bucket, S3Store(self.bucket, **settings.obstore_kwargs()), self.url
                )
        return client

    def zarr_store(self, *, read_only: bool = False, direct: bool = True) -> Any:
        """A zarr v3 store rooted here: zarr's ``LocalStore`` (with ``direct``, writing large objects with
        ``O_DIRECT``: ``piv3etl.store.direct_io``), or s3fs's / obstore's store for S3 (``array_client``; always
        s3fs in a forked child)."""
        if self.is_local:
            from zarr.storage import LocalStore

            from piv3etl.store.direct_io import DirectLocalStore

            return (DirectLocalStore if direct else LocalStore)(self.path, read_only=read_only)
        settings = self.settings
        if settings.array_client == "s3fs" or _FORKED:
            from zarr.storage import FsspecStore

            return FsspecStore.from_url(
                f"s3://{self.bucket}/{self.key}", read_only=read_only, storage_options=settings.s3fs_kwargs()
            )
        from obstore.store import S3Store
        from zarr.storage import ObjectStore

        _obstore_used()
        return ObjectStore(
            S3Store(self.bucket, prefix=self.key or None, **settings.obstore_kwargs()), read_only=read_only
        )

    def delta_uri(self) -> str:
        return self.url

    def delta_options(self) -> dict[str, str] | None:
        return None if self.is_local else self.settings.delta_options()

    def duckdb_secret(self) -> str | None:
        return None if self.is_local else self.settings.duckdb_secret()

    # -- objects ---------------------------------------------------------------------------------------------------

    def _k(self) -> str:
        return self.key

    def read_bytes(self) -> bytes:
        return self.objects.get(self._k())

    def read_text(self) -> str:
        return self.read_bytes().decode()

    def write_bytes(self, data: bytes) -> str:
        """Write the whole object; readers see the old content or the new, never a part. Returns its etag."""
        return self.objects.put(self._k(), bytes(data))

    def write_text(self, text: str) -> str:
        return self.write_bytes(text.encode())

    def upload(self, source: Path) -> str:
        """This object becomes a copy of the local file ``source`` (whole, never a part). Returns its etag."""
        return self.objects.put_file(self._k(), source)

    def create(self, data: bytes) -> str | None:
        """Write only if nothing is here (``If-None-Match: *`` / ``O_EXCL``): the etag, or None if taken."""
        return self.objects.put_if_absent(self._k(), bytes(data))

    def replace_if(self, data: bytes, etag: str) -> str | None:
        """Write only if the object is still version ``etag`` (``If-Match``): the new etag, or None."""
        return self.objects.put_if_match(self._k(), bytes(data), etag)

    def head(self) -> ObjectMeta | None:
        return self.objects.head(self._k())

    def exists(self) -> bool:
        return self.head() is not None

    def is_dir(self) -> bool:
        """A local directory, or an S3 prefix with at least one object under it."""
        if self.is_local:
            return self.path.is_dir()
        return next(iter(self.objects.list(self._k())), None) is not None

    def walk(self) -> Iterator[tuple[str, ObjectMeta]]:
        """Every object under this location, recursively, as (relative key, metadata), sorted by key."""
        base = self._k().rstrip("/") + "/"
        for meta in sorted(self.objects.list(self._k()), key=lambda m: m.key):
            yield meta.key[len(base) :], meta

    def list_dir(self) -> tuple[list[str], list[str]]:
        """Names of the immediate sub-directories (prefixes) and objects here."""
        return self.objects.list_dir(self._k())

    def unlink(self) -> None:
        self.objects.delete(self._k())

    def remove_tree(self) -> int:
        return self.objects.delete_prefix(self._k())

    def iter_chunks(self) -> Iterator[bytes]:
        return self.objects.iter_chunks(self._k())

    def download(self, target: Path) -> None:
        self.objects.download(self._k(), target)


_LOCAL = LocalObjects()


def as_location(root: str | os.PathLike[str] | Location, options: dict[str, str] | None = None) -> Location:
    """A ``Location`` for a path, a ``file://`` or ``s3://`` URL, or an existing ``Location``."""
    if isinstance(root, Location):
        return root
    text = os.fspath(root) if not isinstance(root, str) else root
    if is_url(text):
        split = urlsplit(text)
        if split.scheme == "file":
            if split.netloc not in ("", "localhost"):
                raise ConfigError(f"{text}: a file:// URL names a local path (file:///abs/path)")
            return Location("file", "", str(Path(unquote(split.path)).resolve()))
        if split.scheme in ("s3", "s3a"):
            if not split.netloc:
                raise ConfigError(f"{text}: an S3 URL needs a bucket (s3://bucket/prefix)")
            return Location("s3", split.netloc, unquote(split.path), options)
        raise ConfigError(f"{text}: unsupported URL scheme {split.scheme!r}; use a local path, file:// or s3://")
    return Location("file", "", str(Path(text).expanduser().resolve()))
