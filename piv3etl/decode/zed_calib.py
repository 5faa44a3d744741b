"""ZED stereo calibration: the vendor's ``SN<serial>.conf`` and the dataset's ``calib.txt``.

``SN<serial>.conf`` is an INI file: ``[LEFT_CAM_<RES>]`` / ``[RIGHT_CAM_<RES>]`` with fx fy cx cy k1 k2 [p1 p2 k3]
per resolution (2K 2208×1242, FHD 1920×1080, HD 1280×720, VGA 672×376, per eye), and ``[STEREO]`` with
``Baseline`` (mm; some files spell it ``BaseLine``), ``TY``/``TZ`` (mm, optional) and per resolution the rotation
of the right camera relative to the left as a Rodrigues vector ``(RX_<RES>, CV_<RES>, RZ_<RES>)`` (radians).
Missing distortion terms are 0; a missing fx/fy/cx/cy or baseline is an error naming the key and the file.

OpenCV convention here: a point X in left-camera coordinates is ``R·X + T`` in right-camera coordinates, with
``T = (−Baseline, TY, TZ)`` mm (the right camera sits at +x of the left one).

``calib.txt`` (written on export, read back): one ``key value…`` per line, ``#`` comments::

    resolution 1920 1080
    left  fx fy cx cy k1 k2 p1 p2 k3
    right fx fy cx cy k1 k2 p1 p2 k3
    baseline_mm B
    translation_mm TX TY TZ
    rotation_rodrigues RX CV RZ
"""

from __future__ import annotations

import configparser
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from piv3etl.errors import CalibrationError, CorruptInputError, guarded_parser

RESOLUTIONS = {"2K": (2208, 1242), "FHD": (1920, 1080), "HD": (1280, 720), "VGA": (672, 376)}
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def distortion(self) -> np.ndarray:
        """(5,) float64, OpenCV order k1 k2 p1 p2 k3."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)


@dataclass(frozen=True)
class StereoCalibration:
    """One resolution of a stereo calibration (per-eye image size ``width`` × ``height``)."""

    resolution: str
    width: int
    height: int
    left: Intrinsics
    right: Intrinsics
    baseline_mm: float
    ty_mm: float
    tz_mm: float
    rotation: tuple[float, float, float]  # Rodrigues (RX, CV, RZ), radians
    source: str = ""

    @property
    def R(self) -> np.ndarray:
        return cv2.Rodrigues(np.asarray(self.rotation, dtype=np.float64))[0]

    @property
    def T(self) -> np.ndarray:
        return np.array([-self.baseline_mm, self.ty_mm, self.tz_mm], dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["rotation"] = list(self.rotation)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StereoCalibration:
        return cls(
            **{
                **d,
                "left": Intrinsics(**d["left"]),
                "right": Intrinsics(**d["right"]),
                "rotation": tuple(d["rotation"]),
            }
        )


def _three(values: list[float]) -> tuple[float, float, float]:
    x, y, z = values  # the caller has checked the count
    return x, y, z


def resolution_for(width: int, height: int | None = None) -> str:
    """The .conf section name for per-eye images ``width`` px wide (side-by-side frames: pass half the width)."""
    for name, (w, h) in RESOLUTIONS.items():
        if w == width and (height is None or h == height):
            return name
    raise CalibrationError(
        f"no ZED resolution is {width} px wide per eye; known: "
        + ", ".join(f"{n} {w}×{h}" for n, (w, h) in RESOLUTIONS.items())
    )


def _float(section: configparser.SectionProxy, key: str, where: str, default: float | None = None) -> float:
    value = section.get(key)
    if value is None:
        if default is not None:
            return default
        raise CalibrationError(f"{where}: [{section.name}] has no {key}")
    try:
        return float(value)
    except ValueError:
        raise CalibrationError(f"{where}: [{section.name}] {key}={value!r} is not a number") from None


@guarded_parser("ZED calibration (.conf) parser")
def read_conf(source: str | Path, *, text: str | None = None) -> dict[str, StereoCalibration]:
    """All resolutions a ``SN<serial>.conf`` describes (section name → calibration)."""
    where = str(source)
    # Keys are case-insensitive (BaseLine == Baseline); no interpolation: a '%' in a value is just a character.
    parser = configparser.ConfigParser(interpolation=None)
    try:
        if text is None:
            text = Path(source).read_text(encoding="utf-8", errors="strict")
        parser.read_string(text, source=where)
    except (configparser.Error, UnicodeDecodeError) as exc:
        raise CorruptInputError(f"{where}: not a ZED calibration file ({type(exc).__name__}: {exc})") from None
    if not parser.has_section("STEREO"):
        raise CalibrationError(f"{where}: no [STEREO] section (baseline and rotations)")
    stereo = parser["STEREO"]
    baseline = _float(stereo, "baseline", where)
    found = {}
    for name, (w, h) in RESOLUTIONS.items():
        left, right = f"LEFT_CAM_{name}", f"RIGHT_CAM_{name}"
        if not (parser.has_section(left) and parser.has_section(right)):
            continue
        eyes = []
        for section in (parser[left], parser[right]):
            eyes.append(
                Intrinsics(
                    *(_float(section, k, where) for k in ("fx", "fy", "cx", "cy")),
                    *(_float(section, k, where, 0.0) for k in DISTORTION_KEYS),
                )
            )
        rx, cv, rz = (_float(stereo, f"{axis}_{name}", where, 0.0) for axis in ("rx", "cv", "rz"))
        rotation = (rx, cv, rz)
        found[name] = StereoCalibration(
            name,
            w,
            h,
            eyes[0],
            eyes[1],
            baseline,
            _float(stereo, "ty", where, 0.0),
            _float(stereo, "tz", where, 0.0),
            rotation,
            where,
        )
    if not found:
        raise CalibrationError(
            f"{where}: no LEFT_CAM_<RES>/RIGHT_CAM_<RES> section pair (<RES> one of {', '.join(RESOLUTIONS)})"
        )
    return found


def calibration_for_size(
    calibs: dict[str, StereoCalibration], width: int, height: int, source: str | Path
) -> StereoCalibration:
    """The one of ``calibs`` made for per-eye images of ``width`` × ``height``."""
    for calib in calibs.values():
        if (calib.width, calib.height) == (width, height):
            return calib
    raise CalibrationError(
        f"{source}: no calibration for {width}×{height} images (it has "
        + ", ".join(f"{c.resolution} {c.width}×{c.height}" for c in calibs.values())
        + ")"
    )


def conf_for_size(source: str | Path, width: int, height: int | None = None) -> StereoCalibration:
    """The calibration of ``source`` that matches per-eye images of ``width`` (× ``height``)."""
    name = resolution_for(width, height)
    all_res = read_conf(source)
    if name not in all_res:
        raise CalibrationError(
            f"{source}: no calibration for {name} ({width} px per eye); the file has {', '.join(all_res)}"
        )
    return all_res[name]


def write_calib_txt(calib: StereoCalibration) -> str:
    def eye(e: Intrinsics) -> str:
        return " ".join(repr(float(getattr(e, k))) for k in ("fx", "fy", "cx", "cy", *DISTORTION_KEYS))

    t = calib.T
    return (
        "\n".join(
            [
                f"# ZED stereo calibration ({calib.resolution}), written by piv3etl; "
                "format: piv3etl/decode/zed_calib.py",
                f"resolution {calib.width} {calib.height}",
                f"left {eye(calib.left)}",
                f"right {eye(calib.right)}",
                f"baseline_mm {calib.baseline_mm!r}",
                "translation_mm " + " ".join(repr(float(v)) for v in t),
                "rotation_rodrigues " + " ".join(repr(float(v)) for v in calib.rotation),
            ]
        )
        + "\n"
    )


def write_conf(calibs: list[StereoCalibration]) -> str:
    """A ``SN<serial>.conf`` in the vendor's INI layout for standard-resolution calibrations (one baseline)."""
    lines = []
    for c in calibs:
        if c.resolution not in RESOLUTIONS or RESOLUTIONS[c.resolution] != (c.width, c.height):
            raise CalibrationError(f"{c.resolution} {c.width}×{c.height} is not a ZED resolution; use calib.txt")
        for side, eye in (("LEFT", c.left), ("RIGHT", c.right)):
            lines.append(f"[{side}_CAM_{c.resolution}]")
            lines += [f"{k}={getattr(eye, k)!r}" for k in ("fx", "fy", "cx", "cy", *DISTORTION_KEYS)]
            lines.append("")
    first = calibs[0]
    lines += ["[STEREO]", f"Baseline={first.baseline_mm!r}", f"TY={first.ty_mm!r}", f"TZ={first.tz_mm!r}"]
    for c in calibs:
        for axis, value in zip(("RX", "CV", "RZ"), c.rotation):
            lines.append(f"{axis}_{c.resolution}={float(value)!r}")
    return "\n".join(lines) + "\n"


