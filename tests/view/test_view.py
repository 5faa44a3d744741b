"""``piv3etl view``: recordings written from an ingested sample store, read back with Rerun's own tooling
(``rerun rrd verify`` and its chunk reader) and compared with the manifests and arrays they came from."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun", reason="the view extra (rerun-sdk) is not installed")

from piv3etl.config import IngestConfig, RegisterConfig  # noqa: E402
from piv3etl.ingest.run import ingest_in_process  # noqa: E402
from piv3etl.register.run import register_in_process  # noqa: E402
from piv3etl.sample import make_sample  # noqa: E402
from piv3etl.store.query import connect  # noqa: E402
from piv3etl.store.zarr_store import ArrayStore  # noqa: E402
from piv3etl.view import entities as ent  # noqa: E402
from piv3etl.view import view_command  # noqa: E402
from piv3etl.view.recording import ViewOptions  # noqa: E402
from piv3etl.view.run import write_recording  # noqa: E402

pytestmark = pytest.mark.slow
BIN = Path(sys.executable).parent
NO_LIMITS = {"align": {"min_clip_s": None, "max_clip_s": None}}
BIG = ViewOptions(max_side=100_000)  # nothing resized: values compare exactly


@pytest.fixture(scope="module")
def rerun_env() -> dict[str, str]:
    """The environment of every `rerun` command here: tests/conftest.py's private config, analytics off."""
    config = Path(os.environ["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json"
    assert '"analytics_enabled":false' in config.read_text().replace(" ", ""), "Rerun analytics must be off in tests"
    return dict(os.environ)


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> dict[str, Path]:
    """Two photo scenes and one video set; plus the same capture without the ZED's calibration."""
    root = tmp_path_factory.mktemp("view")
    full = root / "capture"
    truth = make_sample(full, scenes=2, seed=5, video_sets=1, zed_pairs=1)
    for failure in truth["failures"]:  # the deliberately broken files: not what this test is about
        (full / failure["path"]).unlink(missing_ok=True)
    bare = root / "capture-without-calibration"
    shutil.copytree(full, bare)
    for calib in [*(bare / "VIDEO_DATA").rglob("calib.txt"), *(bare / "VIDEO_DATA").rglob("SN*.conf")]:
        calib.unlink()
    return {"full": full, "bare": bare}


def _store_copy(store: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "store"
    shutil.copytree(store, copy)
    return copy


@pytest.fixture(scope="module")
def store(captures, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("view-store") / "store"
    ingest_in_process(captures["full"], out, IngestConfig.from_dict(NO_LIMITS))
    register_in_process(
        out, RegisterConfig.from_dict({"pairs": [["p20", "canon"]], "ecc": False, "video_every": 10**6})
    )
    return out


def _chunks(path: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    by_entity: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        by_entity.setdefault(chunk.entity_path, []).append(chunk)
    return by_entity


def _column(chunks: list, name: str) -> list:
    values = []
    for chunk in chunks:
        batch = chunk.to_record_batch()
        if name in batch.schema.names:
            values += batch.column(name).to_pylist()
    return values


def _verify(path: Path, env: dict[str, str]) -> None:
    done = subprocess.run([str(BIN / "rerun"), "rrd", "verify", str(path)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stdout + done.stderr


def _set_name(store: Path) -> str:
    return connect(store, only=["videos"]).execute("SELECT min(scene) FROM videos").fetchone()[0]


def test_a_video_set_plays_on_the_aligned_grid_with_depth_and_the_pose_path(store, rerun_env, tmp_path):
    scene = _set_name(store)
    out = tmp_path / "set.rrd"
    summary = write_recording(store, out, sets=[scene], options=BIG)
    assert summary.problems == [] and summary.sets == [scene] and summary.pairs == []
    _verify(out, rerun_env)
    chunks = _chunks(out)
    con = connect(store, only=["frames", "alignment", "poses", "depth"])
    grid = con.execute("SELECT max(grid_frames) FROM alignment WHERE scene = ?", [scene]).fetchone()[0]
    for camera, entity in (
        ("canon", ent.camera_image(scene, "canon")),
        ("p20", ent.camera_image(scene, "p20")),
        ("zed", ent.zed_eye(scene, "left")),
    ):
        expected = [
            r[0]
            for r in con.execute(
                "SELECT aligned_index FROM frames WHERE scene = ? AND camera = ? AND aligned_index IS NOT NULL "
                "ORDER BY aligned_index",
                [scene, camera],
            ).fetchall()
        ]
        assert 0 < len(expected) <= grid
        assert sorted(_column(chunks[entity], ent.ALIGNED)) == expected, camera
        pts = con.execute(
            "SELECT pts_s FROM frames WHERE scene = ? AND camera = ? AND aligned_index IS NOT NULL "
            "ORDER BY aligned_index",
            [scene, camera],
        ).fetchall()
        logged = sorted(t.total_seconds() for t in _column(chunks[entity], ent.pts_timeline(camera)))
        assert np.allclose(logged, sorted(p[0] for p in pts), atol=1e-6), camera
        assert all(
            ent.pts_timeline(other) not in c.timeline_names
            for c in chunks[entity]
            for other in ("canon", "p20", "zed")
            if other != camera
        )
    zed_frames = len(_column(chunks[ent.zed_eye(scene, "left")], ent.ALIGNED))
    for entity in (ent.zed_eye(scene, "right"), ent.zed_confidence(scene), ent.zed_depth(scene)):
        assert len(_column(chunks[entity], ent.ALIGNED)) == zed_frames, entity
    for camera in ("canon", "p20", "zed"):
        assert len(_column(chunks[ent.motion(scene, camera, "x")], ent.ALIGNED)) > 0.9 * zed_frames
    assert "method" in str(_column(chunks[ent.alignment_doc(scene)], "TextDocument:text"))

    # Depth: every logged frame equals the stored array's frame, value for value (uint16 mm).
    (depth_path,) = con.execute(
        "SELECT \"array\" FROM depth WHERE scene = ? AND kind = 'depth_left'", [scene]
    ).fetchone()
    stored = ArrayStore.open(store, create=False).open_array(depth_path)
    index_of = dict(
        con.execute(
            "SELECT aligned_index, array_index FROM frames WHERE scene = ? AND camera = 'zed' "
            "AND aligned_index IS NOT NULL",
            [scene],
        ).fetchall()
    )
    depth_chunks = chunks[ent.zed_depth(scene)]
    buffers, formats = _column(depth_chunks, "DepthImage:buffer"), _column(depth_chunks, "DepthImage:format")
    aligned = _column(depth_chunks, ent.ALIGNED)
    assert len(buffers) == len(aligned) == zed_frames
    for i in (0, len(aligned) // 2, len(aligned) - 1):
        fmt = formats[i][0]
        values = np.asarray(buffers[i][0], dtype=np.uint8).view(np.uint16).reshape(fmt["height"], fmt["width"])
        assert np.array_equal(values, stored[index_of[aligned[i]]]), aligned[i]

    # The pinhole is the rectified left camera the depth was computed in (the ZED's frames come rectified).
    calibration = json.loads(
        con.execute("SELECT calibration FROM depth WHERE scene = ? AND kind = 'depth_left'", [scene]).fetchone()[0]
    )
    left = calibration["left"]
    expected_k = np.array([[left["fx"], 0, left["cx"]], [0, left["fy"], left["cy"]], [0, 0, 1]])
    (k,) = [v for v in _column(chunks[ent.zed_camera(scene)], "Pinhole:image_from_camera") if v]
    assert np.allclose(np.array(k[0]).reshape(3, 3).T, expected_k)  # Rerun stores the matrix column-major

    # The camera path: the line strip is the poses table's translations, mm → m, in frame order.
    poses = con.execute("SELECT pose FROM poses WHERE scene = ? ORDER BY frame_index", [scene]).fetchall()
    expected_path = np.array([np.reshape(p[0], (4, 4))[:3, 3] for p in poses]) / 1000.0
    (strip,) = _column(chunks[ent.trajectory(scene)], "LineStrips3D:strips")
    assert len(poses) > 10 and np.allclose(np.array(strip[0]), expected_path, atol=1e-6)
    translations = _column(chunks[ent.zed_camera(scene)], "Transform3D:translation")
    assert len([t for t in translations if t]) == zed_frames


def test_two_photo_pairs_with_flags_and_the_registration_overlay(store, rerun_env, tmp_path):
    scenes = connect(store, only=["images"]).execute("SELECT DISTINCT scene FROM images ORDER BY scene").fetchall()
    chosen = [s[0] for s in scenes[:2]]
    assert len(chosen) == 2
    out = tmp_path / "photos.rrd"
    summary = write_recording(store, out, scenes=chosen, options=ViewOptions(max_side=256))
    assert summary.sets == [] and len(summary.pairs) == 2 and summary.problems == []
    _verify(out, rerun_env)
    chunks = _chunks(out)
    con = connect(store, only=["images", "registration"])
    for camera in ("canon", "p20"):
        n = con.execute(
            'SELECT count(*) FROM images WHERE camera = ? AND list_contains(?, scene) AND "array" IS NOT NULL',
            [camera, chosen],
        ).fetchone()[0]
        steps = _column(chunks[ent.photo(camera)], ent.PAIR)
        assert len(steps) == n == 2
        media = _column(chunks[ent.photo(camera)], "EncodedImage:media_type")
        assert media and all(m == ["image/jpeg"] for m in media)  # sent compressed
    registered = con.execute(
        "SELECT count(*) FROM registration WHERE media = 'image' AND camera_from = 'p20' AND camera_to = 'canon' "
        "AND homography IS NOT NULL AND list_contains(?, scene)",
        [chosen],
    ).fetchone()[0]
    assert registered >= 1
    overlays = [b for b in _column(chunks[ent.warped("canon", "p20")], "Image:buffer") if b]
    assert len(overlays) == registered  # the rest of the pair_index steps clear the overlay
    quality = " ".join(map(str, _column(chunks[ent.PHOTO_QUALITY], "TextDocument:text")))
    assert "flags" in quality and "sharpness" in quality
    assert len(_column(chunks[ent.PHOTO_REGISTRATION], ent.PAIR)) == 2


def test_every_and_max_side_thin_and_shrink_what_is_sent_and_depth_stays_exact(store, tmp_path):
    scene = _set_name(store)
    full = write_recording(store, tmp_path / "all.rrd", sets=[scene], options=BIG)
    write_recording(store, tmp_path / "thin.rrd", sets=[scene], options=ViewOptions(every=10, max_side=64))
    entity = ent.zed_eye(scene, "left")
    steps = _column(_chunks(tmp_path / "thin.rrd")[entity], ent.ALIGNED)
    assert steps and all(s % 10 == 0 for s in steps) and len(steps) < full.logged[entity] / 5
    chunks = _chunks(tmp_path / "thin.rrd")
    fmt = _column(chunks[ent.zed_depth(scene)], "DepthImage:format")[0][0]
    assert max(fmt["width"], fmt["height"]) <= 64
    # Nearest-neighbour shrinking: every depth value sent is one the store holds (no blended, invented depths).
    con = connect(store, only=["depth"])
    (depth_path,) = con.execute(
        "SELECT \"array\" FROM depth WHERE scene = ? AND kind = 'depth_left'", [scene]
    ).fetchone()
    stored = np.unique(ArrayStore.open(store, create=False).open_array(depth_path)[:])
    sent = np.asarray(_column(chunks[ent.zed_depth(scene)], "DepthImage:buffer")[0][0], np.uint8).view(np.uint16)
    assert np.isin(np.unique(sent), stored).all()
    assert (tmp_path / "thin.rrd").stat().st_size < (tmp_path / "all.rrd").stat().st_size / 5


def _cli(*args: str, env: dict[str, str] | None = None, code: str | None = None) -> subprocess.CompletedProcess:
    program = code or "from piv3etl.cli import app; app()"
    return subprocess.run(
        [sys.executable, "-c", program, *args],
        capture_output=True,
        text=True,
        env={**(env or os.environ), "COLUMNS": "200"},
        timeout=600,
    )


def test_cli_writes_the_file_and_says_how_to_open_it(store, rerun_env, tmp_path):
    out = tmp_path / "cli.rrd"
    done = _cli("view", str(store), "--set", _set_name(store), "--every", "5", "--out", str(out), env=rerun_env)
    assert done.returncode == 0, done.stderr
    assert f"rerun {out}" in done.stdout and out.exists()
    _verify(out, rerun_env)


def test_bad_selections_are_one_line_and_exit_2(store):
    for args in (["--set", "set99"], ["--scene", "999999"]):
        done = _cli("view", str(store), *args)
        assert done.returncode == 2, done.stderr
        assert "in this store (it has:" in done.stderr and "Traceback" not in done.stderr


def test_without_the_view_extra_the_message_gives_the_install_command(store):
    blocked = "import sys; sys.modules['rerun'] = None; from piv3etl.cli import app; app()"
    done = _cli("view", str(store), code=blocked)
    assert done.returncode == 1 and "pip install 'piv3etl[view]'" in done.stderr and "Traceback" not in done.stderr
    # Nothing else needs it: the CLI, the report and the selection import without Rerun.
    probe = (
        "import sys; sys.modules['rerun'] = None; import piv3etl.cli, piv3etl.report, piv3etl.view.selection; "
        "print('ok')"
    )
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout.strip() == "ok"


def test_zed_without_calibration_is_shown_without_depth_and_says_so(store, captures, tmp_path, rerun_env):
    store = _store_copy(store, tmp_path)  # only the ZED recording is ingested again: its calibration is gone
    ingest_in_process(captures["bare"], store, IngestConfig.from_dict(NO_LIMITS))
    out = tmp_path / "bare.rrd"
    done = _cli("view", str(store), "--out", str(out), env=rerun_env)
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "no depth" in done.stderr and "no poses" in done.stderr
    chunks = _chunks(out)
    scene = _set_name(store)
    assert ent.zed_eye(scene, "left") in chunks and ent.zed_depth(scene) not in chunks


def test_a_set_with_no_aligned_frame_says_how_to_align_it(store, captures, tmp_path):
    store = _store_copy(store, tmp_path)
    ingest_in_process(captures["full"], store, IngestConfig())  # re-aligned: the 8 s clips are below the 25 s floor
    done = _cli("view", str(store), "--set", _set_name(store), "--out", str(tmp_path / "none.rrd"))
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "no frame on the aligned grid" in done.stderr and "--no-clip-limits" in done.stderr
    assert not (tmp_path / "none.rrd").exists()


def test_the_report_names_the_view_command_per_set_and_flagged_pair(store):
    from piv3etl.report import render_report

    html = render_report(store)
    assert view_command(str(store), video_set=_set_name(store)) in html.replace("&#x27;", "'")


def _listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp writes them) with a socket listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, _, hex_port = local.rpartition(":")
            if state == "0A" and int(hex_port, 16) == port:
                found.add(address)
    return found


def _serve(store: Path, out: Path, env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    cmd = [
        sys.executable,
        "-c",
        "from piv3etl.cli import app; app()",
        "view",
        str(store),
        "--set",
        _set_name(store),
        "--every",
        "20",
        "--out",
        str(out),
        "--serve",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    for line in proc.stdout:
        if line.startswith("web viewer: "):
            return proc, line.split()[2]
    proc.wait(30)
    raise AssertionError(f"no URL printed: {proc.stderr.read()}")


def _closes(port: int, seconds: float = 15) -> bool:
    deadline = time.monotonic() + seconds
    while _listening_addresses(port) and time.monotonic() < deadline:
        time.sleep(0.2)
    return not _listening_addresses(port)


def test_serve_prints_a_loopback_url_that_answers_and_ctrl_c_stops_it(store, rerun_env, tmp_path):
    proc, url = _serve(store, tmp_path / "served.rrd", rerun_env)
    parsed = urllib.parse.urlsplit(url)
    try:
        assert parsed.hostname == "127.0.0.1"
        with urllib.request.urlopen(url, timeout=30) as response:
            assert response.status == 200 and b"<html" in response.read(4096).lower()
        assert _listening_addresses(parsed.port) == {"0100007F"}  # 127.0.0.1 only, not every interface
        data_port = urllib.parse.urlsplit(urllib.parse.parse_qs(parsed.query)["url"][0]).port
        assert _listening_addresses(data_port) == {"0100007F"}
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(30)
    assert code == 0
    assert _closes(parsed.port), "the web viewer outlived the command"


def test_a_killed_command_takes_its_web_viewer_with_it(store, rerun_env, tmp_path):
    proc, url = _serve(store, tmp_path / "killed.rrd", rerun_env)
    port = urllib.parse.urlsplit(url).port
    assert _listening_addresses(port)
    proc.kill()  # SIGKILL: no handler runs; the viewer must not stay behind serving (and using CPU)
    proc.wait(10)
    assert _closes(port), "an orphaned web viewer kept serving"
