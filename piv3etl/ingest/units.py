"""Units of ingest work: a unit (one image, pair or recording), a group (scene × camera: one task), their cache
keys and where their arrays live in ``data.zarr``."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import PurePosixPath
from typing import Any

from piv3etl import __version__
from piv3etl.config import IngestConfig
from piv3etl.hashing import cache_key
from piv3etl.ingest.discovery import InputFile
from piv3etl.records import safe_name

IMAGE_DIMS = ("y", "x", "c")  # dimension names of an (H, W, 3) image array


@dataclass(frozen=True)
class Unit:
    """One image to ingest: a raw with its optional JPEG companion, or a JPEG/PNG on its own."""

    primary: InputFile
    companion: InputFile | None
    key: str
    time_txt_time: datetime | None = None
    # A ZED stereo pair: primary = left, companion = right, with the calibration file found for it (if any).
    stereo: bool = False
    calibration: InputFile | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "primary": self.primary.to_dict(),
            "companion": self.companion.to_dict() if self.companion else None,
            "key": self.key,
            "time_txt_time": self.time_txt_time,
            "stereo": self.stereo,
            "calibration": self.calibration.to_dict() if self.calibration else None,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Unit:
        return cls(
            primary=InputFile.from_dict(d["primary"]),
            companion=InputFile.from_dict(d["companion"]) if d["companion"] else None,
            key=d["key"],
            time_txt_time=d["time_txt_time"],
            stereo=d.get("stereo", False),
            calibration=InputFile.from_dict(d["calibration"]) if d.get("calibration") else None,
        )


@dataclass(frozen=True)
class Group:
    scene: str
    camera: str
    units: tuple[Unit, ...]

    @property
    def name(self) -> str:
        return safe_name(f"{self.camera}-{self.scene}")

    def to_dict(self) -> dict[str, Any]:
        return {"scene": self.scene, "camera": self.camera, "units": [u.to_dict() for u in self.units]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Group:
        return cls(scene=d["scene"], camera=d["camera"], units=tuple(Unit.from_dict(u) for u in d["units"]))


def unit_key(
    primary: InputFile,
    companion: InputFile | None,
    cfg: IngestConfig,
    *,
    calibration: InputFile | None = None,
    stereo: bool = False,
) -> str:
    """Content + place: the same bytes under another path are another input (each path gets its own row).

    The stage is the input's role, so a video and a photo never share a key; a stereo pair's key also covers its
    calibration file and the stereo parameters (which no other unit depends on).
    """
    content = f"{primary.path}@{primary.sha256}" + (f":{companion.path}@{companion.sha256}" if companion else "")
    params = cfg.output_params()
    if stereo:
        content += f"|calib:{calibration.path}@{calibration.sha256}" if calibration else "|calib:none"
        params = {**params, "stereo": asdict(cfg.stereo)}
    stage = "video" if primary.role in ("video", "zed_video") else "stereo" if stereo else "image"
    return cache_key(content, params, stage)


def group_path(kind: str, unit: Unit, group: Group) -> str:
    """Where a unit's arrays live in data.zarr: ``<kind>/<camera>/<scene>/<stem>-<key10>``."""
    stem = PurePosixPath(unit.primary.path).stem
    return f"{kind}/{group.camera}/{safe_name(group.scene)}/{safe_name(stem)}-{unit.key[:10]}"


def group_attrs(unit: Unit, group: Group, run_id: str) -> dict[str, Any]:
    """Provenance stored as the attributes of a unit's array group."""
    return {
        "camera": group.camera,
        "scene": group.scene,
        "source_path": unit.primary.path,
        "source_sha256": unit.primary.sha256,
        "cache_key": unit.key,
        "run_id": run_id,
        "piv3etl_version": __version__,
    }


def array_rows(infos: Iterable[Any], unit: Unit, run_id: str) -> list[dict[str, Any]]:
    """``arrays`` manifest rows for the ``ArrayInfo`` records a unit wrote."""
    return [
        {**asdict(info), "source_sha256": unit.primary.sha256, "cache_key": unit.key, "run_id": run_id}
        for info in infos
    ]
