"""Load a LeRobot export with lerobot's own ``LeRobotDataset(repo_id, root=...)``, offline, and write what
``dataset[i]`` returned to an .npz for the test to compare (run in the readers' venv: lerobot is never a piv3etl
dependency).

The test runs it with ``shim/`` on PYTHONPATH, whose ``sitecustomize`` stands in for the torchvision pieces
lerobot imports (torchvision is a CUDA build here; shim/sitecustomize.py says exactly what is replaced). The rest —
the metadata, episode index, parquet loading, timestamp → file → frame lookup — is lerobot's own.

usage: python lerobot_reader.py DATASET_ROOT OUT.npz INDEX...
"""

import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main() -> None:
    root, out, indices = Path(sys.argv[1]), Path(sys.argv[2]), [int(i) for i in sys.argv[3:]]
    dataset = LeRobotDataset("piv3etl/export", root=root, video_backend="pyav")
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
