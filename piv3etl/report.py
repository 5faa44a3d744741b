"""``piv3etl report``: one self-contained HTML page about a store (no external files, scripts or fonts).

Sections (each an ``<section id=…>``): run summary, outputs per camera, failures, quality-flagged shots with
thumbnails, alignment per video set, cross-camera registration, statistics (headline figures, plots, top classes,
depth density). Images are inlined as data URIs; every text from the store is HTML-escaped.
"""

from __future__ import annotations

import base64
import html
import json
import os
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from piv3etl import __version__
from piv3etl.stats.summary import read_summary
from piv3etl.store.location import Location, as_location
from piv3etl.store.manifest import Manifests, newest_per_source, require_store
from piv3etl.store.zarr_store import ArrayStore
from piv3etl.view import view_command

SECTIONS = ("run", "outputs", "failures", "flagged", "alignment", "registration", "statistics")
THUMB_SIDE = 192
MAX_ROWS = 500  # longer tables are cut, with a note saying how to query the rest
PLOTS = (
    ("time_of_day.png", "Scenes per hour of day"),
    ("colour.png", "Colour distributions per camera"),
    ("depth.png", "Depth-map density and depth histogram"),
    ("classes_images.png", "Top object classes: images"),
    ("classes_videos.png", "Top object classes: videos"),
)
CSS = """
body{font:14px/1.45 system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222;padding:0 1em}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0;max-width:100%}td,th{border:1px solid #ddd;padding:3px 8px;
text-align:left;vertical-align:top;overflow-wrap:break-word;hyphens:manual}th{background:#f4f4f4;white-space:nowrap}
td.long{overflow-wrap:anywhere}.wide{overflow-x:auto;max-width:100%}
td.hash{white-space:nowrap;font-family:ui-monospace,monospace}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.bad{color:#b00020}.warn{color:#a15c00}.ok{color:#1b7a1b}.note{color:#666}
.thumbs{display:flex;flex-wrap:wrap;gap:12px}.thumbs figure{margin:0;width:200px}
.thumbs img{max-width:192px;max-height:192px;border:1px solid #ccc}
figure figcaption{font-size:12px;overflow-wrap:break-word}
img.plot{max-width:100%;border:1px solid #eee}
"""


def _e(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return html.escape(", ".join(str(v) for v in value))
    return html.escape(str(value))


def table_html(rows: list[dict[str, Any]], columns: list[str], *, empty: str = "none") -> str:
    if not rows:
        return f'<p class="note">{_e(empty)}</p>'
    head = "".join(f"<th>{_e(c)}</th>" for c in columns)
    body = []
    for r in rows[:MAX_ROWS]:
        body.append("<tr>" + "".join(_cell(c, r.get(c)) for c in columns) + "</tr>")
    more = (
        f'<p class="note">{len(rows) - MAX_ROWS} more rows: query them with <code>piv3etl sql</code></p>'
        if len(rows) > MAX_ROWS
        else ""
    )
    # The wrapper scrolls what cannot fit a very narrow window instead of cutting it off.
    return f'<div class="wide"><table><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table></div>{more}'


# Columns of paths and messages that quote them: long runs without a space. A table sizes a column by its longest
# unbreakable run, so these (and only these: other words keep whole) may break anywhere; the failures table ran
# off the page before.
LONG_TEXT_COLUMNS = frozenset({"path", "message", "reason", "source_path", "input root", "value"})
HASH_SHOWN = 12  # hex digits of a sha256 shown in a table; the full value is the cell's tooltip


def _cell(column: str, value: Any) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f'<td class="num">{_e(value)}</td>'
    if column.endswith("sha256") and isinstance(value, str) and len(value) > HASH_SHOWN:
        # A full hash is 64 characters without a break point: shown whole it forces the other columns to wrap.
        return f'<td class="hash" title="{_e(value)}">{_e(value[:HASH_SHOWN])}…</td>'
    if column in LONG_TEXT_COLUMNS:
        return f'<td class="long">{_e(value)}</td>'
    return f"<td>{_e(value)}</td>"


def thumbnail_uri(image: np.ndarray, side: int = THUMB_SIDE) -> str:
    """A JPEG data URI of an (H, W, 3) RGB image scaled to ``side`` px on its long side."""
    h, w = image.shape[:2]
    scale = side / max(h, w)
    if scale < 1:
        image = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85]
    )
    if not ok:
        raise ValueError("JPEG encoding of a thumbnail failed")
    return "data:image/jpeg;base64," + base64.b64encode(data.tobytes()).decode()


