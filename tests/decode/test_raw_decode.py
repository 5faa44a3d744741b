import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rawpy

from piv3etl.allocator import SETTINGS as ALLOCATOR_SETTINGS
from piv3etl.config import RawConfig
from piv3etl.decode.raw import RawReader, decode_raw, develop_params, postprocess_kwargs
from piv3etl.errors import InputError
from tests.helpers import jpeg_bytes, known_mosaic, textured, tiny_dng
from tests.page_faults import glibc_defaults_env

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("cfa", ["RGGB", "GRBG", "BGGR", "GBRG"])
def test_mosaic_is_bit_exact_and_cfa_reported(tmp_path, cfa):
    p = tmp_path / "x.dng"
    mosaic = tiny_dng(
        p, cfa=cfa, make="HUAWEI", model="EML-L29", black=64, white=1023, mosaic=known_mosaic(black=64, white=1023)
    )
    out = decode_raw(p, RawConfig())
    assert out.mosaic.dtype == np.uint16 and np.array_equal(out.mosaic, mosaic)
    assert out.meta.cfa_pattern == cfa
    assert out.meta.black_levels == [64, 64, 64, 64] and out.meta.white_level == 1023
    assert out.image.shape == (64, 96, 3) and out.image.dtype == np.uint8


def test_developed_image_equals_bare_rawpy_with_recorded_params(tmp_path):
    p = tmp_path / "x.dng"
    tiny_dng(p)
    cfg = RawConfig(linear16=True)
    out = decode_raw(p, cfg)
    with rawpy.imread(str(p)) as raw:
        bare = raw.postprocess(**postprocess_kwargs(develop_params(cfg)))
    assert np.array_equal(out.image, bare)
    assert out.linear16 is not None and out.linear16.dtype == np.uint16 and out.linear16.shape == bare.shape
    assert out.params["develop"]["demosaic_algorithm"] == "AHD"


def test_the_reader_lends_libraws_mosaic_read_only_and_developing_leaves_it_unchanged(tmp_path):
    """The ingest stores the mosaic on a writer thread while LibRaw develops from the same file: the view it gets
    must be LibRaw's untouched raw samples, which nobody can write into; ``decode_raw`` hands out its own copy."""
    p = tmp_path / "x.dng"
    mosaic = tiny_dng(p, mosaic=known_mosaic(black=512, white=16383))
    with RawReader(p, RawConfig(linear16=True)) as reader:
        lent = reader.mosaic
        assert lent is not None and not lent.flags.writeable and not lent.flags.owndata
        with pytest.raises(ValueError, match="read-only"):
            lent[0, 0] = 0
        reader.develop()
        reader.develop_linear()
        assert lent.dtype == np.uint16 and np.array_equal(lent, mosaic)
    owned = decode_raw(p, RawConfig()).mosaic
    assert owned.flags.owndata and owned.flags.writeable and np.array_equal(owned, mosaic)


def test_non_raw_content_raises_input_error_naming_file(tmp_path):
    p = tmp_path / "fake.dng"
    p.write_bytes(jpeg_bytes(textured(32, 32)))
    with pytest.raises(InputError) as exc:
        decode_raw(p, RawConfig())
    assert str(p) in str(exc.value)


# A header mutation of the corpus's dng/Blackmagic.dng that a fuzz run made (tests/flows/test_fuzz.py, 2026-12-24):
# offset → new byte. LibRaw then reads a 6016×4128 raw out of the 4128×2176 file and leaves part of its buffer
# unwritten. Positions and values only: the file itself comes from the corpus.
BLACKMAGIC_HEADER_MUTATION = {45: 23, 107: 244, 140: 78, 316: 167, 351: 50, 371: 149, 452: 139, 465: 175}

OPEN_AFTER_FREEING = """
import hashlib, sys, numpy as np, rawpy
from piv3etl.config import RawConfig
from piv3etl.decode.raw import RawReader
def digest(a):
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
def leave_freed(pattern):  # what an earlier unit leaves in the heap
    np.full(200_000_000, pattern, np.uint8)
for pattern in (0xAB, 0x37):
    leave_freed(pattern)
    bare = rawpy.imread(sys.argv[1])
    print("bare", digest(bare.raw_image_visible))
    bare.close()
    leave_freed(pattern)
    with RawReader(sys.argv[1], RawConfig()) as reader:
        print("ours", digest(reader.mosaic), digest(reader.develop()))
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the workers' allocator settings are glibc's")
def test_a_damaged_raw_decodes_the_same_whatever_an_earlier_unit_left_in_memory(tmp_path, corpus):
    """Under the workers' allocator settings (no mmaps: freed memory is reused as it is), twice in one process."""
    damaged = bytearray((corpus / "dng" / "Blackmagic.dng").read_bytes())
    for offset, value in BLACKMAGIC_HEADER_MUTATION.items():
        damaged[offset] = value
    path = tmp_path / "header-04-Blackmagic.dng"
    path.write_bytes(bytes(damaged))
    env = glibc_defaults_env(**ALLOCATOR_SETTINGS)
    out = subprocess.run(
        [sys.executable, "-c", OPEN_AFTER_FREEING, str(path)], env=env, cwd=REPO, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    bare = {line for line in lines if line.startswith("bare")}
    ours = {line for line in lines if line.startswith("ours")}
    assert len(bare) == 2, "bare LibRaw's buffer keeps the freed bytes: the file does exercise the problem"
    assert len(ours) == 1, "the mosaic and the developed image do not depend on what was freed before"
