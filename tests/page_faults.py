"""Minor page faults of a thread that fills a large buffer, frees it and fills another: whether the allocator gave
the first one's pages back to the kernel (which must fault them in, zeroed, again) or kept them for the second."""

from __future__ import annotations

import os
import resource

BUFFER = 200 << 20  # the size of LibRaw's working image for a 30 MP raw, roughly
# The fewest faults filling a fresh buffer costs: one per 2 MiB when the kernel backs it with transparent huge
# pages (one per 4 KiB page otherwise), less a margin.
FRESH_FAULTS = int(BUFFER / (2 << 20) * 0.9)
# A second buffer that reuses the first one's pages costs at most this many.
REUSED_FAULTS = FRESH_FAULTS // 20


def faults_of_a_second_large_buffer() -> tuple[int, int]:
    """(first, second): this thread's minor page faults while it fills a 200 MiB buffer, frees it, and fills a
    second one of the same size, as a worker does for each raw."""
    import numpy as np

    def filled() -> int:
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
        buffer = np.ones(BUFFER, np.uint8)
        faults = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before
        del buffer
        return faults

    return filled(), filled()


# For a fresh interpreter: prints the two counts, measured on a new thread, after the optional setup statement.
IN_A_THREAD = (
    "import threading; from tests.page_faults import faults_of_a_second_large_buffer as f; {setup}; "
    "out = []; t = threading.Thread(target=lambda: out.append(f())); t.start(); t.join(); print(*out[0])"
)


def glibc_defaults_env(**extra: str) -> dict[str, str]:
    """This process's environment without any ``MALLOC_*`` variable (glibc's defaults), plus ``extra``."""
    return {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")} | extra