@guarded_parser("calib.txt parser")
def read_calib_txt(source: str | Path, *, text: str | None = None) -> StereoCalibration:
    where = str(source)
    text = Path(source).read_text(encoding="utf-8") if text is None else text
    values: dict[str, list[float]] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        key, *rest = line.split()
        try:
            values[key] = [float(v) for v in rest]
        except ValueError:
            raise CorruptInputError(f"{where}:{n}: {key}: values must be numbers, got {' '.join(rest)!r}") from None
    need = {"resolution": 2, "left": 9, "right": 9, "baseline_mm": 1, "translation_mm": 3, "rotation_rodrigues": 3}
    for key, count in need.items():
        if key not in values:
            raise CalibrationError(f"{where}: no {key} line")
        if len(values[key]) != count:
            raise CalibrationError(f"{where}: {key} needs {count} values, got {len(values[key])}")
    w, h = (int(v) for v in values["resolution"])
    tx, ty, tz = values["translation_mm"]
    if abs(-tx - values["baseline_mm"][0]) > 1e-6 * max(1.0, abs(tx)):
        raise CalibrationError(f"{where}: translation_mm x ({tx}) is not −baseline_mm ({values['baseline_mm'][0]})")
    name = next((n for n, size in RESOLUTIONS.items() if size == (w, h)), f"{w}x{h}")
    return StereoCalibration(
        name,
        w,
        h,
        Intrinsics(*values["left"]),
        Intrinsics(*values["right"]),
        values["baseline_mm"][0],
        ty,
        tz,
        _three(values["rotation_rodrigues"]),
        where,
    )


@guarded_parser("calibration parser")
def read_calibration(path: str | Path) -> dict[str, StereoCalibration]:
    """A ``.conf`` (every resolution) or a ``calib.txt`` (its one resolution), by content."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    if "[STEREO]" in text.upper() or "[LEFT_CAM_" in text.upper():
        return read_conf(path, text=text)
    calib = read_calib_txt(path, text=text)
    return {calib.resolution: calib}
