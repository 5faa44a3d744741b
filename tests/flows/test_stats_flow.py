"""The statistics flow on real Dask reporting to a real Prefect server, over a store ingested from the sample
capture; then the HTML report, checked by a strict parser and rendered in headless Chromium."""

from __future__ import annotations

import base64
import html
import json
import os
import re
import shutil
import subprocess
import sys
from datetime import datetime, timedelta
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from piv3etl.config import DetectConfig, StatsConfig
from piv3etl.report import SECTIONS, write_report
from piv3etl.stats.run import stats_in_process
from piv3etl.stats.summary import read_summary
from piv3etl.store.manifest import Manifests
from piv3etl.store.schema import SUMMARY_TABLES
from tests.services import dask_cluster

pytestmark = [pytest.mark.flow, pytest.mark.slow]
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
]


@pytest.fixture(scope="module")
def ingested(sample_capture, tmp_path_factory):
    """The sample capture ingested once (serially); tests copy the store before writing statistics into it."""
    from piv3etl.config import IngestConfig
    from piv3etl.ingest.run import ingest_in_process

    capture, truth = sample_capture
    store = tmp_path_factory.mktemp("stats-source") / "store"
    ingest_in_process(capture, store, IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}}))
    return store, truth


@pytest.fixture
def store(ingested, tmp_path):
    src, truth = ingested
    dst = tmp_path / "store"
    shutil.copytree(src, dst)
    return dst, truth


def _tables(root):
    return {t: sorted(map(repr, read_summary(root, t).to_pylist())) for t in SUMMARY_TABLES}


def test_flow_on_dask_equals_a_serial_run_and_matches_the_capture(prefect_api_url, store, tmp_path):
    from flows.stats import stats_on_dask

    root, truth = store
    serial_root = tmp_path / "serial"
    shutil.copytree(root, serial_root)
    cfg = StatsConfig(plots=False)
    (tmp_path / "dask").mkdir()
    with dask_cluster(tmp_path / "dask", n_workers=2) as address:
        summary = stats_on_dask(root, config=cfg, dask_address=address)
    assert summary["counts"]["failures"] == 0 and summary["counts"]["measure_units"] > 0
    stats_in_process(serial_root, cfg)
    assert _tables(root) == _tables(serial_root)

    manifests = Manifests(root / "manifests")
    images = manifests.read("images").to_pylist()
    # Time of day: every image scene with a capture time, counted once, at its earliest camera's hour.
    timed = {}
    for r in images:
        if r["capture_time"] is not None:
            timed[r["scene"]] = min(timed.get(r["scene"], r["capture_time"]), r["capture_time"])
    hours = {(r["media"], r["hour"]): r["scenes"] for r in read_summary(root, "time_of_day").to_pylist() if r["scenes"]}
    expected = {}
    for t in timed.values():
        expected[("image", t.hour)] = expected.get(("image", t.hour), 0) + 1
    for v in truth["videos"]:  # the set starts with its earliest camera (containers' creation_time, SVO2 stamps)
        hour = (datetime.fromisoformat(v["recorded_at"]) + timedelta(seconds=min(v["offset_s"].values()))).hour
        expected[("video", hour)] = expected.get(("video", hour), 0) + 1
    assert hours == expected
    # Depth density equals what ingest measured for each map.
    depth = {r["array"]: r["valid_fraction"] for r in manifests.read("depth").to_pylist()}
    for r in manifests.read("depth_density").to_pylist():
        if r["media"] == "image":
            assert r["valid_fraction"] == pytest.approx(depth[r["array"]], abs=1e-12)
    # Flags: the sample's deliberately bad shots.
    flags = {(r["camera"], r["flag"]) for r in read_summary(root, "flag_counts").to_pylist() if r["source"] == "images"}
    assert {("canon", "blur"), ("p20", "saturated"), ("canon", "color_cast")} <= flags
    # Colour: every pixel of every image counted once per channel.
    pixels = sum(r["height"] * r["width"] for r in images)
    red = sum(
        r["count"]
        for r in read_summary(root, "colour").to_pylist()
        if r["media"] == "image" and r["statistic"] == "red"
    )
    assert red == pixels

    again = stats_on_dask(root, config=cfg)  # local cluster this time: nothing left to do
    assert again["counts"]["units_planned"] == 0


