"""What the bench scripts measure the same way (run as ``python bench/<script>.py``: this folder is on the path)."""

from __future__ import annotations

import resource


def children_cpu() -> float:
    """User + system seconds of every finished child process (and theirs: ffmpeg under ours), so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime
