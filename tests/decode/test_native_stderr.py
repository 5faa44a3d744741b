import os

import numpy as np
import pytest

from piv3etl.decode.image import decode_image
from piv3etl.decode.native_stderr import JPEG_CORRUPT, watch_stderr
from piv3etl.errors import CorruptInputError
from tests.helpers import jpeg_bytes, textured


def test_corrupt_jpeg_data_is_an_error_not_a_damaged_image(tmp_path):
    data = jpeg_bytes(textured(128, 128))
    damaged = bytearray(data)
    mid = len(damaged) // 2
    damaged[mid : mid + 40] = np.random.default_rng(0).integers(0, 255, 40, dtype=np.uint8).tobytes()
    p = tmp_path / "damaged.jpg"
    p.write_bytes(bytes(damaged))  # libjpeg decodes this to an image and only warns on stderr
    with pytest.raises(CorruptInputError, match="corrupt data .*Corrupt JPEG data"):
        decode_image(p)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(CorruptInputError):
        decode_image(cut)
    ok = tmp_path / "ok.jpg"
    ok.write_bytes(data)
    assert decode_image(ok).shape == (128, 128, 3)


def test_unrelated_stderr_output_is_passed_through(capfd):
    with watch_stderr("x", JPEG_CORRUPT):
        os.write(2, b"hello from a native library\n")
    assert "hello from a native library" in capfd.readouterr().err
    with pytest.raises(CorruptInputError, match="x: the decoder reports corrupt data"):
        with watch_stderr("x", JPEG_CORRUPT):
            os.write(2, b"Corrupt JPEG data: bad Huffman code\n")
