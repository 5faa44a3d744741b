"""One writer per store: a lease object, taken with a conditional write, renewed while the run lives.

``STORE/_lease.json`` holds the owner (host, pid), the run id and an expiry. It is taken with ``If-None-Match: *``
(``O_EXCL`` on a local disk), so of two runs starting at once exactly one gets it; a background thread renews it
with ``If-Match`` on its own version every ``ttl/3`` seconds. A lease is stale when its expiry has passed, or —
on the same host — when its pid is gone (a SIGKILLed run is taken over at once, not after the TTL). Taking over a
stale lease is again a conditional write (``If-Match`` on the stale version), so two runs that both see it stale
cannot both win.

A run whose renewal fails (the lease was taken over after it stalled longer than the TTL) raises
``LeaseLostError`` at its next ``check()`` — the session checks before every commit — and commits nothing more.
Even then no row is lost or duplicated: each commit is one Delta transaction tagged with its run id, and arrays
are content-keyed (see ``piv3etl.store.session``).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from typing import Any

from piv3etl.errors import LeaseLostError, StorageAccessError, StoreLockedError
from piv3etl.store.location import Location, as_location

log = logging.getLogger(__name__)

LEASE_NAME = "_lease.json"
OLD_LOCK_NAME = ".lock"  # releases before 0.3 (an O_EXCL file, local stores only)
DEFAULT_TTL_S = 60.0

__all__ = ["StoreLease", "StoreLock", "StoreLockedError", "LeaseLostError", "LEASE_NAME"]


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class StoreLease:
    """``with StoreLease(store_root, run_id):`` — refuses (or waits, ``wait_s``) while another run holds it."""

    def __init__(
        self,
        root: str | os.PathLike[str] | Location,
        run_id: str,
        *,
        wait_s: float = 0.0,
        poll_s: float = 0.5,
        ttl_s: float = DEFAULT_TTL_S,
    ):
        self.root = as_location(root)
        self.obj = self.root / LEASE_NAME
        self.run_id, self.wait_s, self.poll_s, self.ttl_s = run_id, wait_s, poll_s, ttl_s
        self._etag: str | None = None
        self._lost: str | None = None
        self._stop = threading.Event()
        self._renewer: threading.Thread | None = None
        self._guard = threading.Lock()

    # -- the lease object -------------------------------------------------------------------------------------------

    def _payload(self) -> bytes:
        now = time.time()
        return json.dumps(
            {
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "run_id": self.run_id,
                "since": now,
                "expires": now + self.ttl_s,
                "ttl_s": self.ttl_s,
            }
        ).encode()

    def holder(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.obj.read_bytes())
        except FileNotFoundError:
            return None
        except ValueError:
            return {}  # being written, or damaged: judged by its age

    def _stale(self, info: dict[str, Any] | None, meta: Any) -> bool:
        if not info:  # unreadable: a writer died mid-write (local) — stale once older than the TTL
            return meta is not None and time.time() - meta.mtime_ns / 1e9 > self.ttl_s
        if info.get("host") == socket.gethostname() and not pid_alive(int(info.get("pid", -1))):
            return True
        return time.time() > float(info.get("expires", 0))

    def _try_take(self) -> bool:
        etag = self.obj.create(self._payload())
        if etag is not None:
            self._etag = etag
            return True
        meta = self.obj.head()
        if meta is None:
            return False  # released meanwhile: try again at once
        info = self.holder()
        if self._stale(info, meta):
            etag = self.obj.replace_if(self._payload(), meta.etag)
            if etag is not None:
                log.warning("%s: took over the stale lease of run %s", self.root, (info or {}).get("run_id", "?"))
                self._etag = etag
                return True
        return False

    def acquire(self) -> None:
        deadline = time.monotonic() + self.wait_s
        self._check_old_lock()
        while True:
            if self._try_take():
                self._start_renewing()
                return
            if time.monotonic() >= deadline:
                raise self._locked(self.holder())
            time.sleep(self.poll_s)

    def wait_until_free(self) -> None:
        """Return once no live run holds the lease (waiting up to ``wait_s``), without taking it.

        A command calls this before it starts a cluster, so a store in use is refused in a second rather than
        after the cluster and the flow engine have started; the run still takes the lease itself (a run that
        starts in between is refused then, as before)."""
        deadline = time.monotonic() + self.wait_s
        self._check_old_lock()
        while True:
            meta = self.obj.head()
            if meta is None:
                return
            info = self.holder()
            if self._stale(info, meta):
                return
            if time.monotonic() >= deadline:
                raise self._locked(info)
            time.sleep(self.poll_s)

    def _locked(self, info: dict[str, Any] | None) -> StoreLockedError:
        info = info or {}
        return StoreLockedError(
            f"{self.root}: store is in use by run {info.get('run_id', '?')} (pid {info.get('pid', '?')} on "
            f"{info.get('host', '?')}, lease until {_when(info.get('expires'))}); wait for it to finish or "
            "pass --wait SECONDS"
        )

    def _check_old_lock(self) -> None:
        """A store written by an older release may hold its ``.lock`` file: honoured while its pid lives."""
        if not self.root.is_local:
            return
        old = self.root.path / OLD_LOCK_NAME
        try:
            info = json.loads(old.read_text())
        except (OSError, ValueError):
            return
        if info.get("host") == socket.gethostname() and not pid_alive(int(info.get("pid", -1))):
            old.unlink(missing_ok=True)
            return
        raise StoreLockedError(
            f"{self.root}: store is in use by run {info.get('run_id', '?')} of an older "
            f"piv3etl (pid {info.get('pid', '?')}); wait for it to finish"
        )

    # -- renewal ----------------------------------------------------------------------------------------------------

    def _start_renewing(self) -> None:
        self._stop.clear()
        self._renewer = threading.Thread(target=self._renew_loop, name="piv3etl-lease", daemon=True)
        self._renewer.start()

    def _renew_loop(self) -> None:
        while not self._stop.wait(self.ttl_s / 3):
            try:
                self.renew()
            except StorageAccessError as exc:  # transient: the next renewal may get through before expiry
                log.warning("%s: lease renewal failed (%s); retrying", self.root, exc)

    def renew(self) -> None:
        with self._guard:
            if self._etag is None or self._lost:
                return
            etag = self.obj.replace_if(self._payload(), self._etag)
            if etag is None:
                info = self.holder() or {}
                self._lost = f"run {info.get('run_id', '?')} on {info.get('host', '?')}"
                log.error("%s: the lease was taken over by %s", self.root, self._lost)
                return
            self._etag = etag

    def check(self) -> None:
        """Raise ``LeaseLostError`` if another run took the lease over (call before committing)."""
        if self._lost:
            raise LeaseLostError(
                f"{self.root}: run {self.run_id} lost its lease to {self._lost} (it stalled "
                f"longer than the {self.ttl_s:.0f} s lease); nothing more is committed — rerun "
                "to finish, completed units are kept"
            )

    def release(self) -> None:
        self._stop.set()
        if self._renewer is not None:
            self._renewer.join(timeout=5)
        with self._guard:
            try:
                if self._etag is not None and not self._lost:
                    meta = self.obj.head()
                    if meta is not None and meta.etag == self._etag:
                        self.obj.unlink()
            except StorageAccessError as exc:  # the store is unreachable: the lease expires by itself
                log.warning("%s: could not release the lease (%s); it expires in %.0f s", self.root, exc, self.ttl_s)
            finally:
                self._etag = None

    def __enter__(self) -> StoreLease:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


StoreLock = StoreLease  # the name used before leases


def _when(expires: Any) -> str:
    try:
        return time.strftime("%H:%M:%S", time.localtime(float(expires)))
    except (TypeError, ValueError):
        return "?"
