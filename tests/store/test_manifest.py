from datetime import UTC, datetime

import pytest

from piv3etl.errors import SchemaError
from piv3etl.store.manifest import PENDING, Manifests


def failure(path="a.CR2", run="r1"):
    return {
        "path": path,
        "sha256": "0" * 64,
        "stage": "inspect",
        "error_type": "EmptyInputError",
        "message": f"{path}: file is empty",
        "cache_key": None,
        "run_id": run,
        "failed_at": datetime(2026, 1, 1, tzinfo=UTC),
    }


def test_pending_rows_are_invisible_until_committed(tmp_path):
    m = Manifests(tmp_path)
    m.stage_unit("r1", "g1", {"failures": [failure("a")]})
    m.stage_unit("r1", "g2", {"failures": [failure("b")]})
    assert m.read("failures").num_rows == 0
    counts = m.commit_pending("r1")
    assert counts == {"failures": 2}
    assert sorted(m.read("failures").column("path").to_pylist()) == ["a", "b"]
    assert not (tmp_path / PENDING / "r1").exists()
    assert m.tables.version("failures") == 1, "created (version 0), then one commit for the whole run"


def test_commit_is_idempotent_after_a_crash_during_cleanup(tmp_path):
    m = Manifests(tmp_path)
    m.stage_unit("r1", "g1", {"failures": [failure("a")]})
    m.commit_pending("r1")
    # Simulate a crash after the table was committed but before the pending rows were deleted.
    m.stage_unit("r1", "g1", {"failures": [failure("a")]})
    assert m.commit_pending("r1") == {}, "the run's transaction is in the table already"
    assert m.read("failures").num_rows == 1
    assert m.tables.version("failures") == 1


def test_recover_commits_other_runs_only(tmp_path):
    m = Manifests(tmp_path)
    m.stage_unit("dead", "g1", {"failures": [failure("a", "dead")]})
    m.stage_unit("live", "g1", {"failures": [failure("b", "live")]})
    assert m.recover("live") == ["dead"]
    assert m.read("failures").column("path").to_pylist() == ["a"]
    assert m.pending_runs() == ["live"]


def test_restaged_unit_replaces_its_earlier_attempt(tmp_path):
    m = Manifests(tmp_path)
    m.stage_unit("r1", "g1", {"failures": [failure("first")]})
    m.stage_unit("r1", "g1", {"failures": [failure("second")]})
    m.commit_pending("r1")
    assert m.read("failures").column("path").to_pylist() == ["second"]


@pytest.mark.parametrize(
    "bad,match",
    [
        ({"stage": "nowhere"}, "not in"),
        ({"message": None}, "required column 'message'"),
        ({"surprise": 1}, "not in the schema"),
    ],
)
def test_rows_are_checked_against_the_json_schema(tmp_path, bad, match):
    row = {**failure(), **bad}
    with pytest.raises(SchemaError, match=match):
        Manifests(tmp_path).stage_unit("r1", "g1", {"failures": [row]})


def test_empty_table_has_schema(tmp_path):
    t = Manifests(tmp_path).read("images")
    assert t.num_rows == 0 and "cache_key" in t.schema.names


def frame(index, run, aligned=None, key="k1"):
    return {
        "scene": "set01",
        "camera": "canon",
        "source_path": "Canon_01.MOV",
        "frame_index": index,
        "pts_s": index / 30,
        "array": "videos/set01/canon/x/frames",
        "array_index": index,
        "aligned_index": aligned,
        "flags": [],
        "dropped_before": 0,
        "checksum": "0",
        "motion_x": None,
        "motion_y": None,
        "cache_key": key,
        "run_id": run,
    }


def test_a_superseding_unit_replaces_rows_of_another_at_commit(tmp_path):
    m = Manifests(tmp_path)
    m.stage_unit("r1", "videos-canon", {"frames": [frame(0, "r1"), frame(1, "r1")], "failures": [failure("keep")]})
    assert m.read_pending("r1", "frames").column("_unit").to_pylist() == ["videos-canon"] * 2
    m.stage_unit(
        "r1", "align-set01", {"frames": [frame(0, "r1", 0), frame(1, "r1", 1)]}, supersedes={"videos-canon": ["frames"]}
    )
    pending = m.read_pending("r1", "frames")
    assert pending.column("aligned_index").to_pylist() == [0, 1], "pending readers see the replacement too"
    m.commit_pending("r1")
    assert m.read("frames").column("aligned_index").to_pylist() == [0, 1]
    assert m.read("failures").column("path").to_pylist() == ["keep"], "only the named table is replaced"


