from datetime import datetime

import numpy as np
import pytest
import tifffile

from piv3etl.decode.sniff import sniff, sniff_bytes_format
from piv3etl.errors import CorruptInputError, EmptyInputError, ExtensionMismatchError, UnsupportedFormatError
from tests.helpers import jpeg_bytes, textured, tiny_dng


def test_dng_identified_with_make_model_and_time(tmp_path):
    p = tmp_path / "Canon_000001.dng"
    tiny_dng(p, when="2019:07:12 15:32:10", subsec="25")
    s = sniff(p)
    assert (s.format, s.make, s.model) == ("dng", "Canon", "Canon EOS 5D Mark IV")
    assert (s.exif_datetime, s.exif_subsec, s.error) == ("2019:07:12 15:32:10", "25", None)
    assert (s.width, s.height) == (96, 64)


def test_jpeg_exif_time_and_size(tmp_path):
    p = tmp_path / "P20_000001.jpg"
    p.write_bytes(jpeg_bytes(textured(48, 80), make="HUAWEI", when=datetime(2020, 1, 2, 3, 4, 5)))
    s = sniff(p)
    assert (s.format, s.make, s.exif_datetime, s.width, s.height, s.error) == (
        "jpeg",
        "HUAWEI",
        "2020:01:02 03:04:05",
        80,
        48,
        None,
    )


def test_empty_file(tmp_path):
    p = tmp_path / "Canon_000002.CR2"
    p.write_bytes(b"")
    s = sniff(p)
    assert s.format == "empty" and isinstance(s.error, EmptyInputError) and "empty" in str(s.error)


def test_jpeg_renamed_cr2_is_a_mismatch_naming_both(tmp_path):
    p = tmp_path / "Canon_000003.CR2"
    p.write_bytes(jpeg_bytes(textured(16, 16)))
    s = sniff(p)
    assert isinstance(s.error, ExtensionMismatchError)
    assert ".cr2" in str(s.error) and "JPEG" in str(s.error) and str(p) in str(s.error)


def test_plain_tiff_is_not_a_raw(tmp_path):
    named_raw = tmp_path / "x.dng"
    tifffile.imwrite(named_raw, textured(16, 16), photometric="rgb")
    assert isinstance(sniff(named_raw).error, ExtensionMismatchError)
    assert "plain TIFF" in str(sniff(named_raw).error)
    plain = tmp_path / "x.tif"
    tifffile.imwrite(plain, textured(16, 16), photometric="rgb")
    assert isinstance(sniff(plain).error, UnsupportedFormatError)


def test_truncated_dng_and_jpeg(tmp_path):
    full = tmp_path / "full.dng"
    tiny_dng(full)
    cut = tmp_path / "cut.dng"
    cut.write_bytes(full.read_bytes()[:2000])
    err = sniff(cut).error
    assert isinstance(err, CorruptInputError) and "truncated" in str(err)
    jpg = tmp_path / "cut.jpg"
    jpg.write_bytes(jpeg_bytes(textured(64, 64))[:900])
    err = sniff(jpg).error
    assert isinstance(err, CorruptInputError)


def test_absurd_dimensions_are_rejected_before_decoding(tmp_path):
    from piv3etl.sample.capture import _patch_dimensions

    p = tmp_path / "absurd.dng"
    tiny_dng(p)
    _patch_dimensions(p, 60000, 60000)
    err = sniff(p).error
    assert isinstance(err, CorruptInputError) and "60000×60000" in str(err)


@pytest.mark.parametrize(
    "head,fmt",
    [
        (b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00", "mp4"),
        (b"\x00\x00\x00\x14ftypqt  \x00\x00\x00\x00", "mov"),
        (b"\x89MCAP0\r\n" + b"\x00" * 8, "svo2"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 8, "png"),
        (b"\xff\xd8\xff\xe0" + b"\x00" * 8, "jpeg"),
        (b"II*\x00\x08\x00\x00\x00", "tiff"),
        (b"hello world, not a capture", "unknown"),
    ],
)
def test_magic_bytes(head, fmt):
    assert sniff_bytes_format(head) == fmt


def test_unknown_binary_has_no_error_but_known_extension_with_garbage_does(tmp_path):
    p = tmp_path / "notes.bin"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8).tobytes())
    assert sniff(p).format == "unknown" and sniff(p).error is None
    q = tmp_path / "clip.MOV"
    q.write_bytes(b"garbage" * 10)
    assert isinstance(sniff(q).error, CorruptInputError)


def test_zed_conf_by_content(tmp_path):
    p = tmp_path / "SN1234.conf"
    p.write_text("[LEFT_CAM_HD]\nfx=700\n[STEREO]\nBaseline=120\n")
    assert sniff(p).format == "zed_conf"


def test_absurd_jpeg_dimensions_are_rejected_and_never_reach_opencv(tmp_path):
    import struct

    from piv3etl.decode.image import decode_image

    data = bytearray(jpeg_bytes(textured(64, 64)))
    sof = data.find(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, 60000, 60000)
    p = tmp_path / "huge.jpg"
    p.write_bytes(bytes(data))
    err = sniff(p).error
    assert isinstance(err, CorruptInputError) and "60000×60000" in str(err)
    with pytest.raises(CorruptInputError, match="rejected"):
        decode_image(p)  # had discovery been bypassed: still an input error, not an OpenCV exception
