"""Alignment through the whole ingest (encode → discover → decode → frames rows → align-set → store), on
generated video sets with exact offsets: every offset −15…+15 Canon frames for a 29.76 fps H.265 P20 and a
30 fps H.264 ZED-rate camera against a 29.97 fps H.264 Canon, each at its own resolution and framing."""

import numpy as np
import pytest

from piv3etl.config import IngestConfig
from piv3etl.ingest.run import ingest_in_process
from piv3etl.sample.rig import Rig
from piv3etl.sample.video import encode_video
from piv3etl.store.manifest import Manifests

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

CAMERAS = {  # name, fps, codec, size, zoom, mount shift
    "canon": ("Canon_{:02d}.MOV", "30000/1001", "libx264", (160, 90), 1.0, (0, 0)),
    "p20": ("P20_{:02d}.mp4", "29.76", "libx265", (128, 96), 1.25, (15, -10)),
    "zed": ("ZED_{:02d}.mp4", "30", "libx264", (176, 98), 0.9, (-20, 5)),
}
CANON_FPS = 30000 / 1001
SECONDS = 4.0


def _fps(text: str) -> float:
    num, _, den = text.partition("/")
    return float(num) / float(den or 1)


def test_every_offset_recovered_within_one_frame_end_to_end(tmp_path, monkeypatch):
    capture = tmp_path / "capture" / "VIDEO_DATA" / "RAW"
    truth = {}
    for n, k in enumerate(range(-15, 16), start=1):
        rig = Rig.make(500 + n, duration_s=SECONDS + 4)
        # The P20 starts k Canon frames after the Canon, the ZED-rate camera −k/2 (both directions, both rates).
        starts = {"canon": 1.5, "p20": 1.5 + k / CANON_FPS, "zed": 1.5 - (k // 2) / CANON_FPS}
        folder = capture / f"set{n:02d}"
        folder.mkdir(parents=True)
        for cam, (name, fps, codec, size, zoom, shift) in CAMERAS.items():
            frames = (
                image
                for _, image in rig.record(
                    start_s=starts[cam], fps=_fps(fps), seconds=SECONDS, size=size, zoom=zoom, shift=shift
                )
            )
            encode_video(frames, folder / name.format(n), size=size, fps=fps, codec=codec)
        truth[f"set{n:02d}"] = {cam: starts[cam] - starts["canon"] for cam in CAMERAS}

    # One more set whose two videos come from unrelated scenes: it must be flagged, not aligned.
    unrelated = capture / "set32"
    unrelated.mkdir()
    for cam, seed in (("canon", 900), ("p20", 901)):
        name, fps, codec, size, zoom, shift = CAMERAS[cam]
        frames = (
            image
            for _, image in Rig.make(seed, duration_s=SECONDS + 4).record(
                start_s=1.5, fps=_fps(fps), seconds=SECONDS, size=size, zoom=zoom, shift=shift
            )
        )
        encode_video(frames, unrelated / name.format(32), size=size, fps=fps, codec=codec)

    store = tmp_path / "store"
    cfg = IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}})
    read_among = []  # what each set's alignment reads of the run's staged units
    read_pending = Manifests.read_pending

    def recording(self, run_id, table, among=None):
        got = read_pending(self, run_id, table, among)
        read_among.append((among, set(got.column("_unit").to_pylist())))
        return got

    monkeypatch.setattr(Manifests, "read_pending", recording)
    summary = ingest_in_process(tmp_path / "capture", store, cfg)
    monkeypatch.undo()
    # A set's alignment reads only its own set's units (its cameras' groups and its own), never the whole run's:
    # that made a run's alignment cost grow with the square of its sets.
    assert len(read_among) == 2 * 32 and all(among is not None for among, _ in read_among)
    for among, units_read in read_among:
        assert len({name.rsplit("-", 1)[-1] for name in among}) == 1 and len(among) <= 4, among
        assert units_read <= set(among), (units_read, among)
    assert summary["status"] == "completed_with_warnings" and summary["counts"]["sets_aligned"] == 32
    assert summary["counts"]["videos_not_aligned"] == 1
    rows = Manifests(store / "manifests").read("alignment").to_pylist()
    flagged = [r for r in rows if r["scene"] == "set32" and r["camera"] == "p20"]
    assert flagged[0]["status"] == "low_confidence" and flagged[0]["confidence"] < cfg.align.min_confidence
    rows = [r for r in rows if r["scene"] != "set32"]
    assert len(rows) == 31 * 3
    errors = []
    for r in rows:
        want = truth[r["scene"]][r["camera"]]
        assert r["status"] == "ok" and r["confidence"] > cfg.align.min_confidence, r
        errors.append(abs(r["offset_s"] - want) * CANON_FPS)
    errors = np.asarray(errors)
    exact = int(np.sum(errors < 0.5))
    print(
        f"end-to-end alignment: {len(errors)} videos in 31 sets, max error {errors.max():.3f} frames, "
        f"{exact} exact to the nearest frame"
    )
    assert errors.max() <= 1.0, "100 % within ±1 frame"
    assert exact >= 0.95 * len(errors)

    # Every aligned frame sits on the common grid within half a grid step of its real time.
    frames = Manifests(store / "manifests").read("frames").to_pylist()
    by_video = {(r["scene"], r["source_path"]): r for r in rows}
    for r in rows:
        if r["camera"] == "canon":  # the reference runs at the grid's rate: it fills every grid point
            assert r["aligned_frames"] == r["grid_frames"] > 3.0 * CANON_FPS and r["grid_gaps"] == 0
    assert not any(f["aligned_index"] is not None for f in frames if f["scene"] == "set32" and f["camera"] == "p20")
    for f in frames:
        if f["aligned_index"] is None or f["scene"] == "set32":
            continue
        a = by_video[(f["scene"], f["source_path"])]
        grid_time = a["overlap_start_s"] + f["aligned_index"] / a["grid_fps"]
        assert abs(f["pts_s"] + a["offset_s"] - grid_time) <= 0.5 / a["grid_fps"] + 1e-9
