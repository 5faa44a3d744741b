"""``piv3etl view``: play a capture back in the Rerun viewer — the cameras of a video set in sync on the aligned
grid, the ZED's depth as a point cloud on its path, the motion cues the alignment used, and photo pairs with
their registration drawn over each other.

``selection`` reads what to show from the manifests (no Rerun needed); ``recording`` and ``layout`` need the
optional ``view`` extra (``pip install 'piv3etl[view]'``), imported only when a recording is written.
"""

from __future__ import annotations

import shlex


def view_command(store: str, *, video_set: str | None = None, scene: str | None = None) -> str:
    """The exact ``piv3etl view`` command that writes one set's or one photo scene's recording."""
    if video_set is not None:
        args, name = ["--set", video_set], video_set
    elif scene is not None:
        args, name = ["--scene", scene], f"scene-{scene}"
    else:
        args, name = [], "capture"
    return shlex.join(["piv3etl", "view", str(store), *args, "--out", f"{name}.rrd"])
