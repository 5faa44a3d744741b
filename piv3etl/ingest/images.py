"""Ingest of one photo unit: a raw (developed by LibRaw) with its optional JPEG companion, or a JPEG/PNG on its
own; and the dispatch of every unit kind to its module (video, ZED recording, ZED stereo pair)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from piv3etl.config import IngestConfig
from piv3etl.decode.image import decode_image
from piv3etl.decode.raw import RawReader
from piv3etl.decode.svo2 import is_side_by_side
from piv3etl.decode.video import probe as probe_video
from piv3etl.derive.quality import flags_for, score_image
from piv3etl.errors import InputError, UnsupportedFormatError
from piv3etl.ingest.rows import image_row
from piv3etl.ingest.stereo import ingest_stereo
from piv3etl.ingest.units import IMAGE_DIMS, Group, Unit, array_rows, group_attrs, group_path, unit_key
from piv3etl.ingest.video import ingest_video
from piv3etl.ingest.zed import ingest_zed_video
from piv3etl.records import failure_row
from piv3etl.store.zarr_store import ArrayStore


def _ingest_raw(
    unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig, run_id: str
) -> dict[str, list[dict[str, Any]]]:
    """Raw (+ companion). Array writes run on a writer thread, overlapping LibRaw's development (which releases
    the GIL) and the scoring, so storage costs little wall time. Raises ``InputError`` if the raw is unusable."""
    p, c = unit.primary, unit.companion
    failures: list[dict[str, Any]] = []
    with (
        RawReader(input_root / p.path, cfg.raw) as reader,
        store.stage(group_path("images", unit, group), group_attrs(unit, group, run_id), cfg.store) as staged,
        ThreadPoolExecutor(max_workers=1, thread_name_prefix="piv3etl-writer") as writer,
    ):
        mosaic, meta = reader.mosaic, reader.meta
        assert mosaic is not None and meta is not None  # set on entering the reader
        writes = {
            "mosaic": writer.submit(
                staged.write,
                "mosaic",
                mosaic,
                kind="mosaic",
                dims=("y", "x") if mosaic.ndim == 2 else IMAGE_DIMS,
                attributes={"units": "sensor DN"},
            )
        }
        image = reader.develop()
        writes["image"] = writer.submit(
            staged.write, "image", image, kind="image", dims=IMAGE_DIMS, attributes={"units": "sRGB 8-bit"}
        )
        if cfg.raw.linear16:
            writes["linear16"] = writer.submit(
                staged.write,
                "linear16",
                reader.develop_linear(),
                kind="linear16",
                dims=IMAGE_DIMS,
                attributes={"units": "linear 16-bit"},
            )
        companion_ok = False
        if c is not None:
            try:
                jpeg = decode_image(input_root / c.path)
                writes["jpeg"] = writer.submit(
                    staged.write, "jpeg", jpeg, kind="jpeg", dims=IMAGE_DIMS, attributes={"units": "sRGB 8-bit"}
                )
                companion_ok = True
            except InputError as exc:
                failures.append(failure_row(c.path, c.sha256, "decode_image", exc, None, run_id))
        scores = score_image(
            image, cfg.quality, mosaic=mosaic if mosaic.ndim == 2 else None, white_level=meta.white_level
        )
        # The mosaic is a view of LibRaw's buffers: once it is stored they can go, freed here while the writer still
        # encodes the image rather than after it (~0.035 s for 30 MP, and ~300 MB held no longer than needed).
        writes["mosaic"].result()
        reader.close()
        arrays = {name: future.result() for name, future in writes.items()}
        staged.commit()
        develop = reader.params
    row = image_row(
        unit,
        group,
        height=image.shape[0],
        width=image.shape[1],
        scores=scores,
        flags=flags_for(scores, cfg.quality),
        arrays=arrays,
        meta=meta,
        develop=develop,
        run_id=run_id,
        tolerance_s=cfg.time_tolerance_s,
        companion_ok=companion_ok,
    )
    return {"images": [row], "arrays": array_rows(arrays.values(), unit, run_id), "failures": failures}


def _ingest_still(
    unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig, run_id: str
) -> dict[str, list[dict[str, Any]]]:
    """A JPEG or PNG on its own. Raises ``InputError`` if it cannot be decoded."""
    image = decode_image(input_root / unit.primary.path)
    if image.ndim != 3 or image.dtype != np.uint8:
        raise UnsupportedFormatError(
            f"{unit.primary.path}: {image.dtype} image of shape {image.shape}; only 8-bit "
            "RGB stills are ingested as images (16-bit/grey PNGs are depth or masks)"
        )
    scores = score_image(image, cfg.quality)
    with store.stage(group_path("images", unit, group), group_attrs(unit, group, run_id), cfg.store) as staged:
        arrays = {
            "image": staged.write("image", image, kind="image", dims=IMAGE_DIMS, attributes={"units": "sRGB 8-bit"})
        }
        staged.commit()
    row = image_row(
        unit,
        group,
        height=image.shape[0],
        width=image.shape[1],
        scores=scores,
        flags=flags_for(scores, cfg.quality),
        arrays=arrays,
        meta=None,
        develop=None,
        run_id=run_id,
        tolerance_s=cfg.time_tolerance_s,
        companion_ok=False,
    )
    return {"images": [row], "arrays": array_rows(arrays.values(), unit, run_id), "failures": []}


def _side_by_side(path: Path) -> bool:
    try:
        info = probe_video(path)
    except InputError:
        return False  # the plain video path reports the problem
    return is_side_by_side(info.width, info.height)


def ingest_unit(
    unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig, run_id: str
) -> dict[str, list[dict[str, Any]]]:
    """Decode, score and store one unit. Input problems become failure rows; store IO errors propagate."""
    p, c = unit.primary, unit.companion
    if p.role == "zed_video" or (p.role == "video" and unit.stereo and _side_by_side(input_root / p.path)):
        return ingest_zed_video(unit, group, input_root, store, cfg, run_id)
    if p.role == "video":
        return ingest_video(unit, group, input_root, store, cfg, run_id)
    if unit.stereo:
        return ingest_stereo(unit, group, input_root, store, cfg, run_id, ingest_single=ingest_unit)
    if p.role != "raw":
        try:
            return _ingest_still(unit, group, input_root, store, cfg, run_id)
        except InputError as exc:
            return {
                "images": [],
                "arrays": [],
                "failures": [failure_row(p.path, p.sha256, "decode_image", exc, unit.key, run_id)],
            }
    try:
        return _ingest_raw(unit, group, input_root, store, cfg, run_id)
    except InputError as exc:
        failed = failure_row(p.path, p.sha256, "decode_raw", exc, unit.key, run_id)
    if c is None:
        return {"images": [], "arrays": [], "failures": [failed]}
    # Lose nothing: the companion JPEG still becomes an image of its own.
    alone = Unit(c, None, unit_key(c, None, cfg), unit.time_txt_time)
    rows = ingest_unit(alone, group, input_root, store, cfg, run_id)
    rows["failures"].insert(0, failed)
    return rows
