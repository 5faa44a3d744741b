"""A scene×camera group's photos overlap: a raw's last array write runs while the next raw is developed
(``piv3etl.ingest.run.ingest_group`` with ``PendingUnit``), and the group returns and stores exactly what one
photo after another gives; an input's failure, or a disk error, in the next photo is handled as before."""

from pathlib import Path

import pytest

from piv3etl.config import IngestConfig
from piv3etl.decode.raw import RawReader
from piv3etl.errors import CorruptInputError
from piv3etl.ingest.images import ingest_unit
from piv3etl.ingest.plan import plan_run
from piv3etl.ingest.run import ingest_group
from piv3etl.store.zarr_store import ArrayStore, StagedGroup
from tests.helpers import tiny_dng

CFG = IngestConfig()


def _one_group(tmp_path: Path, photos: int = 3):
    """A capture of one scene folder with ``photos`` Canon raws (one group) and that group, planned."""
    capture = tmp_path / "capture"
    folder = capture / "IMAGE_DATA" / "set01" / "Canon"
    folder.mkdir(parents=True)
    for i in range(1, photos + 1):
        tiny_dng(folder / f"Canon_{i:06d}.dng")
    plan = plan_run(capture, tmp_path / "unused-store", CFG, run_id="r1")
    (group,) = plan.groups
    assert len(group.units) == photos
    return capture, group


def _store(path: Path) -> Path:
    ArrayStore.open(path)
    return path


def _photo(name: str) -> int:
    return int(Path(name).stem.split("_")[1].split("-")[0])


def _recorded(events: list, label: str, method, name_of):
    def wrapper(self, *args, **kwargs):
        events.append((label, _photo(name_of(self))))
        return method(self, *args, **kwargs)

    return wrapper


def test_a_photo_is_committed_after_the_next_photo_is_developed(tmp_path, monkeypatch):
    capture, group = _one_group(tmp_path)
    events: list[tuple[str, int]] = []
    monkeypatch.setattr(RawReader, "develop", _recorded(events, "develop", RawReader.develop, lambda r: r.path))
    monkeypatch.setattr(StagedGroup, "commit", _recorded(events, "commit", StagedGroup.commit, lambda g: g.final_path))
    result = ingest_group(group, capture, _store(tmp_path / "store"), CFG, "r1")
    assert events == [("develop", 1), ("develop", 2), ("commit", 1), ("develop", 3), ("commit", 2), ("commit", 3)]
    assert [_photo(r["source_path"]) for r in result.rows["images"]] == [1, 2, 3]
    assert result.rows["failures"] == []


def test_the_group_stores_and_returns_what_one_photo_after_another_does(tmp_path):
    capture, group = _one_group(tmp_path)
    overlapped = ingest_group(group, capture, _store(tmp_path / "overlapped"), CFG, "r1").rows
    one_by_one_store = ArrayStore.open(tmp_path / "one-by-one")
    one_by_one: dict[str, list] = {}
    for unit in group.units:
        for table, rows in ingest_unit(unit, group, capture, one_by_one_store, CFG, "r1").items():
            one_by_one.setdefault(table, []).extend(rows)
    for table in ("images", "arrays", "failures"):
        assert overlapped[table] == one_by_one[table], table

    def stored(root: Path) -> dict[str, bytes]:
        data = root / "data.zarr"
        return {str(p.relative_to(data)): p.read_bytes() for p in sorted(data.rglob("*")) if p.is_file()}

    assert stored(tmp_path / "overlapped") == stored(tmp_path / "one-by-one")


def test_a_bad_next_photo_is_a_failure_row_and_the_others_are_kept(tmp_path, monkeypatch):
    capture, group = _one_group(tmp_path)
    develop = RawReader.develop

    def broken_second(self):
        if _photo(self.path) == 2:
            raise CorruptInputError(f"{self.path}: damaged raw data")
        return develop(self)

    monkeypatch.setattr(RawReader, "develop", broken_second)
    result = ingest_group(group, capture, _store(tmp_path / "store"), CFG, "r1")
    assert [_photo(r["source_path"]) for r in result.rows["images"]] == [1, 3]
    assert [(_photo(r["path"]), r["error_type"]) for r in result.rows["failures"]] == [(2, "CorruptInputError")]
    committed = sorted((tmp_path / "store" / "data.zarr" / "images" / group.camera / "set01").glob("*/zarr.json"))
    assert [_photo(p.parent.name) for p in committed] == [1, 3]


def test_a_disk_error_in_the_next_photo_fails_the_task_and_drops_the_unfinished_photo(tmp_path, monkeypatch):
    """The task is retried whole: the photo whose last write was still running is removed, not left committed."""
    capture, group = _one_group(tmp_path, photos=2)
    enter = RawReader.__enter__

    def full_disk_on_the_second(self):
        if _photo(self.path) == 2:
            raise OSError(28, "No space left on device")
        return enter(self)

    monkeypatch.setattr(RawReader, "__enter__", full_disk_on_the_second)
    events: list[tuple[str, int]] = []
    monkeypatch.setattr(StagedGroup, "abort", _recorded(events, "abort", StagedGroup.abort, lambda g: g.final_path))
    with pytest.raises(OSError, match="No space left"):
        ingest_group(group, capture, _store(tmp_path / "store"), CFG, "r1")
    assert events == [("abort", 1)]
    first = tmp_path / "store" / "data.zarr" / "images" / group.camera / "set01"
    assert [p for p in first.glob("Canon_000001-*") if any(f.is_file() for f in p.rglob("*"))] == []
