"""Content hashes: a file's sha256 is the sha256 of its bytes, whatever its size against the read buffer."""

import hashlib

import numpy as np
import pytest

from piv3etl.hashing import sha256_file


@pytest.mark.parametrize("n", [0, 1, (1 << 18) - 1, 1 << 18, (1 << 18) + 1, (5 << 20) + 3])
def test_a_files_sha256_is_that_of_its_bytes(tmp_path, n):
    data = np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes()
    path = tmp_path / "input.bin"
    path.write_bytes(data)
    assert sha256_file(path) == hashlib.sha256(data).hexdigest()
    assert sha256_file(str(path)) == sha256_file(path)