def test_pending_rows_among_named_units_read_only_those(tmp_path):
    m = Manifests(tmp_path)
    m.stage_unit("r1", "ingest-canon-set01", {"frames": [frame(0, "r1")]})
    m.stage_unit("r1", "ingest-canon-set02", {"frames": [frame(5, "r1")]})
    among = ["ingest-canon-set01", "align-set01", "ingest-p20-set01"]  # the last two staged nothing yet
    got = m.read_pending("r1", "frames", among)
    assert got.column("frame_index").to_pylist() == [0] and got.column("_unit").to_pylist() == [among[0]]
    m.stage_unit("r1", "align-set01", {"frames": [frame(0, "r1", 0)]}, supersedes={among[0]: ["frames"]})
    got = Manifests(tmp_path).read_pending("r1", "frames", among)  # a fresh reader: from the staged files
    assert got.column("_unit").to_pylist() == ["align-set01"] and got.column("aligned_index").to_pylist() == [0]
    assert sorted(m.read_pending("r1", "frames").column("frame_index").to_pylist()) == [0, 5]
    assert m.read_pending("r1", "frames", []).num_rows == 0


def test_rows_rewritten_by_a_later_run_replace_older_ones_on_read(tmp_path):
    from piv3etl.store.query import connect
    from piv3etl.store.zarr_store import ArrayStore

    ArrayStore.open(tmp_path)
    m = Manifests(tmp_path / "manifests")
    m.stage_unit("20260101T000000Z-a", "u", {"frames": [frame(0, "a"), frame(1, "a"), frame(0, "a", key="k2")]})
    m.commit_pending("20260101T000000Z-a")
    m.stage_unit("20260102T000000Z-b", "u", {"frames": [frame(1, "b", 7)]})
    m.commit_pending("20260102T000000Z-b")
    rows = sorted((r["cache_key"], r["frame_index"], r["aligned_index"]) for r in m.read("frames").to_pylist())
    assert rows == [("k1", 0, None), ("k1", 1, 7), ("k2", 0, None)]
    assert m.read("frames", columns=["aligned_index"]).column_names == ["aligned_index"]
    con = connect(tmp_path)
    assert sorted(con.execute("SELECT cache_key, frame_index, aligned_index FROM frames").fetchall()) == rows


def _count_supersedes_reads(monkeypatch) -> list[str]:
    from piv3etl.store.location import Location
    from piv3etl.store.manifest import SUPERSEDES

    reads: list[str] = []
    read_bytes = Location.read_bytes

    def counted(self):
        if self.name == SUPERSEDES:
            reads.append(self.key)
        return read_bytes(self)

    monkeypatch.setattr(Location, "read_bytes", counted)
    return reads


def test_a_commit_reads_back_no_supersedes_file_it_wrote_and_only_listed_ones_it_did_not(tmp_path, monkeypatch):
    """Issue 41: the commit read every staged unit's _supersedes.json (one GET per unit on S3), also those this
    process had just written. Now: none of those; from another process (Dask workers staged), only the units the
    run folder's listing shows with one."""
    reads = _count_supersedes_reads(monkeypatch)
    m = Manifests(tmp_path)
    for n in range(5):
        m.stage_unit("r1", f"videos-{n}", {"frames": [frame(n, "r1")]})
    m.stage_unit("r1", "align-set01", {"frames": [frame(0, "r1", 0)]}, supersedes={"videos-0": ["frames"]})
    m.commit_pending("r1")
    assert reads == [] and sorted(m.read("frames").column("frame_index").to_pylist()) == [0, 1, 2, 3, 4]
    staged_elsewhere = Manifests(tmp_path)
    for n in range(5):
        staged_elsewhere.stage_unit("r2", f"videos-{n}", {"frames": [frame(n, "r2", key="k2")]})
    staged_elsewhere.stage_unit(
        "r2", "align-set01", {"frames": [frame(0, "r2", 0, key="k2")]}, supersedes={"videos-0": ["frames"]}
    )
    Manifests(tmp_path).commit_pending("r2")  # another process: it holds nothing of r2
    assert len(reads) == 1 and reads[0].endswith("align-set01/_supersedes.json")
    k2 = [r for r in Manifests(tmp_path).read("frames").to_pylist() if r["cache_key"] == "k2"]
    assert sorted((r["frame_index"], r["aligned_index"]) for r in k2) == [
        (0, 0),
        (1, None),
        (2, None),
        (3, None),
        (4, None),
    ]
