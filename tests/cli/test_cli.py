"""CLI behaviour that needs no Prefect run: config errors are usage errors, sql/verify exit codes."""

import json

import pytest
from typer.testing import CliRunner

from piv3etl.cli import app
from piv3etl.ingest.run import ingest_in_process

# Wide enough that no message is wrapped inside its box (temporary paths are long, longer still under xdist).
runner = CliRunner(env={"COLUMNS": "400"})


def test_bad_config_file_is_a_usage_error(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"raw": {"demosaic": "MAGIC"}}))
    result = runner.invoke(app, ["ingest", str(tmp_path), "--store", str(tmp_path / "s"), "--config", str(cfg)])
    assert result.exit_code == 2 and "MAGIC" in result.output
    cfg.write_text("{not json")
    result = runner.invoke(app, ["ingest", str(tmp_path), "--store", str(tmp_path / "s"), "--config", str(cfg)])
    assert result.exit_code == 2


@pytest.mark.slow
def test_sql_and_verify(sample_capture, tmp_path):
    capture, truth = sample_capture
    store = tmp_path / "store"
    ingest_in_process(capture, store)
    res = runner.invoke(app, ["sql", str(store), "SELECT count(*) AS n FROM failures", "--format", "json"])
    assert res.exit_code == 0 and json.loads(res.output) == [{"n": truth["counts"]["failures"]}]
    res = runner.invoke(app, ["sql", str(store), "SELECT * FROM nowhere"])
    assert res.exit_code == 1 and "query failed" in res.output
    res = runner.invoke(app, ["verify", str(store)])
    assert res.exit_code == 0 and "store OK" in res.output
    res = runner.invoke(app, ["verify", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "no such folder" in res.output  # a typo is a usage error, not "1 problem ()"


def test_offset_option_is_checked_and_recorded(tmp_path):
    res = runner.invoke(app, ["ingest", str(tmp_path), "--store", str(tmp_path / "s"), "--offset", "set01-p20"])
    assert res.exit_code == 2 and "SET:CAMERA=SECONDS" in res.output
    res = runner.invoke(app, ["ingest", str(tmp_path), "--store", str(tmp_path / "s"), "--offset", "set01:gopro=1"])
    assert res.exit_code == 2 and "gopro" in res.output


@pytest.mark.slow
def test_export_command(sample_capture, tmp_path):
    from piv3etl.config import IngestConfig

    capture, truth = sample_capture
    store = tmp_path / "store"
    ingest_in_process(capture, store, IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}))
    res = runner.invoke(app, ["export", str(store), str(tmp_path / "out"), "--layout", "piv3cams"])
    assert res.exit_code == 0, res.output
    assert "VIDEO_DATA/Frames/set01/canon_frames" in res.output and "IMAGE_DATA/Compressed/Canon" in res.output
    assert len(list((tmp_path / "out/VIDEO_DATA/Frames/set01/p20_frames").glob("*.png"))) > 200
    res = runner.invoke(app, ["export", str(store), str(tmp_path / "out"), "--layout", "kitti"])
    assert res.exit_code == 2 and "'kitti': use piv3cams" in res.output


def test_calib_command(tmp_path):
    from tests.decode.test_zed_calib import CONF

    (tmp_path / "SN1.conf").write_text(CONF)
    res = runner.invoke(app, ["calib", str(tmp_path / "SN1.conf")])
    assert res.exit_code == 0
    doc = json.loads(res.output)
    assert doc["HD"]["left"]["fx"] == 700.1 and doc["HD"]["baseline_mm"] == 119.9
    assert abs(doc["HD"]["rectified"]["baseline_mm"] - 119.9) < 1e-6
    res = runner.invoke(app, ["calib", str(tmp_path / "SN1.conf"), "--width", "1920"])
    assert res.exit_code == 1 and "calibration for FHD" in " ".join(res.output.split())


def test_nvs_usage_errors_are_one_line_and_exit_2(tmp_path):
    neither = runner.invoke(app, ["nvs", "train", "--out", str(tmp_path / "run")])
    assert neither.exit_code == 2 and "give either a STORE or --rgbd" in neither.output
    cfg = tmp_path / "nvs.json"
    cfg.write_text(json.dumps({"no_such_field": 1}))
    (tmp_path / "store" / "data.zarr").mkdir(parents=True)  # looks like a store: the configuration is checked next
    (tmp_path / "store" / "data.zarr" / "zarr.json").write_text("{}")
    bad = runner.invoke(
        app, ["nvs", "train", str(tmp_path / "store"), "--out", str(tmp_path / "run"), "--config", str(cfg)]
    )
    assert bad.exit_code == 2 and "bad configuration" in bad.output and "Traceback" not in bad.output


@pytest.mark.parametrize("serial", [True, False])
def test_a_serial_ingest_gives_this_process_the_workers_allocator_before_it_starts_a_thread(
    tmp_path, monkeypatch, serial
):
    """``--serial`` makes this process the worker, so it gets their allocator settings, before it starts any thread
    of its own (a thread that allocated keeps an arena of its own); a run on a cluster leaves this process as it is.
    (Recorded, not applied: mallopt would change this test process for good.)"""
    import threading

    from piv3etl import allocator

    calls: list[set[threading.Thread]] = []
    monkeypatch.setattr(allocator, "keep_freed_memory", lambda: calls.append(set(threading.enumerate())) or [])
    (tmp_path / "capture").mkdir()
    before = set(threading.enumerate())
    args = ["ingest", str(tmp_path / "store"), str(tmp_path / "capture")] + (["--serial"] if serial else [])
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert len(calls) == (1 if serial else 0)
    assert all(alive <= before for alive in calls), "a thread of the run was already running"
