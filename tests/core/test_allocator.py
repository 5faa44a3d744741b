"""``keep_freed_memory`` gives a running process the workers' allocator settings: a thread's second large buffer
reuses the first one's pages. A setting in the environment stays the environment's."""

import platform
import subprocess
import sys
from pathlib import Path

import pytest

from tests.page_faults import FRESH_FAULTS, IN_A_THREAD, REUSED_FAULTS, glibc_defaults_env

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")

APPLY = "from piv3etl.allocator import keep_freed_memory; print(*keep_freed_memory())"


def _in_a_fresh_process(env_extra: dict[str, str]) -> tuple[list[str], int, int]:
    env = glibc_defaults_env(**env_extra)
    code = IN_A_THREAD.format(setup=APPLY)
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    applied, faults = out.stdout.splitlines()
    first, second = map(int, faults.split())
    return applied.split(), first, second


def test_after_keep_freed_memory_a_threads_second_large_buffer_reuses_the_first_ones_pages():
    applied, first, second = _in_a_fresh_process({})
    assert applied == ["MALLOC_ARENA_MAX", "MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_"]
    assert first >= FRESH_FAULTS, first
    assert second <= REUSED_FAULTS, (first, second)


def test_a_setting_in_the_environment_is_left_as_the_user_set_it():
    """mmaps allowed by the user: the large buffers are mmapped again, and faulted in again."""
    applied, first, second = _in_a_fresh_process({"MALLOC_MMAP_MAX_": "65536"})
    assert applied == ["MALLOC_ARENA_MAX", "MALLOC_TRIM_THRESHOLD_"]
    assert first >= FRESH_FAULTS and second >= FRESH_FAULTS, (first, second)
