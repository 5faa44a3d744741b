"""Hypothesis properties: naming rules, time parsing, schema round trips, shard alignment, sniffing robustness."""

from datetime import UTC, datetime
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piv3etl.config import StoreConfig
from piv3etl.decode.sniff import EXTENSION_FORMATS, sniff
from piv3etl.decode.timestamps import parse_exif_datetime
from piv3etl.ingest.discovery import camera_from_path, pair_index_of, scene_of
from piv3etl.store.chunking import chunk_layout
from piv3etl.store.schema import arrow_schema, to_table

words = st.text(alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ", min_size=1, max_size=8)
exts = st.sampled_from([".CR2", ".dng", ".JPG", ".jpg", ".png", ".MOV", ".mp4", ".svo2"])


@given(
    prefix=st.sampled_from(["Canon", "P20", "ZED_left", "ZED_right", "img"]), index=st.integers(0, 999_999), ext=exts
)
def test_pair_index_is_the_six_digit_run(prefix, index, ext):
    assert pair_index_of(f"{prefix}_{index:06d}{ext}") == f"{index:06d}"


@given(digits=st.integers(0, 9_999_999).map(str).filter(lambda d: len(d) != 6), ext=exts)
def test_other_digit_runs_are_not_pairing_indices(digits, ext):
    assert pair_index_of(f"x_{digits}{ext}") is None


@given(set_no=st.integers(1, 99), name=words, ext=exts)
def test_set_folder_is_the_scene(set_no, name, ext):
    path = f"VIDEO_DATA/RAW/set{set_no:02d}/{name}{ext}"
    assert scene_of(path, pair_index_of(path)) == f"set{set_no:02d}"


neutral_words = words.filter(lambda n: n.lower() not in {"canon", "p20", "zed", "huawei"})


@given(camera=st.sampled_from(["Canon", "P20", "ZED", "huawei"]), name=neutral_words, index=st.integers(0, 999_999))
def test_camera_from_folder_or_prefix(camera, name, index):
    expected = {"Canon": "canon", "P20": "p20", "ZED": "zed", "huawei": "p20"}[camera]
    assert camera_from_path(f"IMAGE_DATA/RAW/{camera}/{name}_{index:06d}.x") == expected
    assert camera_from_path(f"drop/{camera}_{index:06d}.jpg") == expected
    assert camera_from_path(f"drop/{name}_{index:06d}.jpg") is None


@given(st.datetimes(min_value=datetime(1990, 1, 1), max_value=datetime(2100, 1, 1)))
def test_exif_datetime_round_trip(when):
    when = when.replace(microsecond=(when.microsecond // 10000) * 10000)
    text = when.strftime("%Y:%m:%d %H:%M:%S")
    assert parse_exif_datetime(text, f"{when.microsecond // 10000:02d}") == when


failure_rows = st.fixed_dictionaries(
    {
        "path": st.text(min_size=1, max_size=40),
        "sha256": st.one_of(st.none(), st.text("0123456789abcdef", min_size=64, max_size=64)),
        "stage": st.sampled_from(["discover", "inspect", "decode_raw", "decode_image", "quality", "store"]),
        "error_type": st.sampled_from(["CorruptInputError", "EmptyInputError"]),
        "message": st.text(min_size=1),
        "cache_key": st.one_of(st.none(), st.text(min_size=1, max_size=64)),
        "run_id": st.text(min_size=1, max_size=30),
        "failed_at": st.datetimes(min_value=datetime(2000, 1, 1), max_value=datetime(2100, 1, 1)).map(
            lambda d: d.replace(tzinfo=UTC)
        ),
    }
)


@pytest.mark.slow
@settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(failure_rows, max_size=20))
def test_schema_round_trip_through_parquet(tmp_path, rows):
    table = to_table("failures", rows)
    path = tmp_path / "t.parquet"
    pq.write_table(table, path)
    back = pq.read_table(path, schema=arrow_schema("failures")).to_pylist()
    assert back == rows


@given(
    h=st.integers(1, 9000),
    w=st.integers(1, 9000),
    c=st.sampled_from([None, 3, 4]),
    px=st.sampled_from([64, 256, 512, 1024]),
)
def test_shards_are_whole_multiples_of_chunks_and_cover_the_image(h, w, c, px):
    shape = (h, w) if c is None else (h, w, c)
    chunks, shards = chunk_layout(shape, StoreConfig(chunk_px=px))
    assert all(1 <= ch <= s for ch, s in zip(chunks, shape))
    if shards is not None:
        assert all(sh % ch == 0 and sh >= s for sh, ch, s in zip(shards, chunks, shape))


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=st.binary(max_size=600),
    ext=st.sampled_from(sorted(EXTENSION_FORMATS) + [".bin", ".txt"]),
    prefix=st.sampled_from([b"", b"II*\x00", b"MM\x00*", b"\xff\xd8\xff", b"\x00\x00\x00\x18ftyp"]),
)
def test_sniff_never_raises_on_arbitrary_bytes(tmp_path, data, ext, prefix):
    path = Path(tmp_path) / f"f{ext}"
    path.write_bytes(prefix + data)
    result = sniff(path)
    assert isinstance(result.format, str)
    if result.error is not None:
        assert str(path) in str(result.error)


@given(
    n=st.integers(5, 120),
    fps=st.sampled_from([29.97, 29.76, 30.0, 60.0]),
    drops=st.sets(st.integers(1, 118), max_size=6),
    dups=st.sets(st.integers(1, 118), max_size=6),
)
def test_gaps_and_duplicates_are_flagged_exactly_where_they_are(n, fps, drops, dups):
    from piv3etl.derive.frame_timing import dropped_before, timing_flags

    drops = {d for d in drops if d < n - 1 and d - 1 not in drops and d + 1 not in drops}
    kept = [i for i in range(n) if i not in drops]
    pts = [i / fps for i in kept]
    checksums = [f"c{i}" for i in kept]
    dup_positions = sorted(j for j in {kept.index(d) for d in dups if d in kept} if j > 0)
    for j in dup_positions:
        checksums[j] = checksums[j - 1]
    flags = timing_flags(pts, checksums, fps=fps)
    gaps = sorted(j for j, f in enumerate(flags) if "gap_before" in f)
    assert gaps == sorted(kept.index(d + 1) for d in drops)
    assert sum(dropped_before(pts, fps=fps)) == len(drops)
    flagged_dups = [j for j, f in enumerate(flags) if "duplicate" in f]
    assert flagged_dups == [j for j in range(1, len(pts)) if checksums[j] == checksums[j - 1]]
