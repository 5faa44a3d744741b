"""Loaded at start-up by the readers' venv python when this folder is on PYTHONPATH (tests only): a stand-in
for the two torchvision pieces lerobot 0.4.4 needs, because torchvision (and torchcodec) are CUDA builds here that
do not import beside the CPU torch:

- ``torchvision.transforms.ToTensor``: torchvision's conversion (uint8 → float in [0, 1]; 16-bit and 32-bit
  integer images → integer tensors, unscaled; channels first), which lerobot applies to image features;
- ``torchvision.io.VideoReader`` and ``set_video_backend``: lerobot's "pyav" backend calls these; here they decode
  with PyAV directly (seek to the key frame at or before the time asked, then every frame with its time in s).

Everything above them — lerobot's metadata, parquet loading, timestamp → file → frame lookup and its tolerance —
runs unchanged. ``datasets`` is imported first: it looks for torchvision when imported and must not find this.
"""

import sys
import types

import datasets  # noqa: F401
import numpy as np
import torch


class ToTensor:
    def __call__(self, pic):
        modes = {"I": np.int32, "I;16": np.int16, "F": np.float32}
        array = np.array(pic, modes.get(pic.mode, np.uint8), copy=True)
        if array.ndim == 2:
            array = array[:, :, None]
        tensor = torch.from_numpy(array).permute(2, 0, 1).contiguous()
        return tensor.float().div(255) if tensor.dtype == torch.uint8 else tensor


class VideoReader:
    def __init__(self, path, stream="video"):
        import av

        self.container = av.open(str(path))
        self._stream = self.container.streams.video[0]

    def seek(self, seconds, keyframes_only=False):
        self.container.seek(int(seconds / self._stream.time_base), stream=self._stream, backward=True)
        return self

    def __iter__(self):
        for frame in self.container.decode(self._stream):
            data = torch.from_numpy(frame.to_ndarray(format="rgb24")).permute(2, 0, 1)
            yield {"pts": float(frame.pts * self._stream.time_base), "data": data}


torchvision = types.ModuleType("torchvision")
torchvision.transforms = types.ModuleType("torchvision.transforms")
torchvision.transforms.ToTensor = ToTensor
torchvision.io = types.ModuleType("torchvision.io")
torchvision.io.VideoReader = VideoReader
torchvision.set_video_backend = lambda backend: None
for name in ("torchvision", "torchvision.transforms", "torchvision.io"):
    sys.modules[name] = getattr(torchvision, name.split(".")[1]) if "." in name else torchvision
