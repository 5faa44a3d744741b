"""Reading a store for training and analysis: a synchronised sample in one call (``Capture``), torch datasets of
frames and crops (``Frames``, ``loader``), over the window reader of ``piv3etl.store.tiles``. docs/training.md
shows them.

Names are imported on first use: ``piv3etl.data.selection`` (what the exports read) must not pull in torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "Capture": "piv3etl.data.capture",
    "Sample": "piv3etl.data.capture",
    "Frames": "piv3etl.data.frames",
    "loader": "piv3etl.data.frames",
    "worker_init": "piv3etl.data.frames",
    "ByteCache": "piv3etl.store.tiles",
    "TiledArray": "piv3etl.store.tiles",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_WHERE[name]), name)
