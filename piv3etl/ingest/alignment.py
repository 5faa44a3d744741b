"""Start alignment and trimming of the videos of one set, from their ``videos`` and ``frames`` rows.

For every video other than the reference, the offset (``t_reference = pts_s + offset_s``) comes from a hand-set
override, else from audio (GCC-PHAT) and shared ego-motion (``piv3etl.derive.align``), combined:

- both trusted and within ``max_disagreement_frames``: audio's value (sample-exact), method ``audio+motion``;
- both trusted but apart: ``low_confidence`` + ``methods_disagree`` (one of them is wrong; a person must decide);
- one trusted: that one; neither: ``low_confidence`` (reported, not used).

Only ``ok`` videos enter the common overlap (latest start to earliest end, capped at ``max_clip_s``), which is
numbered on a regular grid at ``grid_fps``: ``aligned_index = round((pts_s + offset_s − overlap_start_s) ·
grid_fps)``. When two frames of a video round to the same grid point the nearer keeps it (the other is
``off_grid``). A video that is not ``ok`` keeps its frames and stamps, with no ``aligned_index``.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from piv3etl.config import AlignConfig, IngestConfig
from piv3etl.decode.video import read_audio
from piv3etl.derive.align import Offset, align_motion, gcc_phat, signal_from_shifts
from piv3etl.errors import AlignmentError, InputError
from piv3etl.hashing import stable_json
from piv3etl.ingest.inputs import LocalInputs
from piv3etl.lifecycle import UnitResult
from piv3etl.records import safe_name, utcnow
from piv3etl.store.location import as_location
from piv3etl.store.manifest import Manifests

AUDIO_RATE_HZ = 16000
FLAG_OFF_GRID = "off_grid"

AudioLoader = Callable[[dict[str, Any]], np.ndarray]


@dataclass
class Estimate:
    offset_s: float | None
    confidence: float | None
    method: str
    status: str
    flags: list[str]
    message: str | None = None
    motion: Offset | None = None
    audio: Offset | None = None


def alignment_key(scene: str, video_keys: Sequence[str], cfg: AlignConfig) -> str:
    """Changes when the set's videos or the align config (this set's overrides only) change."""
    params = {k: v for k, v in vars(cfg).items() if k != "offsets"}
    payload = {"scene": scene, "videos": sorted(video_keys), "align": params, "offsets": cfg.offsets.get(scene, {})}
    return hashlib.sha256(stable_json(payload).encode()).hexdigest()


def order_videos(videos: list[dict[str, Any]], cfg: AlignConfig) -> list[dict[str, Any]]:
    """Reference first: the first camera of ``cfg.reference_cameras`` present, then by camera and path."""
    rank = {c: i for i, c in enumerate(cfg.reference_cameras)}
    return sorted(videos, key=lambda v: (rank.get(v["camera"], len(rank)), v["source_path"]))


def _shifts(frames: list[dict[str, Any]]) -> list[tuple[float, float] | None]:
    return [None if f["motion_x"] is None else (f["motion_x"], f["motion_y"]) for f in frames]


def _combine(
    motion: Offset | None, audio: Offset | None, notes: list[str], cfg: AlignConfig, grid_fps: float
) -> Estimate:
    trusted = [e for e in (audio, motion) if e is not None and e.confidence >= cfg.min_confidence]
    extra = {"motion": motion, "audio": audio}
    if len(trusted) == 2 and audio is not None and motion is not None:
        apart = abs(audio.offset_s - motion.offset_s) * grid_fps
        if apart > cfg.max_disagreement_frames:
            return Estimate(
                audio.offset_s,
                min(audio.confidence, motion.confidence),
                "audio",
                "low_confidence",
                ["low_confidence", "methods_disagree"],
                f"audio ({audio.offset_s:+.4f} s) and motion ({motion.offset_s:+.4f} s) disagree by "
                f"{apart:.1f} frames; check the set and set align.offsets",
                **extra,
            )
        return Estimate(
            audio.offset_s, max(audio.confidence, motion.confidence), "audio+motion", "ok", [], None, **extra
        )
    if trusted:
        best = trusted[0]
        return Estimate(best.offset_s, best.confidence, best.method, "ok", [], "; ".join(notes) or None, **extra)
    found = [e for e in (audio, motion) if e is not None]
    if found:
        best = max(found, key=lambda e: e.confidence)
        notes.append(
            f"best estimate {best.offset_s:+.4f} s ({best.method}) has confidence {best.confidence:.2f} "
            f"< align.min_confidence {cfg.min_confidence}; not used — set align.offsets to accept it"
        )
        return Estimate(
            best.offset_s, best.confidence, best.method, "low_confidence", ["low_confidence"], "; ".join(notes), **extra
        )
    return Estimate(None, None, "none", "unaligned", ["low_confidence"], "; ".join(notes) or "no estimate", **extra)


def estimate_offsets(
    scene: str,
    videos: list[dict[str, Any]],
    frames: dict[str, list[dict[str, Any]]],
    cfg: AlignConfig,
    grid_fps: float,
    audio: AudioLoader | None,
) -> list[Estimate]:
    """One estimate per video of ``videos`` (reference first, see ``order_videos``)."""
    reference = videos[0]
    overrides = cfg.offsets.get(scene, {})
    out = [Estimate(0.0, 1.0, "reference", "ok", [])]
    ref_signal = ref_sound = None
    ref_notes: list[str] = []
    try:
        ref_signal = signal_from_shifts(
            [f["pts_s"] for f in frames[reference["cache_key"]]], _shifts(frames[reference["cache_key"]])
        )
    except AlignmentError as exc:
        ref_notes.append(f"reference motion: {exc}")
    if audio is not None and reference["has_audio"]:
        try:
            ref_sound = audio(reference)
        except InputError as exc:
            ref_notes.append(f"reference audio: {exc}")
    for video in videos[1:]:
        if video["camera"] in overrides:
            out.append(
                Estimate(
                    float(overrides[video["camera"]]),
                    1.0,
                    "override",
                    "ok",
                    [],
                    f"align.offsets[{scene!r}][{video['camera']!r}]",
                )
            )
            continue
        notes = list(ref_notes)
        motion = sound = None
        if ref_signal is not None:
            try:
                signal = signal_from_shifts(
                    [f["pts_s"] for f in frames[video["cache_key"]]], _shifts(frames[video["cache_key"]])
                )
                motion = align_motion(ref_signal, signal, max_offset_s=cfg.max_offset_s)
            except AlignmentError as exc:
                notes.append(f"motion: {exc}")
        if audio is not None and ref_sound is not None and video["has_audio"]:
            try:
                sound = gcc_phat(ref_sound, audio(video), AUDIO_RATE_HZ, max_offset_s=cfg.max_offset_s)
            except (AlignmentError, InputError) as exc:
                notes.append(f"audio: {exc}")
        out.append(_combine(motion, sound, notes, cfg, grid_fps))
    return out


@dataclass(frozen=True)
class Grid:
    start_s: float | None
    seconds: float | None
    frames: int
    flags: tuple[str, ...]


def common_grid(spans: list[tuple[float, float]], grid_fps: float, cfg: AlignConfig) -> Grid:
    """The trimmed common overlap of ``spans`` ((first, last) frame time on the reference timeline)."""
    start, end = max(s for s, _ in spans), min(e for _, e in spans)
    if end <= start:
        return Grid(None, None, 0, ("no_overlap",))
    flags = []
    if cfg.max_clip_s is not None and end - start > cfg.max_clip_s:
        end = start + cfg.max_clip_s
        flags.append("clip_capped")
    if cfg.min_clip_s is not None and end - start < cfg.min_clip_s:
        return Grid(start, end - start, 0, ("clip_too_short",))
    return Grid(start, end - start, math.floor((end - start) * grid_fps + 1e-6) + 1, tuple(flags))


def grid_positions(pts_s: np.ndarray, offset_s: float, grid: Grid, grid_fps: float) -> np.ndarray:
    """Aligned index per frame (−1: none); duplicates of a grid point go to the nearest frame only."""
    if grid.start_s is None:
        return np.full(len(pts_s), -1, np.int64)  # no common overlap: nothing is on the grid
    pos = (pts_s + offset_s - grid.start_s) * grid_fps
    idx = np.rint(pos).astype(np.int64)
    idx[(idx < 0) | (idx >= grid.frames)] = -1
    order = np.lexsort((np.abs(pos - idx), idx))  # by grid point, nearest first
    seen = set()
    for i in order:
        if idx[i] < 0:
            continue
        if idx[i] in seen:
            idx[i] = -2  # off grid: another frame is nearer this point
        else:
            seen.add(int(idx[i]))
    return idx


def align_set(
    scene: str,
    videos: list[dict[str, Any]],
    frames: dict[str, list[dict[str, Any]]],
    cfg: AlignConfig,
    key: str,
    run_id: str,
    audio: AudioLoader | None = None,
) -> tuple[list[dict[str, Any]], dict[str, list[dict[str, Any]]]]:
    """Alignment rows and rewritten frames rows (``aligned_index``, ``off_grid``) of one set.

    ``videos``: its ``videos`` rows; ``frames``: cache_key → that video's ``frames`` rows in frame order;
    ``audio``: loads a video's mono track at ``AUDIO_RATE_HZ`` (raises ``InputError``), None to skip audio.
    """
    if not videos:
        raise AlignmentError(f"set {scene!r} has no videos to align")
    videos = order_videos(videos, cfg)
    reference = videos[0]
    grid_fps = float(cfg.grid_fps or reference["fps"] or 30.0)
    estimates = estimate_offsets(scene, videos, frames, cfg, grid_fps, audio)
    pts = {v["cache_key"]: np.asarray([f["pts_s"] for f in frames[v["cache_key"]]], dtype=np.float64) for v in videos}
    usable = [(v, e) for v, e in zip(videos, estimates) if e.status == "ok" and len(pts[v["cache_key"]])]
    grid = common_grid(
        [(pts[v["cache_key"]].min() + e.offset_s, pts[v["cache_key"]].max() + e.offset_s) for v, e in usable],
        grid_fps,
        cfg,
    )
    if grid.frames == 0:
        for _, e in usable:
            e.status = "too_short" if "clip_too_short" in grid.flags else "unaligned"
            e.message = (
                f"common overlap {grid.seconds:.2f} s < align.min_clip_s {cfg.min_clip_s} s "
                "(piv3etl ingest --no-clip-limits, or align.min_clip_s null in --config, aligns short "
                "clips)"
                if grid.seconds is not None
                else "the videos do not overlap in time"
            )
    now = utcnow()
    alignment_rows, new_frames = [], {}
    for video, est in zip(videos, estimates):
        rows = [dict(f) for f in frames[video["cache_key"]]]
        positions = (
            grid_positions(pts[video["cache_key"]], est.offset_s, grid, grid_fps)
            if est.status == "ok" and grid.frames and est.offset_s is not None
            else np.full(len(rows), -1)
        )
        for row, p in zip(rows, positions):
            row["aligned_index"] = int(p) if p >= 0 else None
            row["flags"] = [f for f in row["flags"] if f != FLAG_OFF_GRID] + ([FLAG_OFF_GRID] if p == -2 else [])
            row["run_id"] = run_id
        new_frames[video["cache_key"]] = rows
        aligned = int(np.sum(positions >= 0))
        gaps = grid.frames - aligned if est.status == "ok" and grid.frames else None
        flags = list(est.flags) + list(grid.flags) + (["grid_gaps"] if gaps else [])
        alignment_rows.append(
            {
                "scene": scene,
                "camera": video["camera"],
                "source_path": video["source_path"],
                "source_sha256": video["source_sha256"],
                "cache_key": video["cache_key"],
                "reference_path": reference["source_path"],
                "offset_s": est.offset_s,
                "offset_frames": None if est.offset_s is None else est.offset_s * grid_fps,
                "confidence": est.confidence,
                "method": est.method,
                "status": est.status,
                "flags": sorted(set(flags)),
                "message": est.message,
                "motion_offset_s": est.motion.offset_s if est.motion else None,
                "motion_confidence": est.motion.confidence if est.motion else None,
                "audio_offset_s": est.audio.offset_s if est.audio else None,
                "audio_confidence": est.audio.confidence if est.audio else None,
                "grid_fps": grid_fps,
                "overlap_start_s": grid.start_s,
                "overlap_s": grid.seconds,
                "grid_frames": grid.frames,
                "aligned_frames": aligned,
                "grid_gaps": gaps,
                "alignment_key": key,
                "run_id": run_id,
                "aligned_at": now,
            }
        )
    return alignment_rows, new_frames


def _rows_for(
    manifests: Manifests, run_id: str, table: str, keys: set[str], among: list[str]
) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """Rows of ``table`` with ``cache_key`` in ``keys``: this run's pending rows in the units ``among``, else
    committed ones. Also returns cache_key → pending unit for the pending rows."""
    pending = manifests.read_pending(run_id, table, among)
    pending = pending.filter(pc.is_in(pending.column("cache_key"), value_set=pa.array(sorted(keys), pa.string())))
    units = dict(zip(pending.column("cache_key").to_pylist(), pending.column("_unit").to_pylist()))
    rows = pending.drop_columns(["_unit"]).to_pylist()
    missing = sorted(keys - set(units))
    if missing:  # videos ingested by an earlier run (a set whose alignment is stale, or gained a video)
        committed = manifests.read(table)
        committed = committed.filter(pc.is_in(committed.column("cache_key"), value_set=pa.array(missing, pa.string())))
        rows += committed.to_pylist()
    return rows, units


def align_scene(job: dict[str, Any], input_root: Any, store_root: Any, cfg: IngestConfig, run_id: str) -> UnitResult:
    """Align the videos of one set (a ``plan.align_jobs`` entry with its ``units``): its alignment rows and
    rewritten frames rows.

    Runs after the set's videos were ingested and staged; their frames rows (staged in this run, or committed
    before) come back with ``aligned_index`` and replace the earlier ones (``supersedes`` the staged units).
    """
    started = time.perf_counter()
    manifests = Manifests(as_location(store_root) / "manifests")
    keys = set(job["video_keys"])
    among = job["units"]  # this run's units that can hold the set's rows (ingest.run._align_work)
    videos, _ = _rows_for(manifests, run_id, "videos", keys, among)
    frames_rows, frame_units = _rows_for(manifests, run_id, "frames", keys, among)
    counts = {"scene": job["scene"], "videos": len(videos), "ok": 0, "not_ok": 0, "seconds": 0.0}
    if not videos:  # every video of the set failed to decode: the failures table says why
        return UnitResult(counts=counts)
    frames: dict[str, list[dict[str, Any]]] = {v["cache_key"]: [] for v in videos}
    for row in frames_rows:
        frames[row["cache_key"]].append(row)
    for rows in frames.values():
        rows.sort(key=lambda r: r["frame_index"])

    def audio(video: dict[str, Any]) -> np.ndarray:
        source = as_location(input_root) / video["source_path"]
        if not source.exists():
            raise InputError(f"{video['source_path']}: source no longer under the input root")
        with LocalInputs(input_root, [(video["source_path"], None, None)]) as local_root:
            return read_audio(local_root / video["source_path"], rate=AUDIO_RATE_HZ)

    rows, new_frames = align_set(job["scene"], videos, frames, cfg.align, job["key"], run_id, audio)
    supersedes: dict[str, list[str]] = {unit: ["frames"] for unit in sorted(set(frame_units.values()))}
    counts.update(
        ok=sum(r["status"] == "ok" for r in rows),
        not_ok=sum(r["status"] != "ok" for r in rows),
        seconds=time.perf_counter() - started,
    )
    return UnitResult(
        rows={"alignment": rows, "frames": [f for fs in new_frames.values() for f in fs]},
        counts=counts,
        supersedes=supersedes,
    )


def align_unit_name(scene: str) -> str:
    return f"align-{safe_name(scene)}"
