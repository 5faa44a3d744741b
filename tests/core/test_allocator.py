"""``keep_freed_memory`` gives a running process the workers' allocator settings: a thread's second large buffer
reuses the first one's pages. A setting in the environment stays the environment's. Under those settings,
``zero_filled_allocations`` hands out zeroes where reused memory would keep an earlier buffer's bytes."""

import platform
import subprocess
import sys
from pathlib import Path

import pytest

from piv3etl.allocator import SETTINGS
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


REUSE_A_FREED_BUFFER = """
import contextlib, ctypes
from piv3etl.allocator import zero_filled_allocations
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, (ctypes.c_size_t,), (ctypes.c_void_p,)
N = 64 << 20
def refill(block):
    old = libc.malloc(N)
    ctypes.memset(old, 0xAB, N)
    libc.free(old)
    with block():
        new = libc.malloc(N)  # the same memory again: no mmaps, no trimming
    seen = ctypes.string_at(new + 4096, 1 << 20)  # past the chunk's header, which free() rewrites
    libc.free(new)
    return max(set(seen), key=seen.count)
print(refill(contextlib.nullcontext), refill(zero_filled_allocations), refill(contextlib.nullcontext))
"""


def _most_common_byte_of_reused_memory(env_extra: dict[str, str]) -> list[int]:
    env = glibc_defaults_env(**SETTINGS, **env_extra)
    out = subprocess.run(
        [sys.executable, "-c", REUSE_A_FREED_BUFFER], env=env, cwd=REPO, capture_output=True, text=True, check=True
    )
    return [int(b) for b in out.stdout.split()]


def test_zero_filled_allocations_hands_out_zeroes_where_reused_memory_keeps_old_bytes():
    before, inside, after = _most_common_byte_of_reused_memory({})
    assert (before, inside, after) == (0xAB, 0, 0xAB), "only the block's allocations are zeroed"


def test_zero_filled_allocations_restores_the_users_malloc_perturb():
    """glibc fills new memory with the complement of MALLOC_PERTURB_'s byte: 0x37 → 0xC8, before and after."""
    assert _most_common_byte_of_reused_memory({"MALLOC_PERTURB_": str(0x37)}) == [0xC8, 0, 0xC8]