def _kind(run: dict[str, Any]) -> str:
    return run.get("kind") or "ingest"  # runs.v1 rows (before jobs had kinds) were all ingests


def _run_section(manifests: Manifests) -> str:
    runs = sorted(manifests.read("runs").to_pylist(), key=lambda r: r["run_id"])
    ingests = [r for r in runs if _kind(r) == "ingest"]
    if not ingests:
        return '<p class="note">no ingest run has finished on this store yet</p>'
    last = ingests[-1]  # the summary heads with the last *ingest*; statistics and registration runs are listed below
    counts = json.loads(last["counts"])
    css = {"completed": "ok", "completed_with_warnings": "warn"}.get(last["status"], "bad")
    facts = [
        {"field": "last ingest", "value": last["run_id"]},
        {"field": "status", "value": last["status"]},
        {"field": "input root", "value": last.get("input_root")},
        {"field": "started (UTC)", "value": last["started_at"]},
        {"field": "duration (s)", "value": round(last["duration_s"], 1)},
        {"field": "code / pipeline version", "value": f"{last['code_version']} / {last['pipeline_version']}"},
        {"field": "ingest runs so far", "value": len(ingests)},
    ]
    latest = {_kind(r): r for r in runs}  # runs are sorted by id: the last of each kind wins
    per_kind = Counter(_kind(r) for r in runs)
    kinds = [
        {"kind": kind, "last run": r["run_id"], "status": r["status"], "runs": per_kind[kind]}
        for kind, r in sorted(latest.items())
    ]
    count_rows = [{"count": k, "value": v} for k, v in counts.items()]
    return (
        f'<p>Last ingest: <b class="{css}">{_e(last["status"])}</b></p>'
        + table_html(facts, ["field", "value"])
        + "<h3>Counts of the last ingest</h3>"
        + table_html(count_rows, ["count", "value"])
        + "<h3>Last run of each kind</h3>"
        + table_html(kinds, ["kind", "last run", "status", "runs"])
    )


def _outputs_section(manifests: Manifests, images: list[dict[str, Any]], videos: list[dict[str, Any]]) -> str:
    per: Counter[tuple[str, str]] = Counter()
    for r in images:
        per[(r["camera"], "images")] += 1
    for r in videos:
        per[(r["camera"], "videos")] += 1
        per[(r["camera"], "frames")] += r["frame_count"]
    for r in manifests.read("depth", columns=["camera", "kind"]).to_pylist():
        per[(r["camera"], "depth maps")] += r["kind"].startswith("depth")
    arrays = manifests.read("arrays", columns=["stored_bytes", "nbytes"]).to_pylist()
    cameras = sorted({c for c, _ in per})
    rows = [
        {"camera": c, **{k: per.get((c, k), 0) for k in ("images", "videos", "frames", "depth maps")}} for c in cameras
    ]
    stored = sum(a["stored_bytes"] or 0 for a in arrays) / 2**20
    raw = sum(a["nbytes"] or 0 for a in arrays) / 2**20
    return (
        table_html(rows, ["camera", "images", "videos", "frames", "depth maps"], empty="no outputs yet")
        + f"<p>{len(arrays)} arrays, {stored:.1f} MiB stored ({raw:.1f} MiB uncompressed)</p>"
    )


