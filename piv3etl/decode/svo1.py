"""SVO v1 recordings through the vendor's ZED SDK Python API (``pyzed.sl``), used only when it is installed (it
needs the SDK and CUDA; nothing here imports it otherwise). Same interface as ``Svo2Reader``: ``info`` per eye,
``frames()`` of ``StereoFrame`` (RGB, *unrectified*: ingest rectifies with the calibration like every other
source), ``error``.

Without the SDK, ``piv3etl.decode.svo2.svo_v1_error`` says how to convert the file (SVO2 or side-by-side MP4).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from piv3etl.decode.svo2 import StereoFrame, SvoInfo
from piv3etl.errors import CorruptInputError


def pyzed_available() -> bool:
    return importlib.util.find_spec("pyzed") is not None


class Svo1Reader:
    def __init__(self, path: str | Path, *, timeout_s: float = 60.0):
        import pyzed.sl as sl  # only here: the SDK is optional

        self._sl, self.path = sl, str(path)
        init = sl.InitParameters()
        init.set_from_svo_file(self.path)
        init.svo_real_time_mode = False  # every frame, as fast as it decodes
        init.depth_mode = sl.DEPTH_MODE.NONE  # our SGBM makes depth; the SDK's needs CUDA time we do not use
        self._camera = sl.Camera()
        status = self._camera.open(init)
        if status != sl.ERROR_CODE.SUCCESS:
            raise CorruptInputError(f"{self.path}: the ZED SDK cannot open this SVO ({status!r})")
        info = self._camera.get_camera_information()
        config = getattr(info, "camera_configuration", info)  # SDK 4 nests it; SDK 3 has it flat
        resolution = getattr(config, "resolution", None) or info.camera_resolution
        fps = float(getattr(config, "fps", 0.0) or getattr(info, "camera_fps", 0.0))
        frames = self._camera.get_svo_number_of_frames()
        self.info = SvoInfo(
            serial=int(info.serial_number),
            width=int(resolution.width),
            height=int(resolution.height),
            fps=fps,
            codec="svo1",
            frames=int(frames) if frames and frames > 0 else None,
        )
        self.error: CorruptInputError | None = None

    def __enter__(self) -> Svo1Reader:
        return self

    def __exit__(self, *exc: object) -> None:
        self._camera.close()

    @staticmethod
    def _rgb(mat: Any) -> np.ndarray:  # a pyzed sl.Mat
        data = np.asarray(mat.get_data())
        return np.ascontiguousarray(data[..., 2::-1])  # BGRA → RGB

    def frames(self) -> Iterator[StereoFrame]:
        sl = self._sl
        runtime = sl.RuntimeParameters()
        left, right = sl.Mat(), sl.Mat()
        index = 0
        while True:
            status = self._camera.grab(runtime)
            if status == sl.ERROR_CODE.END_OF_SVOFILE_REACHED:
                return
            if status != sl.ERROR_CODE.SUCCESS:
                self.error = CorruptInputError(f"{self.path}: the ZED SDK stopped at frame {index} ({status!r})")
                return
            self._camera.retrieve_image(left, sl.VIEW.LEFT_UNRECTIFIED)
            self._camera.retrieve_image(right, sl.VIEW.RIGHT_UNRECTIFIED)
            stamp = self._camera.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds()
            yield StereoFrame(index, int(stamp), self._rgb(left), self._rgb(right))
            index += 1
