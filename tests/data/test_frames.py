"""``Frames``: every item is the stored frame (or its window) of a camera on the aligned grid; crops are seeded
and resumable; DataLoader workers (started by ``loader``) deliver exactly what the dataset gives in process."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from piv3etl.data import Frames, loader
from piv3etl.data.selection import StoreSelection
from piv3etl.errors import WindowError
from piv3etl.store.zarr_store import ArrayStore


def test_items_are_the_stored_frames_of_every_camera_on_the_grid(small_store):
    frames = Frames(small_store)
    selection = StoreSelection(small_store)
    vs = selection.video_set(selection.sets[0])
    assert len(frames) == vs.grid_frames * len(vs.tracks)
    store = ArrayStore(small_store)
    for i in range(0, len(frames), 17):
        item = frames[i]
        track = vs.tracks[item["camera"]]
        row = track.frames[int(track.chosen[item["grid_index"]])]
        assert item["frame_index"] == row["frame_index"] and item["pts_s"] == row["pts_s"]
        stored = np.asarray(store.open_array(row["array"])[row["array_index"]])
        assert item["image"].dtype == torch.uint8 and item["window"] == (0, stored.shape[0], 0, stored.shape[1])
        assert np.array_equal(item["image"].permute(1, 2, 0).numpy(), stored)


def test_random_crops_are_seeded_per_epoch_and_item_and_equal_the_stored_window(small_store):
    frames = Frames(small_store, cameras=["zed"], crop=64, seed=5)
    store = ArrayStore(small_store)
    again = Frames(small_store, cameras=["zed"], crop=64, seed=5)
    n = len(frames)
    windows = {frames[i]["window"] for i in range(n)}
    assert len(windows) > n // 2, "random windows"
    for i in (0, 7, n - 1):
        a, b, next_epoch = frames[i], again[i], frames[i + n]
        assert a["window"] == b["window"] and torch.equal(a["image"], b["image"])
        assert next_epoch["grid_index"] == a["grid_index"] and next_epoch["window"] != a["window"]
        y0, y1, x0, x1 = a["window"]
        assert (y1 - y0, x1 - x0) == (64, 64)
        item = frames.items[i]
        stored = np.asarray(store.open_array(item.array)[item.array_index, y0:y1, x0:x1])
        assert np.array_equal(a["image"].permute(1, 2, 0).numpy(), stored)
    centred = Frames(small_store, cameras=["zed"], crop=64, random_crop=False)[0]["window"]
    h, w = frames.items[0].height, frames.items[0].width
    assert centred == ((h - 64) // 2, (h - 64) // 2 + 64, (w - 64) // 2, (w - 64) // 2 + 64)


def test_a_crop_larger_than_a_cameras_frames_names_the_camera_and_its_size(small_store):
    with pytest.raises(WindowError, match=r"p20 \(144×256\)"):
        Frames(small_store, crop=(150, 100))


@pytest.mark.slow
def test_two_dataloader_workers_deliver_what_the_dataset_gives_in_process(small_store):
    frames = Frames(small_store, crop=48, seed=1)
    in_process = [frames.__getitems__(list(range(k, min(k + 8, 40)))) for k in range(0, 40, 8)]
    batches = loader(frames, batch_size=8, workers=2, shuffle=False, sampler=range(40))
    got = list(batches)
    assert len(got) == len(in_process)
    for batch, expect in zip(got, in_process, strict=True):
        assert torch.equal(batch["image"], torch.stack([e["image"] for e in expect]))
        assert batch["camera"] == [e["camera"] for e in expect]
