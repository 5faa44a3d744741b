import json
import subprocess
import sys

import pytest

from piv3etl.store.lock import StoreLock, StoreLockedError


def test_second_lock_is_refused_with_the_holder_named(tmp_path):
    with StoreLock(tmp_path, "run-a"):
        with pytest.raises(StoreLockedError, match="run-a"):
            StoreLock(tmp_path, "run-b").acquire()
    with StoreLock(tmp_path, "run-b"):
        pass


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket

    (tmp_path / ".lock").write_text(
        json.dumps({"host": socket.gethostname(), "pid": int(dead.stdout), "run_id": "crashed"})
    )
    with StoreLock(tmp_path, "run-c") as lock:
        assert lock.holder()["run_id"] == "run-c"


def test_wait_gives_up_after_the_timeout(tmp_path):
    with StoreLock(tmp_path, "run-a"):
        with pytest.raises(StoreLockedError, match="--wait"):
            StoreLock(tmp_path, "run-b", wait_s=0.3, poll_s=0.1).acquire()
