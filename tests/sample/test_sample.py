"""The sample generator: layout, ground truth, and real sensor sizes with --full-res."""

import json

import pytest

from piv3etl.decode.sniff import sniff
from piv3etl.sample import make_sample


@pytest.mark.slow
def test_sample_is_deterministic_and_writes_its_ground_truth(tmp_path):
    a = make_sample(tmp_path / "a", scenes=3, seed=5)
    b = make_sample(tmp_path / "b", scenes=3, seed=5)
    assert a == b
    on_disk = json.loads((tmp_path / "a" / "ground_truth.json").read_text())
    assert on_disk["counts"] == a["counts"] and on_disk["images"] == a["images"]
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    for rel in files_a:
        if rel.suffix.lower() in (".dng", ".jpg"):
            assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


@pytest.mark.slow
def test_full_res_sample_has_the_real_sensor_sizes(tmp_path):
    truth = make_sample(tmp_path, scenes=1, seed=0, full_res=True, video_sets=0)
    sizes = {(i["camera"], i["height"], i["width"]) for i in truth["images"]}
    assert sizes == {("canon", 4480, 6720), ("p20", 3840, 5120)}
    canon = sniff(tmp_path / "IMAGE_DATA" / "RAW" / "Canon" / "Canon_000001.dng")
    p20 = sniff(tmp_path / "IMAGE_DATA" / "RAW" / "P20" / "P20_000001.dng")
    assert (canon.width, canon.height, canon.make) == (6720, 4480, "Canon")
    assert (p20.width, p20.height, p20.make) == (5120, 3840, "HUAWEI")