def _failures_section(manifests: Manifests) -> str:
    rows = sorted(manifests.read("failures").to_pylist(), key=lambda r: (r["path"], r["stage"]))
    return f"<p>{len(rows)} failure rows: the files stay where they are, the run went on.</p>" + table_html(
        rows, ["path", "stage", "error_type", "message", "sha256", "run_id"], empty="no failures"
    )


def _view_hint(command: str) -> str:
    return f'<br><span class="note">play it: <code>{_e(command)}</code></span>'


def _flagged_section(store: ArrayStore, images: list[dict[str, Any]], root: Any) -> str:
    flagged = sorted((r for r in images if r["flags"]), key=lambda r: (r["scene"], r["camera"]))
    if not flagged:
        return '<p class="note">no photo carries a quality flag</p>'
    figures = []
    for r in flagged[:MAX_ROWS]:
        try:
            uri = thumbnail_uri(np.asarray(store.open_array(r["array"])[...]))
            img = f'<img alt="{_e(r["source_path"])}" src="{uri}">'
        except (OSError, ValueError, KeyError) as exc:  # a damaged array: say so, keep the report
            img = f'<p class="bad">thumbnail unavailable: {_e(type(exc).__name__)}: {_e(exc)}</p>'
        figures.append(
            f"<figure>{img}<figcaption><b>{_e(r['flags'])}</b><br>{_e(r['source_path'])}<br>"
            f"sharpness {_e(r.get('sharpness'))}, clipped {_e(r.get('clipped_fraction'))}, "
            f"cast {_e(r.get('color_cast'))}{_view_hint(view_command(str(root), scene=r['scene']))}"
            "</figcaption></figure>"
        )
    return f'<p>{len(flagged)} flagged photos.</p><div class="thumbs">{"".join(figures)}</div>'


def _alignment_section(manifests: Manifests, root: Any) -> str:
    rows = sorted(manifests.read("alignment").to_pylist(), key=lambda r: (r["scene"], r["camera"]))
    commands = "".join(
        f"<li><code>{_e(view_command(str(root), video_set=scene))}</code></li>"
        for scene in sorted({r["scene"] for r in rows})
    )
    hint = f'<p class="note">check a set by eye, its cameras in sync (Rerun viewer):</p><ul>{commands}</ul>'
    return (hint if rows else "") + table_html(
        rows,
        [
            "scene",
            "camera",
            "offset_s",
            "offset_frames",
            "confidence",
            "method",
            "status",
            "flags",
            "overlap_s",
            "grid_frames",
            "aligned_frames",
            "message",
        ],
        empty="no video sets aligned",
    )


def _median(values: list[Any]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.median(present)) if present else None


def _registration_section(manifests: Manifests, root: Location) -> str:
    rows = manifests.read("registration").to_pylist()
    if not rows:
        return f'<p class="note">no registration yet: run <code>piv3etl register {_e(root)}</code></p>'
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["media"], r["camera_from"], r["camera_to"]), []).append(r)
    summary = []
    for (media, cam_from, cam_to), group in sorted(groups.items()):
        status = Counter(r["status"] for r in group)
        usable = [r for r in group if r["status"] != "failed"]
        summary.append(
            {
                "media": media,
                "pair": f"{cam_from} → {cam_to}",
                "pairs": len(group),
                "ok": status["ok"],
                "weak": status["weak"],
                "failed": status["failed"],
                "median_uncertainty_px": _median([r["uncertainty_px"] for r in usable]),
                "median_reprojection_px": _median([r["reprojection_px"] for r in usable]),
                "median_inliers": _median([r["inliers"] for r in usable]),
                "median_overlap": _median([r["overlap"] for r in usable]),
                "median_parallax_fraction": _median([r["parallax_fraction"] for r in usable]),
            }
        )
    doubtful = sorted((r for r in rows if r["status"] != "ok"), key=lambda r: (r["status"], r["scene"], r["index"]))
    for r in doubtful:  # the command that shows the pair (photos: the overlay) or the set, to judge it by eye
        where = {"scene": r["scene"]} if r["media"] == "image" else {"video_set": r["scene"]}
        r["view"] = view_command(str(root), **where)
    return (
        table_html(summary, list(summary[0]))
        + "<h3>Weak and failed pairs</h3>"
        + table_html(
            doubtful,
            [
                "scene",
                "index",
                "media",
                "camera_from",
                "camera_to",
                "status",
                "reason",
                "uncertainty_px",
                "inliers",
                "overlap",
                "view",
            ],
            empty="every pair registered ok",
        )
    )


