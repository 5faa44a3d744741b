"""Load a nerfstudio export with nerfstudio's own dataparser and depth dataset (run in the readers' venv, not
ours: nerfstudio is never a piv3etl dependency) and write what it read to an .npz for the test to compare.

usage: python nerfstudio_reader.py DATASET_FOLDER OUT.npz SAMPLE_INDEX...
"""

import sys
from pathlib import Path

import numpy as np
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.data.datasets.depth_dataset import DepthDataset


def main() -> None:
    data, out, samples = Path(sys.argv[1]), Path(sys.argv[2]), [int(s) for s in sys.argv[3:]]
    # Poses as written: no re-orientation, centring or scaling (the defaults would move and scale the world).
    parser = NerfstudioDataParserConfig(
        data=data, orientation_method="none", center_method="none", auto_scale_poses=False, downscale_factor=1
    ).setup()
    result = {}
    for split in ("train", "val"):
        outputs = parser.get_dataparser_outputs(split)
        cams = outputs.cameras
        result[f"{split}_files"] = np.array([p.relative_to(data).as_posix() for p in outputs.image_filenames])
        result[f"{split}_c2w"] = cams.camera_to_worlds.numpy()
        result[f"{split}_K"] = np.stack(
            [cams.fx.numpy()[:, 0], cams.fy.numpy()[:, 0], cams.cx.numpy()[:, 0], cams.cy.numpy()[:, 0]], axis=1
        )
        result[f"{split}_wh"] = np.stack([cams.width.numpy()[:, 0], cams.height.numpy()[:, 0]], axis=1)
        if split == "train":
            dataset = DepthDataset(outputs)
            for i in samples:
                item = dataset[i]
                result[f"image_{i}"] = (item["image"].numpy() * 255).round().astype(np.uint8)
                result[f"depth_{i}"] = item["depth_image"].numpy()[..., 0]
            result["dataparser_scale"] = np.array(outputs.dataparser_scale)
    # The defaults a user trains with (orientation "up", centring, auto scale) load the same files too.
    default = NerfstudioDataParserConfig(data=data).setup().get_dataparser_outputs("train")
    result["default_train_count"] = np.array(len(default.image_filenames))
    np.savez(out, **result)


if __name__ == "__main__":
    main()
