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


def test_cache_key_changes_with_output_params_only():
    f = InputFile(
        path="a.dng",
        sha256="1" * 64,
        size_bytes=1,
        mtime_ns=0,
        format="dng",
        camera="canon",
        camera_source="metadata",
        scene="000001",
        pair_index="000001",
        role="raw",
        status="ok",
    )
    base = unit_key(f, None, IngestConfig())
    assert unit_key(f, None, IngestConfig()) == base
    assert unit_key(f, None, IngestConfig.from_dict({"raw": {"linear16": True}})) != base
    assert unit_key(f, None, IngestConfig(retry_failed=True)) == base
    assert unit_key(f, None, IngestConfig.from_dict({"store": {"fsync": False}})) == base
    assert unit_key(f, None, IngestConfig.from_dict({"store": {"clevel": 3}})) != base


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
