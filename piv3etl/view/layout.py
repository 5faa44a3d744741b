"""The default blueprint of a recording: per video set the cameras side by side, with the 3-D view, the motion
plots and the alignment notes below; the photo pairs likewise. Needs the ``view`` extra."""

from __future__ import annotations

from typing import Any

from piv3etl.view import entities as ent
from piv3etl.view.selection import PhotoPair, VideoSet

CAMERA_ORDER = ("canon", "p20", "zed")


def _set_tab(vs: VideoSet) -> Any:
    import rerun.blueprint as rrb

    s = vs.scene
    top: list[Any] = [
        rrb.Spatial2DView(origin=ent.camera_image(s, c), name=c) for c in ("canon", "p20") if c in vs.clips
    ]
    if "zed" in vs.clips:
        top.append(rrb.Spatial2DView(origin=ent.zed_eye(s, "left"), name="zed left"))
        if vs.zed is not None and vs.zed.right:
            top.append(rrb.Spatial2DView(origin=ent.zed_eye(s, "right"), name="zed right"))
        if vs.zed is not None and vs.zed.confidence:
            top.append(rrb.Spatial2DView(origin=ent.zed_confidence(s), name="zed confidence (red: least trusted)"))
    bottom: list[Any] = [
        rrb.Spatial3DView(origin=ent.world(s), name="zed depth and path (m)"),
        rrb.TimeSeriesView(origin=f"{ent.set_root(s)}/motion", name="motion cues per camera"),
        rrb.Vertical(
            rrb.TextDocumentView(origin=ent.alignment_doc(s), name="alignment"),
            rrb.TextLogView(origin=ent.timing_log(s), name="timing faults"),
        ),
    ]
    return rrb.Vertical(rrb.Horizontal(*top), rrb.Horizontal(*bottom), row_shares=[3, 2], name=f"set {s}")


def _photo_tab(pairs: list[PhotoPair]) -> Any:
    import rerun.blueprint as rrb

    cameras = sorted({c for p in pairs for c in p.shots}, key=lambda c: (CAMERA_ORDER + (c,)).index(c))
    top = [rrb.Spatial2DView(origin=ent.photo(c), name=f"{c} (+ registered overlays)") for c in cameras]
    bottom = [
        rrb.TextDocumentView(origin=ent.PHOTO_QUALITY, name="quality flags"),
        rrb.TextDocumentView(origin=ent.PHOTO_REGISTRATION, name="registration"),
    ]
    return rrb.Vertical(rrb.Horizontal(*top), rrb.Horizontal(*bottom), row_shares=[3, 1], name="photos")


def blueprint(sets: list[VideoSet], pairs: list[PhotoPair]) -> Any:
    import rerun.blueprint as rrb

    tabs = [_set_tab(vs) for vs in sets if vs.clips]
    if pairs:
        tabs.append(_photo_tab(pairs))
    root = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs)
    timeline = ent.ALIGNED if any(vs.clips for vs in sets) else ent.PAIR
    return rrb.Blueprint(root, rrb.TimePanel(timeline=timeline), collapse_panels=True)