def test_cli_stats_and_report(store):
    root, _ = store
    run = subprocess.run([PIV3ETL, "stats", str(root), "--serial", "--every", "20"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "tables in" in run.stdout
    out = root.parent / "report.html"
    run = subprocess.run([PIV3ETL, "report", str(root), "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert out.exists() and "piv3etl report" in out.read_text()
    missing = subprocess.run([PIV3ETL, "stats", str(root.parent / "nowhere")], capture_output=True, text=True)
    assert missing.returncode == 2


class StrictHTML(HTMLParser):
    """Fails on unbalanced tags; collects section ids and image sources."""

    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.sections, self.images, self.errors = [], [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "section":
            self.sections.append(attrs.get("id"))
        if tag == "img":
            self.images.append(attrs.get("src", ""))
            if not attrs.get("alt"):
                self.errors.append("img without alt")
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in self.VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes <{self.stack[-1] if self.stack else None}>")
        else:
            self.stack.pop()


def test_report_is_valid_self_contained_html_with_every_section(store, tmp_path):
    root, _ = store
    stats_in_process(root, StatsConfig(detect=DetectConfig(enabled=False)))
    path = write_report(root, tmp_path / "report.html")
    text = path.read_text()
    assert text.startswith("<!DOCTYPE html>")
    parser = StrictHTML()
    parser.feed(text)
    parser.close()
    assert parser.errors == [] and parser.stack == []
    assert parser.sections == list(SECTIONS)
    assert "http://" not in text and "https://" not in text  # nothing loaded from elsewhere
    # Every image is an inline PNG/JPEG that decodes: 5 plots and a thumbnail per flagged photo.
    flagged = sum(1 for r in Manifests(root / "manifests").read("images").to_pylist() if r["flags"])
    assert len(parser.images) == 5 + flagged
    for src in parser.images:
        kind, data = src.split(",", 1)
        assert kind in ("data:image/png;base64", "data:image/jpeg;base64")
        assert cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR) is not None
    failures = Manifests(root / "manifests").read("failures").to_pylist()
    assert failures and all(f["path"] in text for f in failures)
    assert "objects were skipped" in text
    # Readable tables: words break only where a line cannot hold them, but for paths and the messages that quote
    # them (long runs without a space), and a hash is short with the full value on hover (a 64-character hash
    # otherwise squeezes the other columns into mid-word breaks).
    assert "td,th{" in text and "overflow-wrap:break-word" in text.split("td,th{", 1)[1].split("}", 1)[0]
    assert '<td class="long">' in text and text.count("overflow-wrap:anywhere") == 1
    hashed = [f["sha256"] for f in failures if f.get("sha256")]
    assert hashed and all(f'title="{h}">{h[:12]}…<' in text for h in hashed)


# Measures, in the browser, where each table's right edge lies against the page body's (appended to a copy).
LAYOUT_PROBE = """<script>
const body = document.body.getBoundingClientRect().right;
const tables = [...document.querySelectorAll("table")].map(t => ({
  section: t.closest("section") ? t.closest("section").id : "", right: t.getBoundingClientRect().right}));
const cells = document.querySelectorAll("#failures td").length;
const probe = document.createElement("pre");
probe.id = "probe";
probe.textContent = JSON.stringify({body_right: body, tables: tables, failures_cells: cells});
document.body.appendChild(probe);
</script>"""


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def test_report_renders_in_headless_chromium(store, tmp_path):
    browser = _chromium()
    if browser is None:
        if os.environ.get("CI"):
            pytest.fail("Chromium is missing in CI: make test installs it (.ci/install-chromium)")
        pytest.skip("headless Chromium not installed: make test installs it as root (apt-get install chromium)")
    root, _ = store
    stats_in_process(root, StatsConfig(detect=DetectConfig(enabled=False)))
    page = write_report(root, tmp_path / "report.html")
    flags = [*CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([browser, *flags, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    for section in SECTIONS:  # the browser parsed and built every section
        assert f'<section id="{section}">' in dom.stdout
    shot = tmp_path / "report.png"
    render = subprocess.run(
        [browser, *flags, "--window-size=1280,5000", f"--screenshot={shot}", page.as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert render.returncode == 0 and shot.exists(), render.stderr[-2000:]
    image = cv2.imread(str(shot))
    assert image.shape[:2] == (5000, 1280)
    # Something was drawn: not a blank page (text, tables, plots give many distinct grey levels and colours).
    assert image.std() > 20 and len(np.unique(image.reshape(-1, 3)[::97], axis=0)) > 50
    # Issue 41: the run summary heads with the last ingest although a statistics run came after it, and every
    # table (the failures table with its long paths and messages too) fits inside the page at 1280 px.
    runs = sorted(Manifests(root / "manifests").read("runs").to_pylist(), key=lambda r: r["run_id"])
    assert runs[-1]["kind"] != "ingest"
    ingest = [r for r in runs if r["kind"] == "ingest"][-1]
    probe = tmp_path / "probe.html"
    probe.write_text(page.read_text().replace("</body>", LAYOUT_PROBE + "</body>"))
    dom = subprocess.run(
        [browser, *flags, "--window-size=1280,3000", "--dump-dom", probe.as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
    )
    layout = json.loads(html.unescape(re.search(r'<pre id="probe">(.*?)</pre>', dom.stdout, re.S).group(1)))
    assert layout["failures_cells"] > 0
    overflowing = [t for t in layout["tables"] if t["right"] > layout["body_right"] + 1]
    assert not overflowing, (layout["body_right"], overflowing)
    run_section = dom.stdout.split('<section id="run">')[1].split("</section>")[0]
    assert "Last ingest:" in run_section and ingest["run_id"] in run_section
    assert html.escape(ingest["input_root"]) in run_section and "Last run of each kind" in run_section
    keep = os.environ.get("PIV3ETL_KEEP_SCREENSHOT")
    if keep:
        shutil.copy(shot, keep)
    print(json.dumps({"screenshot": str(shot)}))


def test_registration_of_sampled_video_frames_is_stable_over_time(store):
    """The rig is rigid, so the homography between two cameras should hardly change over a set's aligned frames
    (it changes a little: the scene is 3D and the plane a homography fits shifts as the rig moves)."""
    from piv3etl.config import RegisterConfig
    from piv3etl.register.run import register_in_process

    root, _ = store
    summary = register_in_process(root, RegisterConfig(pairs=(("zed", "canon"), ("p20", "canon"))))
    assert summary["pairs"] > 0
    rows = [r for r in Manifests(root / "manifests").read("registration").to_pylist() if r["media"] == "video"]
    for pair in (("zed", "canon"), ("p20", "canon")):
        sel = sorted(
            (r for r in rows if (r["camera_from"], r["camera_to"]) == pair and r["homography"]),
            key=lambda r: r["index"],
        )
        assert len(sel) >= 5 and all(r["status"] != "failed" for r in sel)
        w, h = sel[0]["width_from"], sel[0]["height_from"]
        corners = np.float64([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]).reshape(-1, 1, 2)
        pts = np.array([cv2.perspectiveTransform(corners, np.reshape(r["homography"], (3, 3)))[:, 0] for r in sel])
        deviation = np.linalg.norm(pts - pts.mean(axis=0), axis=2)
        rms = float(np.sqrt((deviation**2).mean()))
        print(
            f"{pair[0]} → {pair[1]}: {len(sel)} sampled frames, corner spread rms {rms:.2f} px, "
            f"max {deviation.max():.2f} px (to image {sel[0]['width_to']}×{sel[0]['height_to']})"
        )
        assert rms < 2.5
