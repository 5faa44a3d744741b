"""Pixel-aligned patch pairs from registered views, generated on the fly (a window read + one warp per patch; see
``bench/register.py`` for its cost), for image enhancement and super-resolution.

- ``mode="enhance"``: both patches P × P in the ``to`` camera's frame scaled to the lower of the two resolutions
  (e.g. P20 → Canon: the Canon downscaled to the P20's pixel density; low = P20 warped, high = Canon resized).
- ``mode="sr"``: high = the ``to`` camera at native resolution (P × P); low = the ``from`` camera warped into the
  ``to`` frame at 1/r of it ((P/r) × (P/r)), r = round(scale) ≥ 2 (e.g. ZED → Canon: r = 3).

Patches lie wholly inside the warped footprint and, with ``exclude_parallax``, outside regions where dense flow
after warping still moves more than ``register.parallax_px`` (near objects seen from two positions: a homography
cannot align them). With ``colour_normalise``, the low patch's channels are mapped by a per-pair gain and offset
(matching each channel's mean and standard deviation over the overlap to the high image's); the values are in
each item's metadata and in ``pairs.csv``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from piv3etl.config import RegisterConfig
from piv3etl.errors import ConfigError, NoPatchPairsError
from piv3etl.register.homography import residual_flow_px
from piv3etl.store.location import as_location
from piv3etl.store.manifest import Manifests, require_store
from piv3etl.store.tiles import ByteCache, TiledArray
from piv3etl.store.zarr_store import ArrayStore, read_window

STATUS_RANK = {"ok": 2, "weak": 1, "failed": 0}


@dataclass(frozen=True)
class PairGeometry:
    row: dict[str, Any]
    H: np.ndarray  # from pixels → to pixels
    frame_scale: float  # common frame = to frame × this
    low_factor: int  # sr: low patch = P / low_factor
    origins: tuple[tuple[int, int], ...]  # (y, x) of patches in the common frame
    colour: tuple[tuple[float, float], ...] | None = None  # per channel (gain, offset) applied to low patches


def registrations(
    store_root: str | os.PathLike[str],
    camera_from: str,
    camera_to: str,
    min_status: str = "ok",
    version: int | None = None,
) -> list[dict[str, Any]]:
    """Registration rows of a camera pair at or above ``min_status``, at the table's Delta ``version`` (default:
    current). The table holds one live row per pair: a re-registration replaced the older row."""
    rows = Manifests(require_store(store_root) / "manifests").read("registration", version=version).to_pylist()
    floor = STATUS_RANK[min_status]
    return sorted(
        (
            r
            for r in rows
            if r["camera_from"] == camera_from
            and r["camera_to"] == camera_to
            and r["homography"] is not None
            and STATUS_RANK[r["status"]] >= floor
        ),
        key=lambda r: (r["scene"], r["index"]),
    )


def warp_patch(arr: Any, frame: int | None, M: np.ndarray, size: int, shape: tuple[int, int]) -> np.ndarray:
    """The size × size output of source pixels mapped by M (source → patch), reading only the window needed
    (``arr``: a zarr array, or a ``TiledArray``, which reads only the tiles of that window)."""
    corners = np.array([[0, 0], [size, 0], [size, size], [0, size]], np.float64).reshape(-1, 1, 2)
    src = cv2.perspectiveTransform(corners, np.linalg.inv(M))[:, 0]
    x0, y0 = np.floor(src.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(src.max(axis=0)).astype(int) + 3
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, shape[1]), min(y1, shape[0])
    box = (y0, y1, x0, x1)
    window = arr.read(frame, box) if isinstance(arr, TiledArray) else read_window(arr, frame, box)
    shift = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1.0]])
    return cv2.warpPerspective(
        window,
        M @ shift,
        (size, size),
        flags=cv2.INTER_AREA if np.linalg.det(M[:2, :2]) < 1 else cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


def _largest_square(valid: np.ndarray) -> int:
    """The side of the largest axis-aligned square wholly inside ``valid`` (up to one pixel: a centred square)."""
    padded = np.pad(valid.astype(np.uint8), 1)  # outside the frame is invalid
    half = cv2.distanceTransform(padded, cv2.DIST_C, 3).max()  # chessboard distance to the nearest invalid pixel
    return max(0, int(2 * half - 1))


def _valid_origins(valid: np.ndarray, size: int, stride: int) -> list[tuple[int, int]]:
    """Top-left corners (stride grid) of size × size windows lying wholly inside ``valid``."""
    integral = cv2.integral(valid.astype(np.uint8))
    out = []
    for y in range(0, valid.shape[0] - size + 1, stride):
        for x in range(0, valid.shape[1] - size + 1, stride):
            if (
                integral[y + size, x + size] - integral[y, x + size] - integral[y + size, x] + integral[y, x]
                == size * size
            ):
                out.append((y, x))
    return out


class PatchPairs(Dataset[Any]):
    """(low, high, metadata) patch pairs of registered ``camera_from`` → ``camera_to`` views (see module doc).

    low/high are (3, h, w) float tensors in [0, 1]. Safe with multi-worker DataLoaders (arrays opened per worker).
    """

    def __init__(
        self,
        store_root: str | os.PathLike[str],
        camera_from: str,
        camera_to: str,
        *,
        patch: int = 256,
        stride: int | None = None,
        mode: str = "enhance",
        min_status: str = "ok",
        exclude_parallax: bool = True,
        colour_normalise: bool = False,
        cfg: RegisterConfig | None = None,
    ):
        if mode not in ("enhance", "sr"):
            raise ConfigError(f"mode must be enhance or sr, got {mode!r}")
        self.root, self.patch, self.mode, self.colour_normalise = as_location(store_root), patch, mode, colour_normalise
        self.stride = stride or patch
        self.cfg = cfg or RegisterConfig()
        self._store: ArrayStore | None = None
        self._pid: int | None = None
        self._arrays: dict[str, TiledArray] = {}
        self._cache: ByteCache | None = None
        # Lineage: the manifest state these pairs come from (every table's Delta version when the set was made).
        self.manifest_versions = Manifests(require_store(store_root) / "manifests").versions()
        self.pairs: list[PairGeometry] = []
        # For the empty-set error: the largest patch side any view's valid overlap holds, and the largest stride
        # whose grid of origins puts a patch of this size inside one.
        self._largest_fit, self._stride_fit = 0, 0
        rows = registrations(
            store_root, camera_from, camera_to, min_status, version=self.manifest_versions.get("registration")
        )
        for row in rows:
            geometry = self._geometry(row, exclude_parallax)
            if geometry is not None:
                self.pairs.append(geometry)
        self.index = [(p, k) for p, g in enumerate(self.pairs) for k in range(len(g.origins))]
        if not self.index:
            raise NoPatchPairsError(self._why_empty(camera_from, camera_to, min_status, len(rows)))

    def _why_empty(self, camera_from: str, camera_to: str, min_status: str, registered: int) -> str:
        pair = f"{camera_from} → {camera_to}"
        if not registered:
            weaker = "" if min_status == "weak" else ', or include weaker ones (min_status="weak", --min-status weak)'
            return (
                f"{pair}: no registration at status {min_status} or better in {self.root}; register the pair "
                f"first (piv3etl register STORE --pair {camera_from}:{camera_to}){weaker}"
            )
        where = f"{pair}: {registered} registered view(s) at status {min_status} or better, but"
        if self._stride_fit:
            return (
                f"{where} no {self.patch}-px patch on the grid of stride {self.stride} lies wholly inside their "
                f"valid overlaps; a stride of {self._stride_fit} px finds some (stride={self._stride_fit}, "
                f"--stride {self._stride_fit})"
            )
        fits = self._largest_fit // 16 * 16  # a round size the views hold
        advice = f"a patch of {fits} px or smaller (patch={fits}, --patch {fits})" if fits >= 16 else "other views"
        return (
            f"{where} no {self.patch}-px patch fits inside any of their valid overlaps (the largest that fits: "
            f"{self._largest_fit} px); choose {advice}"
        )

    def _note_misfit(self, valid: np.ndarray) -> None:
        self._largest_fit = max(self._largest_fit, _largest_square(valid))
        stride = self.stride // 2
        while stride >= 8 and self._largest_fit >= self.patch and stride > self._stride_fit:
            if _valid_origins(valid, self.patch, stride):
                self._stride_fit = stride
                break
            stride //= 2

    @property
    def store(self) -> ArrayStore:
        if self._store is None or self._pid != os.getpid():
            self._store, self._pid, self._arrays = ArrayStore(self.root), os.getpid(), {}
            self._cache = ByteCache(256 << 20)
        return self._store

    def _array(self, path: str) -> TiledArray:
        """``path`` opened once per process (a DataLoader worker), read through ``TiledArray``."""
        store = self.store
        if path not in self._arrays:
            zstore = store.zarr_store(read_only=True)
            self._arrays[path] = TiledArray(store.open_array(path), zstore, path, self._cache)
        return self._arrays[path]

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_store": None, "_arrays": {}, "_cache": None}  # reopened in each worker

    def _geometry(self, row: dict[str, Any], exclude_parallax: bool) -> PairGeometry | None:
        H = np.asarray(row["homography"], np.float64).reshape(3, 3)
        scale = row["scale"] or 1.0
        if self.mode == "enhance":
            frame_scale, low = min(1.0, 1.0 / scale), 1
        else:
            low = int(round(scale))
            if low < 2:
                raise ConfigError(
                    f"{row['camera_from']} → {row['camera_to']} has scale {scale:.2f}: super-resolution "
                    "needs the to camera at ≥ 2× the from camera's pixel density"
                )
            frame_scale = 1.0
            if self.patch % low:
                raise ConfigError(f"patch {self.patch} is not a multiple of the scale factor {low}")
        S = np.diag([frame_scale, frame_scale, 1.0])
        w, h = round(row["width_to"] * frame_scale), round(row["height_to"] * frame_scale)
        ones = np.full((row["height_from"], row["width_from"]), 255, np.uint8)
        valid = cv2.warpPerspective(ones, S @ H, (w, h), flags=cv2.INTER_NEAREST) == 255
        parallax = exclude_parallax and row["parallax_fraction"]
        images = self._whole_images(row) if parallax or self.colour_normalise else None  # read once for both
        if parallax and images is not None:
            valid &= ~self._parallax(*images, S @ H, (h, w))
        origins = _valid_origins(valid, self.patch, self.stride)
        if not origins:
            self._note_misfit(valid)
            return None
        colour = self._colour(*images, S @ H, (h, w), valid) if self.colour_normalise and images is not None else None
        return PairGeometry(row, H, frame_scale, low, tuple(origins), colour)

    @staticmethod
    def _colour(
        a: np.ndarray, b: np.ndarray, M: np.ndarray, shape: tuple[int, int], valid: np.ndarray
    ) -> tuple[tuple[float, float], ...]:
        """Per-channel (gain, offset) taking the warped from image's mean and std over the overlap to the to's."""
        warped = cv2.warpPerspective(a, M, shape[::-1]).astype(np.float64)
        target = cv2.resize(b, shape[::-1], interpolation=cv2.INTER_AREA).astype(np.float64)
        inside = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        out = []
        for c in range(3):
            x, y = warped[..., c][inside], target[..., c][inside]
            gain = float(y.std() / x.std()) if x.std() > 0 else 1.0
            out.append((gain, float(y.mean() - gain * x.mean())))
        return tuple(out)

    def _whole_images(self, row: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        return (
            read_window(self.store.open_array(row["array_from"]), row["frame_from"]),
            read_window(self.store.open_array(row["array_to"]), row["frame_to"]),
        )

    def _parallax(self, a: np.ndarray, b: np.ndarray, M: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Pixels of the common frame where residual flow after warping exceeds parallax_px (dilated a little)."""
        grey_a = cv2.warpPerspective(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), M, shape[::-1])
        grey_b = cv2.resize(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), shape[::-1], interpolation=cv2.INTER_AREA)
        bad = (residual_flow_px(grey_a, grey_b) > self.cfg.parallax_px).astype(np.uint8)  # common-frame pixels
        return cv2.dilate(bad, np.ones((9, 9), np.uint8)) > 0

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        p, k = self.index[i]
        g = self.pairs[p]
        y, x = g.origins[k]
        row = g.row
        P = self.patch
        to_patch = np.array([[g.frame_scale, 0, -x], [0, g.frame_scale, -y], [0, 0, 1.0]])  # to px → patch px
        arr_f, arr_t = self._array(row["array_from"]), self._array(row["array_to"])
        high = warp_patch(arr_t, row["frame_to"], to_patch, P, (row["height_to"], row["width_to"]))
        if self.mode == "enhance":
            low = warp_patch(arr_f, row["frame_from"], to_patch @ g.H, P, (row["height_from"], row["width_from"]))
        else:
            down = np.diag([1 / g.low_factor, 1 / g.low_factor, 1.0])
            low = warp_patch(
                arr_f,
                row["frame_from"],
                down @ to_patch @ g.H,
                P // g.low_factor,
                (row["height_from"], row["width_from"]),
            )
        if g.colour is not None:
            gains, offsets = np.array([c[0] for c in g.colour]), np.array([c[1] for c in g.colour])
            low = np.clip(np.rint(low * gains + offsets), 0, 255).astype(np.uint8)
        meta = {
            "scene": row["scene"],
            "index": row["index"],
            "media": row["media"],
            "camera_from": row["camera_from"],
            "camera_to": row["camera_to"],
            "y": y,
            "x": x,
            "status": row["status"],
            "photometric": row["photometric"],
            "frame_scale": g.frame_scale,
        }
        if g.colour is not None:  # (gain, offset) per channel; absent without normalisation (collates cleanly)
            meta["colour"] = [list(c) for c in g.colour]

        def tensor(img: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0

        return tensor(low), tensor(high), meta


def export_pairs(
    dataset: PatchPairs, out: str | os.PathLike[str], *, progress: Callable[[int, int], None] | None = None
) -> int:
    """Write every pair as ``low/NNNNNN.png`` + ``high/NNNNNN.png`` and ``pairs.csv``; existing files are kept
    (a rerun writes only what is missing). Returns the number of pairs; ``progress(done, total)`` after each."""
    import csv

    out = Path(out)
    (out / "low").mkdir(parents=True, exist_ok=True)
    (out / "high").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(len(dataset)):
        name = f"{i:06d}.png"
        low_path, high_path = out / "low" / name, out / "high" / name
        p, k = dataset.index[i]
        g = dataset.pairs[p]
        y, x = g.origins[k]
        rows.append(
            {
                "pair": name,
                "scene": g.row["scene"],
                "index": g.row["index"],
                "media": g.row["media"],
                "camera_from": g.row["camera_from"],
                "camera_to": g.row["camera_to"],
                "y": y,
                "x": x,
                "frame_scale": g.frame_scale,
                "status": g.row["status"],
                "photometric": g.row["photometric"],
                "colour_gain_offset": json.dumps(g.colour) if g.colour else "",
            }
        )
        if progress is not None:
            progress(i, len(dataset))
        if low_path.exists() and high_path.exists():
            continue
        low, high, _ = dataset[i]
        for path, img in ((low_path, low), (high_path, high)):
            rgb = (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            tmp = path.with_name(f".{path.name}.tmp.png")
            cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            os.replace(tmp, path)
    with open(out / "pairs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["pair"])
        writer.writeheader()
        writer.writerows(rows)
    (out / "lineage.json").write_text(
        json.dumps({"store": dataset.root.url, "manifest_versions": dataset.manifest_versions}, indent=2)
    )
    return len(rows)
