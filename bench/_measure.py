"""What the bench scripts measure the same way (run as ``python bench/<script>.py``: this folder is on the path)."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


def children_cpu() -> float:
    """User + system seconds of every finished child process (and theirs: ffmpeg under ours), so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


@dataclass(frozen=True)
class ChildRun:
    """One fresh process as the benches time it: wall seconds, the CPU seconds of it and every process it waited
    for (LibRaw's threads, ffmpeg, Dask workers), its peak RSS, and what it printed."""

    wall_s: float
    cpu_s: float
    peak_rss_mib: float
    returncode: int
    stdout: str
    stderr: str

    def last_json(self) -> Any:
        """The JSON a bench child prints as its last line (its own figures)."""
        return json.loads(self.stdout.strip().splitlines()[-1])


def run_child(
    command: Sequence[str],
    *,
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike[str] | None = None,
    ok: tuple[int, ...] = (0,),
) -> ChildRun:
    """Run ``command`` once and measure it with ``wait4`` (only this child and its descendants: nothing else
    the bench does is counted). Exits naming the command and its stderr on an exit code outside ``ok``.

    Output goes through files, not pipes: a pipe that fills blocks the child, and reading it would need the
    child's exit first, which ``wait4`` must be the one to collect."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen(list(command), stdout=out, stderr=err, text=True, env=env, cwd=cwd)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = code = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        run = ChildRun(wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, code, out.read(), err.read())
    if code not in ok:
        name = " ".join(str(Path(c).name) if i == 0 else str(c) for i, c in enumerate(command))
        raise SystemExit(f"{name[:300]} exited {code}:\n{run.stderr[-2000:]}")
    return run
