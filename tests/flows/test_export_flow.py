"""The nerfstudio and LeRobot exports with one set per task on a Dask cluster (the CLI's --workers, Prefect and
Dask for real) write what the in-process export writes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from piv3etl.export.lerobot import export_lerobot
from piv3etl.export.nerfstudio import NerfstudioOptions, export_nerfstudio
from tests.helpers_video import decoded_frames, psnr

pytestmark = [pytest.mark.flow, pytest.mark.slow]
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")


def _cli(*args: str) -> None:
    done = subprocess.run([PIV3ETL, *args], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr


def test_nerfstudio_and_lerobot_on_dask_write_what_the_in_process_export_writes(small_store, tmp_path):
    export_nerfstudio(small_store, tmp_path / "ns-here", options=NerfstudioOptions(every=6))
    _cli(
        "export",
        str(small_store),
        str(tmp_path / "ns-dask"),
        "--layout",
        "nerfstudio",
        "--every",
        "6",
        "--workers",
        "2",
    )
    here = {p.relative_to(tmp_path / "ns-here"): p for p in (tmp_path / "ns-here").rglob("*") if p.is_file()}
    dask = {p.relative_to(tmp_path / "ns-dask"): p for p in (tmp_path / "ns-dask").rglob("*") if p.is_file()}
    assert set(here) == set(dask) and len(here) > 10
    for rel, path in here.items():
        if rel.name != "piv3etl.json":
            assert path.read_bytes() == dask[rel].read_bytes(), rel
    lineage = [json.loads((tmp_path / d / "piv3etl.json").read_text()) for d in ("ns-here", "ns-dask")]
    assert lineage[0]["sets"] == lineage[1]["sets"] and lineage[0]["table_versions"] == lineage[1]["table_versions"]

    export_lerobot(small_store, tmp_path / "lr-here")
    _cli("export", str(small_store), str(tmp_path / "lr-dask"), "--layout", "lerobot", "--workers", "2")
    here, dask = tmp_path / "lr-here", tmp_path / "lr-dask"
    assert json.loads((here / "meta/info.json").read_text()) == json.loads((dask / "meta/info.json").read_text())
    assert (here / "meta/stats.json").read_text() == (dask / "meta/stats.json").read_text()
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        assert pq.read_table(here / rel).equals(pq.read_table(dask / rel)), rel
    for video in sorted((here / "videos").rglob("*.mp4")):  # libx264 is not bit-reproducible: compared decoded
        a, b = decoded_frames(video), decoded_frames(dask / video.relative_to(here))
        assert len(a) == len(b) and min(psnr(x, y) for x, y in zip(a, b)) >= 40, video
