"""Publishing an export's mirror: only changed files go up, removed ones are deleted, gates are put back last,
and a publish that stopped part-way is completed by the next (a local target: the same code as for a bucket)."""

import json
import shutil

import pytest

from piv3etl.export import publish as publish_module
from piv3etl.export.publish import publish
from piv3etl.store.location import as_location


def _mirror(root, sets):
    for name, content in sets.items():
        (root / name / "images").mkdir(parents=True, exist_ok=True)
        (root / name / "images" / "left_000001.png").write_text(content)
        (root / name / "transforms.json").write_text(json.dumps({"frames": [{"file_path": "images/left_000001.png"}]}))
    (root / "piv3etl.json").write_text(json.dumps({"layout": "nerfstudio"}))


def test_only_what_changed_is_uploaded_and_what_went_is_deleted(tmp_path):
    mirror, target = tmp_path / "mirror", as_location(tmp_path / "bucket")
    mirror.mkdir()
    _mirror(mirror, {"set01": "a", "set02": "b"})
    first = publish(mirror, target, "nerfstudio")
    assert len(first.uploaded) == 4 and not first.deleted
    assert json.loads((target / "piv3etl.json").read_text())["layout"] == "nerfstudio"
    assert publish(mirror, target, "nerfstudio").uploaded == []

    (mirror / "set01" / "images" / "left_000001.png").write_text("changed")
    shutil.rmtree(mirror / "set02")
    again = publish(mirror, target, "nerfstudio")
    assert again.uploaded == ["set01/images/left_000001.png"]
    assert set(again.deleted) == {"set02/images/left_000001.png", "set02/transforms.json"}
    assert (tmp_path / "bucket" / "set01" / "images" / "left_000001.png").read_text() == "changed"
    assert not (tmp_path / "bucket" / "set02").exists() or not any((tmp_path / "bucket" / "set02").rglob("*.*"))


def test_a_publish_stopped_after_deleting_a_gate_is_completed_by_the_next(tmp_path, monkeypatch):
    mirror, target = tmp_path / "mirror", as_location(tmp_path / "bucket")
    mirror.mkdir()
    _mirror(mirror, {"set01": "a"})
    publish(mirror, target, "nerfstudio")
    (mirror / "set01" / "images" / "left_000001.png").write_text("new")
    real_upload = type(target).upload

    def dies(self, source):
        raise KeyboardInterrupt

    monkeypatch.setattr(type(target), "upload", dies)
    with pytest.raises(KeyboardInterrupt):
        publish(mirror, target, "nerfstudio")
    # The gate went first: no transforms.json names a file that is about to change.
    assert not (tmp_path / "bucket" / "set01" / "transforms.json").exists()
    monkeypatch.setattr(type(target), "upload", real_upload)
    done = publish(mirror, target, "nerfstudio")
    assert set(done.uploaded) == {"set01/images/left_000001.png", "set01/transforms.json"}
    assert (tmp_path / "bucket" / "set01" / "transforms.json").exists()
    assert publish_module.GATES["lerobot"]("meta/info.json")
