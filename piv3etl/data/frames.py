"""``Frames``: a torch dataset of the frames (or crops of them) of any camera on the sets' aligned grids — the loader
most training code wants first — and ``loader``, the DataLoader settings that keep its workers fast.

An item is a dict: ``image`` (3, h, w) **uint8** (normalise on the device: a quarter of float32's bytes through
the pinned host memory and the copy), ``scene``, ``camera``, ``grid_index``, ``frame_index``, ``pts_s`` and
``window`` (y0, y1, x0, x1 in the stored frame). With ``crop=None`` whole frames; with ``crop=S`` (or (h, w)) an
S × S window, random per item (seeded by (``seed``, epoch, item): index ``e·len + i`` is item i in epoch e, so
resumed or multi-worker epochs draw the same crops) or centred with ``random_crop=False``.

A batch's tiles are fetched together: the DataLoader hands a worker a whole batch (``__getitems__``), and its byte
ranges go out concurrently, which is what hides S3's latency (bench/loader.py).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from piv3etl.data.capture import DEFAULT_CACHE_BYTES, Capture
from piv3etl.errors import ExportSelectionError, WindowError
from piv3etl.store.tiles import Window


@dataclass(frozen=True)
class _Item:
    scene: str
    camera: str
    grid_index: int
    array: str
    array_index: int
    frame_index: int
    pts_s: float
    height: int
    width: int


class Frames(Dataset[dict[str, Any]]):
    """Frames of ``cameras`` (default all) of the ``sets`` (default all) of a store, one item per camera per grid
    point (see the module docstring)."""

    def __init__(
        self,
        store: str | os.PathLike[str] | Any,
        *,
        sets: Sequence[str] | None = None,
        cameras: Sequence[str] | None = None,
        crop: int | tuple[int, int] | None = None,
        random_crop: bool = True,
        seed: int = 0,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
    ):
        self.capture = Capture(store, cache_bytes=cache_bytes)
        self.crop = (crop, crop) if isinstance(crop, int) else crop
        self.random_crop, self.seed = random_crop, seed
        scenes = self.capture.selection.check_sets(list(sets) if sets else None)
        self.items: list[_Item] = []
        for scene in scenes:
            vs = self.capture.video_set(scene)
            for camera, track in sorted(vs.tracks.items()):
                if cameras and camera not in cameras:
                    continue
                shape = self.capture.selection.store.open_array(track.array).shape
                for g in range(vs.grid_frames):
                    row = track.frames[int(track.chosen[g])]
                    self.items.append(
                        _Item(
                            scene,
                            camera,
                            g,
                            row["array"],
                            int(row["array_index"]),
                            int(row["frame_index"]),
                            float(row["pts_s"]),
                            int(shape[1]),
                            int(shape[2]),
                        )
                    )
        if not self.items:
            raise ExportSelectionError(
                f"no frames of camera(s) {', '.join(cameras or ['any'])} on the aligned grid of "
                f"{', '.join(scenes) or 'any set'} in {self.capture.selection.root}"
            )
        if self.crop is not None:
            too_small = sorted({(i.camera, i.height, i.width) for i in self.items if not self._fits(i)})
            if too_small:
                raise WindowError(
                    f"a {self.crop[0]}×{self.crop[1]} crop does not fit the frames of "
                    + ", ".join(f"{c} ({h}×{w})" for c, h, w in too_small)
                )

    def _fits(self, item: _Item) -> bool:
        assert self.crop is not None
        return self.crop[0] <= item.height and self.crop[1] <= item.width

    def __len__(self) -> int:
        return len(self.items)

    def window(self, index: int) -> tuple[_Item, Window]:
        """The item behind dataset index ``index`` and the window it reads."""
        epoch, i = divmod(int(index), len(self.items))
        item = self.items[i]
        if self.crop is None:
            return item, (0, item.height, 0, item.width)
        ch, cw = self.crop
        if self.random_crop:
            rng = np.random.default_rng([self.seed, epoch, i])
            y0, x0 = int(rng.integers(0, item.height - ch + 1)), int(rng.integers(0, item.width - cw + 1))
        else:
            y0, x0 = (item.height - ch) // 2, (item.width - cw) // 2
        return item, (y0, y0 + ch, x0, x0 + cw)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.__getitems__([index])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        planned = [self.window(i) for i in indices]
        by_array: dict[str, list[int]] = {}
        for k, (item, _) in enumerate(planned):
            by_array.setdefault(item.array, []).append(k)
        images: list[np.ndarray | None] = [None] * len(planned)
        for array, ks in by_array.items():
            reads = self.capture.array(array).read_many([(planned[k][0].array_index, planned[k][1]) for k in ks])
            for k, image in zip(ks, reads, strict=True):
                images[k] = image
        out = []
        for (item, window), read in zip(planned, images, strict=True):
            assert read is not None
            out.append(
                {
                    "image": torch.from_numpy(np.ascontiguousarray(read)).permute(2, 0, 1),
                    "scene": item.scene,
                    "camera": item.camera,
                    "grid_index": item.grid_index,
                    "frame_index": item.frame_index,
                    "pts_s": item.pts_s,
                    "window": window,
                }
            )
        return out


def worker_init(_worker_id: int) -> None:
    """One thread per DataLoader worker for torch, OpenCV and zarr's codec pool: a worker is one core's work, and
    N workers × N threads each would only fight over the cores."""
    import cv2
    import zarr

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    zarr.config.set({"threading.max_workers": 1})


def loader(dataset: Dataset[Any], *, batch_size: int, workers: int = 2, shuffle: bool = True, **kwargs: Any) -> Any:
    """A DataLoader for ``dataset`` as bench/loader.py measured it: ``workers`` processes with ``worker_init``,
    batches fetched whole (``__getitems__``), pinned memory when CUDA is present, workers kept across epochs.

    Workers start from a fork server, not by forking the training process: a child forked from a process whose
    OpenCV or OpenMP thread pools have run can hang in them (found here: ``cv2.setNumThreads`` in a forked
    worker, after the parent had decoded PNGs), and obstore's runtime does not survive a fork either, so forked
    workers would fall back to s3fs. Scripts that use it need the usual ``if __name__ == "__main__":`` guard."""
    settings: dict[str, Any] = {
        "batch_size": batch_size,
        "shuffle": shuffle,
        "num_workers": workers,
        "pin_memory": torch.cuda.is_available(),
        "worker_init_fn": worker_init if workers else None,
        "persistent_workers": workers > 0,
        "prefetch_factor": 4 if workers else None,
        "multiprocessing_context": "forkserver" if workers else None,
    }
    settings.update(kwargs)
    return DataLoader(dataset, **settings)