def _plot_uri(path: Location) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def _statistics_section(root: Location) -> str:
    summary = read_summary(root, "summary").to_pylist()
    if not summary:
        return f'<p class="note">no statistics yet: run <code>piv3etl stats {_e(root)}</code></p>'
    parts = [
        table_html(
            summary, ["media", "scenes", "images_analysed", "instances", "instances_per_scene", "model", "model_sha256"]
        )
    ]
    if all(r["model"] is None for r in summary):
        parts.append('<p class="warn">objects were skipped (no detector model); the other statistics ran</p>')
    for name, title in PLOTS:
        path = root / "stats" / "plots" / name
        if path.exists():
            parts.append(f'<h3>{_e(title)}</h3><img class="plot" alt="{_e(title)}" src="{_plot_uri(path)}">')
    classes = [r for r in read_summary(root, "class_counts").to_pylist() if r["top"]]
    parts.append(
        "<h3>Top classes</h3>"
        + table_html(classes, ["media", "rank", "class", "instances", "fraction"], empty="no detections")
    )
    density = read_summary(root, "depth_density_scene").to_pylist()
    parts.append(
        "<h3>Depth density per scene</h3>"
        + table_html(
            density,
            ["scene", "camera", "media", "maps", "valid_fraction", "min_valid_fraction", "max_valid_fraction"],
            empty="no depth maps",
        )
    )
    flags = read_summary(root, "flag_counts").to_pylist()
    parts.append("<h3>Flags</h3>" + table_html(flags, ["source", "camera", "flag", "count", "total"], empty="no flags"))
    return "".join(parts)


def render_report(store_root: str | os.PathLike[str]) -> str:
    """The report of the store at ``store_root`` as one HTML string."""
    root = require_store(store_root)
    manifests = Manifests(root / "manifests")
    store = ArrayStore(root)
    images, videos = newest_per_source(manifests, "images"), newest_per_source(manifests, "videos")
    body = {
        "run": ("Run summary", _run_section(manifests)),
        "outputs": ("Outputs", _outputs_section(manifests, images, videos)),
        "failures": ("Failures", _failures_section(manifests)),
        "flagged": ("Quality-flagged shots", _flagged_section(store, images, root)),
        "alignment": ("Video alignment", _alignment_section(manifests, root)),
        "registration": ("Registration", _registration_section(manifests, root)),
        "statistics": ("Statistics", _statistics_section(root)),
    }
    assert tuple(body) == SECTIONS
    generated = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    nav = " · ".join(f'<a href="#{sid}">{_e(title)}</a>' for sid, (title, _) in body.items())
    sections = "".join(
        f'<section id="{sid}"><h2>{_e(title)}</h2>{content}</section>' for sid, (title, content) in body.items()
    )
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>piv3etl report: {_e(root.name)}'
        f"</title><style>{CSS}</style></head><body><h1>piv3etl report: {_e(root)}</h1>"
        f'<p class="note">generated {generated} by piv3etl {__version__}</p><nav>{nav}</nav>{sections}'
        "</body></html>\n"
    )


def write_report(store_root: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Path | Location:
    """Write the report (default ``STORE/report.html``, on S3 too) as one whole object; returns where (a
    ``Path`` when it is local)."""
    target = as_location(out) if out else as_location(store_root) / "report.html"
    target.write_text(render_report(store_root))
    return target.path if target.is_local else target
