"""Entity paths and timeline names of a piv3etl recording: the one place the logger, the blueprint and the
tests agree on. Nothing here imports Rerun."""

from __future__ import annotations

import re

ALIGNED = "aligned_index"  # the set's common grid: frame i of every camera shows the same instant
PAIR = "pair_index"  # the photo pairing index


def pts_timeline(camera: str) -> str:
    """Container time of one camera's clip, in seconds (a duration timeline)."""
    return f"pts_{camera}"


def _part(name: str) -> str:
    # Rerun entity path parts are [A-Za-z0-9_.-]; anything else is escaped with a backslash.
    return re.sub(r"([^A-Za-z0-9_.\-])", r"\\\1", name)


def set_root(scene: str) -> str:
    return f"/sets/{_part(scene)}"


def camera_image(scene: str, camera: str) -> str:
    """Canon and P20 frames at ``…/<camera>``; the ZED's eyes at ``…/zed/left`` and ``…/zed/right``."""
    return f"{set_root(scene)}/{camera}"


def zed_eye(scene: str, eye: str) -> str:
    return f"{set_root(scene)}/zed/{eye}"


def zed_confidence(scene: str) -> str:
    return f"{set_root(scene)}/zed/confidence"


def world(scene: str) -> str:
    """The 3-D space of a set: the ZED's first frame, right-handed, x right, y down, z forward, metres."""
    return f"{set_root(scene)}/world"


def zed_camera(scene: str) -> str:
    """The ZED's left camera in ``world``: its pose (transform) and rectified intrinsics (pinhole)."""
    return f"{world(scene)}/zed"


def zed_depth(scene: str) -> str:
    return f"{zed_camera(scene)}/depth"


def trajectory(scene: str) -> str:
    return f"{world(scene)}/trajectory"


def motion(scene: str, camera: str, axis: str) -> str:
    return f"{set_root(scene)}/motion/{camera}/{axis}"


def alignment_doc(scene: str) -> str:
    return f"{set_root(scene)}/alignment"


def timing_log(scene: str) -> str:
    return f"{set_root(scene)}/timing"


PHOTOS = "/photos"


def photo(camera: str) -> str:
    return f"{PHOTOS}/{camera}"


def warped(camera_to: str, camera_from: str) -> str:
    """``camera_from``'s photo mapped by the registration homography into ``camera_to``'s pixels, drawn over it."""
    return f"{photo(camera_to)}/from_{camera_from}"


PHOTO_QUALITY = f"{PHOTOS}/quality"
PHOTO_REGISTRATION = f"{PHOTOS}/registration"
