"""Stand-in ``pyzed.sl`` (see the package doc)."""

from __future__ import annotations

import enum
import io
from types import SimpleNamespace

import numpy as np

MAGIC = b"STANDIN1"


class ERROR_CODE(enum.Enum):
    SUCCESS = 0
    FAILURE = 1
    INVALID_SVO_FILE = 2
    END_OF_SVOFILE_REACHED = 3


class VIEW(enum.Enum):
    LEFT = 0
    RIGHT = 1
    LEFT_UNRECTIFIED = 2
    RIGHT_UNRECTIFIED = 3


class TIME_REFERENCE(enum.Enum):
    IMAGE = 0
    CURRENT = 1


class DEPTH_MODE(enum.Enum):
    NONE = 0
    PERFORMANCE = 1


class InitParameters:
    def __init__(self):
        self.svo_path, self.svo_real_time_mode, self.depth_mode = None, True, DEPTH_MODE.PERFORMANCE

    def set_from_svo_file(self, path: str) -> None:
        self.svo_path = path


class RuntimeParameters:
    pass


class Mat:
    def __init__(self):
        self._data = None

    def get_data(self) -> np.ndarray:
        return self._data


class Timestamp:
    def __init__(self, ns: int):
        self._ns = ns

    def get_nanoseconds(self) -> int:
        return self._ns


class Camera:
    def __init__(self):
        self._frames = None
        self._at = -1

    def open(self, init: InitParameters) -> ERROR_CODE:
        raw = open(init.svo_path, "rb").read()
        if not raw.startswith(MAGIC):
            return ERROR_CODE.INVALID_SVO_FILE
        self._frames = dict(np.load(io.BytesIO(raw[len(MAGIC) :])))
        self._unrectified_only = init.depth_mode == DEPTH_MODE.NONE
        return ERROR_CODE.SUCCESS

    def get_camera_information(self):
        t, h, w, _ = self._frames["left"].shape
        config = SimpleNamespace(resolution=SimpleNamespace(width=w, height=h), fps=float(self._frames["fps"]))
        return SimpleNamespace(serial_number=int(self._frames["serial"]), camera_configuration=config)

    def get_svo_number_of_frames(self) -> int:
        return len(self._frames["left"])

    def grab(self, runtime: RuntimeParameters) -> ERROR_CODE:
        self._at += 1
        if self._at == int(self._frames.get("fail_at", -1)):
            return ERROR_CODE.FAILURE
        return ERROR_CODE.END_OF_SVOFILE_REACHED if self._at >= len(self._frames["left"]) else ERROR_CODE.SUCCESS

    def retrieve_image(self, mat: Mat, view: VIEW) -> ERROR_CODE:
        if view not in (VIEW.LEFT_UNRECTIFIED, VIEW.RIGHT_UNRECTIFIED):
            raise AssertionError("piv3etl asks for unrectified views (it rectifies with the calibration itself)")
        rgb = self._frames["left" if view == VIEW.LEFT_UNRECTIFIED else "right"][self._at]
        mat._data = np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 255, np.uint8)])  # the SDK gives BGRA
        return ERROR_CODE.SUCCESS

    def get_timestamp(self, reference: TIME_REFERENCE) -> Timestamp:
        return Timestamp(int(self._frames["stamps"][self._at]))

    def close(self) -> None:
        self._frames = None


def write_standin_svo(
    path, pairs, *, fps: int = 30, serial: int = 1234, start_ns: int = 1_560_000_000_000_000_000, fail_at: int = -1
) -> list[int]:
    stamps = [start_ns + round(k * 1e9 / fps) for k in range(len(pairs))]
    buf = io.BytesIO()
    np.savez(
        buf,
        left=np.stack([p[0] for p in pairs]),
        right=np.stack([p[1] for p in pairs]),
        stamps=stamps,
        fps=fps,
        serial=serial,
        fail_at=fail_at,
    )
    with open(path, "wb") as fh:
        fh.write(MAGIC + buf.getvalue())
    return stamps
