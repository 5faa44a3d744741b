"""Content hashes and cache keys."""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

import numpy as np

from piv3etl import PIPELINE_VERSION

_BLOCK = 4 << 20


def sha256_file(path: str | os.PathLike[str]) -> str:
    # file_digest reads into one reused buffer. A fresh 4 MiB bytes object per read cost ~15 % more CPU where the
    # planner runs, under glibc's default allocator settings: 45 against 38-39 ms per 50 MB bench DNG (2026-12-25).
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def sha256_array(array: np.ndarray) -> str:
    """sha256 of the array's bytes in C order (dtype and shape are checked separately).

    A strided view (a raw's visible area inside LibRaw's buffer) is hashed a few MiB of rows at a time: the same
    digest as of a C-order copy, without a second full-size copy in memory."""
    if array.flags.c_contiguous or array.ndim == 0 or array.size == 0:
        return hashlib.sha256(np.ascontiguousarray(array).data).hexdigest()
    digest = hashlib.sha256()
    rows = max(1, _BLOCK // array[0].nbytes)
    for start in range(0, array.shape[0], rows):
        digest.update(np.ascontiguousarray(array[start : start + rows]).data)
    return digest.hexdigest()


def stable_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def cache_key(source_sha256: str, params: dict[str, Any], stage: str) -> str:
    """Key of one unit of work: input content + resolved parameters + code version of that stage."""
    payload = stable_json({"sha256": source_sha256, "params": params, "stage": stage, "code": PIPELINE_VERSION})
    return hashlib.sha256(payload.encode()).hexdigest()
