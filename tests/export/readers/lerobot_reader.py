"""Load a LeRobot export with lerobot's own ``LeRobotDataset(repo_id, root=...)``, offline, and write what
``dataset[i]`` returned to an .npz for the test to compare (run in the readers' venv: lerobot is never a piv3etl
dependency).

What is replaced, and why: lerobot 0.4.4 imports torchvision at import time (``transforms.ToTensor`` for image
features) and decodes videos with torchcodec or torchvision; both are CUDA builds here that do not import next to
the CPU torch. So before lerobot is imported, a module named ``torchvision`` providing only ``transforms.ToTensor``
(the same conversion as torchvision's: uint8 → float in [0, 1], 16-bit → int tensor unscaled, channels first) is
registered, and ``decode_video_frames`` is replaced with a PyAV decoder that keeps lerobot's contract (frames
nearest each queried timestamp, ``FrameTimestampError`` beyond ``tolerance_s``, float32 in [0, 1], CHW).
Everything else — the metadata, episode index, parquet loading, timestamp → file lookup — is lerobot's own.

usage: python lerobot_reader.py DATASET_ROOT OUT.npz INDEX...
"""

import os
import sys
import types
from pathlib import Path

import datasets  # noqa: F401  (first: it looks for torchvision when imported and must not find the stand-in)
import numpy as np
import torch

os.environ["HF_HUB_OFFLINE"] = "1"  # a missing file fails at once instead of asking the Hub


class ToTensor:
    def __call__(self, pic):
        modes = {"I": np.int32, "I;16": np.int16, "F": np.float32}
        array = np.array(pic, modes.get(pic.mode, np.uint8), copy=True)
        if array.ndim == 2:
            array = array[:, :, None]
        tensor = torch.from_numpy(array).permute(2, 0, 1).contiguous()
        return tensor.float().div(255) if tensor.dtype == torch.uint8 else tensor


torchvision = types.ModuleType("torchvision")
torchvision.transforms = types.ModuleType("torchvision.transforms")
torchvision.transforms.ToTensor = ToTensor
sys.modules["torchvision"] = torchvision
sys.modules["torchvision.transforms"] = torchvision.transforms

import av  # noqa: E402
import lerobot.datasets.lerobot_dataset as lerobot_dataset  # noqa: E402
from lerobot.datasets.video_utils import FrameTimestampError  # noqa: E402


def decode_video_frames(video_path, timestamps, tolerance_s, backend=None):
    with av.open(str(video_path)) as container:
        stream = container.streams.video[0]
        frames = [(float(f.pts * stream.time_base), f.to_ndarray(format="rgb24")) for f in container.decode(stream)]
    times = np.array([t for t, _ in frames])
    out = []
    for ts in timestamps:
        i = int(np.argmin(np.abs(times - ts)))
        if abs(times[i] - ts) >= tolerance_s:
            raise FrameTimestampError(f"{video_path}: no frame within {tolerance_s} s of {ts} (nearest {times[i]})")
        out.append(torch.from_numpy(frames[i][1]).permute(2, 0, 1).float() / 255)
    return torch.stack(out)


lerobot_dataset.decode_video_frames = decode_video_frames


def main() -> None:
    root, out, indices = Path(sys.argv[1]), Path(sys.argv[2]), [int(i) for i in sys.argv[3:]]
    dataset = lerobot_dataset.LeRobotDataset("piv3etl/export", root=root, video_backend="pyav")
    result = {
        "num_frames": np.array(dataset.num_frames),
        "num_episodes": np.array(dataset.num_episodes),
        "fps": np.array(dataset.fps),
        "camera_keys": np.array(dataset.meta.camera_keys),
        "video_keys": np.array(dataset.meta.video_keys),
        "stats_keys": np.array(sorted(dataset.meta.stats)),
    }
    for i in indices:
        item = dataset[i]
        for key, value in item.items():
            if isinstance(value, torch.Tensor):
                result[f"{i}/{key}"] = value.numpy()
            else:
                result[f"{i}/{key}"] = np.array(value)
    np.savez(out, **result)


if __name__ == "__main__":
    main()
