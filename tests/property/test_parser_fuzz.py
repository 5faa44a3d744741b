"""Every parser we wrote raises only our own errors, whatever the bytes (issue 20): hypothesis mutates real seed
files (truncation, bit flips, zeroed blocks, spliced chunks, absurd 32-bit values, inserted and deleted bytes) and
runs each parser's entry point on them (``tests/fuzz/parsers.py``). The coverage-guided counterpart is
``tests/fuzz/atheris_parsers.py``."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piv3etl.decode.sniff import sniff
from piv3etl.decode.svo2 import probe_svo2
from piv3etl.decode.zed_calib import read_calibration
from piv3etl.errors import CalibrationError, CorruptInputError, InputError, ParserError
from tests.conftest import CORPUS
from tests.fuzz.parsers import TARGETS, seeds

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

# ffmpeg runs once per example: fewer examples for it.
EXAMPLES = {"ffmpeg_probe": 80}


@st.composite
def mutated(draw, seed_files: list[bytes]) -> bytes:
    data = bytearray(draw(st.sampled_from(seed_files)))
    for _ in range(draw(st.integers(1, 4))):
        if not data:
            break
        kind = draw(st.sampled_from(["truncate", "flip", "zero", "splice", "u32", "insert", "delete"]))
        at = draw(st.integers(0, len(data) - 1))
        if kind == "truncate":
            del data[at:]
        elif kind == "flip":
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif kind == "zero":
            data[at : at + draw(st.integers(1, 4096))] = bytes(min(len(data) - at, 4096))[: len(data[at : at + 4096])]
        elif kind == "splice":
            src = draw(st.integers(0, len(data) - 1))
            data[at:at] = data[src : src + draw(st.integers(1, 512))]
        elif kind == "u32":
            value = draw(st.sampled_from([0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFF, len(data) * 2]))
            data[at : at + 4] = struct.pack(draw(st.sampled_from(["<I", ">I"])), value)
        elif kind == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        else:
            del data[at : at + draw(st.integers(1, 64))]
    return bytes(data)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_a_parser_raises_only_our_errors_on_mutated_real_files(name, small_capture):
    found = seeds(name, [small_capture, CORPUS])
    if not found:
        pytest.skip(f"no seed file for {name} in the sample capture or the corpus")
    target = TARGETS[name]
    for data in found:
        target(data)  # the seeds themselves

    @settings(
        max_examples=EXAMPLES.get(name, 400),
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(mutated(found))
    def check(data: bytes) -> None:
        target(data)  # returns, or raises an InputError; anything else fails the test with the bytes

    check()


def test_a_cfa_pattern_beyond_the_colour_description_is_a_corrupt_input():
    """Regression (issue 20): a mutated DNG whose CFA pattern names colour 5 of 'RGBG' crashed its whole group
    with IndexError inside our metadata code."""
    import numpy as np
    import rawpy

    from piv3etl.decode.raw import _cfa_string

    class Damaged:
        color_desc = b"RGBG"
        raw_pattern = np.array([[0, 1], [5, 2]])
        raw_type = rawpy.RawType.Flat

    with pytest.raises(CorruptInputError, match="beyond the colour description"):
        _cfa_string(Damaged())


# Inputs atheris found (tests/fuzz/atheris_parsers.py, 2026-12-17), each a crash before its fix.
def test_a_jpeg_ending_inside_its_frame_header_is_named(tmp_path):
    path = tmp_path / "x.jpg"
    path.write_bytes(b"\xff\xd8\xff\xc2\x01\xab")  # SOF2 marker, segment length, then the end
    error = sniff(path).error
    assert type(error) is CorruptInputError and "frame header" in str(error)


def test_a_percent_sign_in_a_conf_value_is_a_value_not_an_interpolation(tmp_path):
    path = tmp_path / "SN1.conf"
    path.write_text(
        "[LEFT_CAM_2K]\nfx=1400\nfy=1400\ncx=1100\ncy=620\n[RIGHT_CAM_2K]\nfx=1400\nfy=1400\ncx=1100\n"
        "cy=620\n[STEREO]\nBaseline=120%\n"
    )  # was InterpolationSyntaxError
    with pytest.raises(CalibrationError, match=r"Baseline|baseline"):
        read_calibration(path)


def test_a_damaged_mcap_chunk_is_a_corrupt_recording(tmp_path, small_capture):
    data = bytearray(next(small_capture.rglob("*.svo2")).read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4096] = bytes(4096)  # inside a compressed chunk: was ZstdError from the decompressor
    path = tmp_path / "x.svo2"
    path.write_bytes(bytes(data))
    try:
        probe_svo2(path)
    except InputError as exc:
        assert not isinstance(exc, ParserError), exc
