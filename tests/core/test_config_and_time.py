import hashlib
from datetime import datetime

import pytest

from piv3etl.config import IngestConfig
from piv3etl.decode.timestamps import lookup_time, parse_exif_datetime, parse_time_txt
from piv3etl.errors import ConfigError, CorruptInputError
from piv3etl.ingest.discovery import InputFile
from piv3etl.ingest.units import unit_key


def test_config_from_partial_dict_and_errors():
    cfg = IngestConfig.from_dict({"raw": {"demosaic": "DCB"}, "quality": {"blur_threshold": 10}})
    assert cfg.raw.demosaic == "DCB" and cfg.quality.blur_threshold == 10 and cfg.store.chunk_px == 512
    with pytest.raises(ConfigError, match="unknown key"):
        IngestConfig.from_dict({"raw": {"demosiac": "AHD"}})
    with pytest.raises(ConfigError, match="choose one of"):
        IngestConfig.from_dict({"raw": {"demosaic": "MAGIC"}})
    with pytest.raises(ConfigError, match="unknown config key"):
        IngestConfig.from_dict({"colour": {}})
    assert IngestConfig.from_dict(IngestConfig().to_dict()) == IngestConfig()


def _input(path: str, fmt: str, role: str, scene: str, pair_index: str) -> InputFile:
    return InputFile(
        path=path,
        sha256=hashlib.sha256(path.encode()).hexdigest(),
        size_bytes=1,
        mtime_ns=0,
        format=fmt,
        camera="canon",
        camera_source="metadata",
        scene=scene,
        pair_index=pair_index,
        role=role,
        status="ok",
    )


def test_cache_key_changes_with_output_params_only():
    f = _input("a.dng", "dng", "raw", "000001", "000001")
    base = unit_key(f, None, IngestConfig())
    assert unit_key(f, None, IngestConfig()) == base
    assert unit_key(f, None, IngestConfig.from_dict({"raw": {"linear16": True}})) != base
    assert unit_key(f, None, IngestConfig(retry_failed=True)) == base
    assert unit_key(f, None, IngestConfig.from_dict({"store": {"fsync": False}})) == base
    assert unit_key(f, None, IngestConfig.from_dict({"store": {"direct_writes": False}})) == base
    assert unit_key(f, None, IngestConfig.from_dict({"store": {"chunk_px": 256}})) != base, "the layout is keyed"
    lossy = {"rgb_codec": "jpegxl", "jpegxl_distance": 1.0}
    assert unit_key(f, None, IngestConfig.from_dict({"store": lossy})) != base, "lossy values are other values"


def test_a_lossless_codec_change_keeps_every_cache_key():
    """Stores written with Zstandard (the default before lossless JPEG-XL) keep their keys and array paths, so an
    upgrade re-ingests nothing: ``test_a_migrated_store_is_recognised_by_the_next_ingest`` runs this on a store
    the old release wrote."""
    f = _input("v.MOV", "mov", "video", "set01", "")
    base = unit_key(f, None, IngestConfig())
    # frame_tile_px: frames were tiled at ~512 px before 2026-12-25 (docs/training.md); tiling changes no value
    for store in (
        {"rgb_codec": "blosc"},
        {"clevel": 5, "codec": "lz4"},
        {"jpegxl_effort": 7},
        {"shuffle": "shuffle"},
        {"frame_tile_px": 512},
    ):
        assert unit_key(f, None, IngestConfig.from_dict({"store": store})) == base, store


def test_exif_datetimes():
    assert parse_exif_datetime("2019:07:12 15:32:10", "25") == datetime(2019, 7, 12, 15, 32, 10, 250000)
    assert parse_exif_datetime("2021.01.11 11.18.19") == datetime(2021, 1, 11, 11, 18, 19)
    assert parse_exif_datetime("0000:00:00 00:00:00") is None
    assert parse_exif_datetime("garbage") is None


def test_time_txt_formats():
    text = "# index time\n000001  2019-07-12 15:32:10.250\nCanon_000002,2019:07:12 15:33:01\n7\t2019-07-12T16:00:00\n"
    entries = parse_time_txt(text)
    assert lookup_time(entries, "p20", "000001") == datetime(2019, 7, 12, 15, 32, 10, 250000)
    assert lookup_time(entries, "canon", "000002") == datetime(2019, 7, 12, 15, 33, 1)
    assert lookup_time(entries, "p20", "000002") is None
    assert lookup_time(entries, "zed", "000007") == datetime(2019, 7, 12, 16, 0, 0)
    with pytest.raises(CorruptInputError, match="time.txt"):
        parse_time_txt("nothing useful here\n")
