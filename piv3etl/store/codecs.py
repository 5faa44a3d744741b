"""A per-chunk JPEG-XL image codec for Zarr v3 (``piv3etl.jpegxl``), for 8-bit RGB frames and photos.

Registered with zarr through the ``zarr.codecs`` entry point in ``pyproject.toml``, so plain
``zarr.open_array`` decodes these arrays wherever piv3etl is installed — no piv3etl import needed.

``distance`` is JPEG-XL's Butteraugli target: 1.0 is "visually lossless" (the JPEG-XL reference's own default),
0 is mathematically lossless (JPEG-XL's modular mode, the store's default at effort 1: 0.69× the bytes of a PNG per
frame on real footage where Zstandard 1 takes 1.73×, but ~7× slower to decode; bench/frame_codecs.py). Chunks are
single images: shape (1, …, 1, H, W, C), C in 1, 3, 4.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

import numpy as np
from zarr.abc.codec import ArrayBytesCodec
from zarr.core.array_spec import ArraySpec
from zarr.core.buffer import Buffer, NDBuffer
from zarr.core.common import parse_named_configuration

CODEC_NAME = "piv3etl.jpegxl"


def _imagecodecs() -> Any:
    try:
        import imagecodecs
    except ImportError as exc:  # a broken environment: say which package is missing
        raise ImportError(
            "the piv3etl.jpegxl codec needs imagecodecs, a dependency of piv3etl: reinstall piv3etl in this environment"
        ) from exc
    return imagecodecs


@dataclass(frozen=True)
class JpegXLCodec(ArrayBytesCodec):
    """Array → JPEG-XL bytes, one image per chunk."""

    distance: float = 1.0
    effort: int = 3
    is_fixed_size = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.distance <= 25.0:
            raise ValueError(
                f"{CODEC_NAME}: distance={self.distance} outside 0–25 (0 = lossless, 1 = visually lossless)"
            )
        if not 1 <= self.effort <= 9:
            raise ValueError(f"{CODEC_NAME}: effort={self.effort} outside 1–9")

    @property
    def lossless(self) -> bool:
        return self.distance == 0.0

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JpegXLCodec:
        _, config = parse_named_configuration(data, CODEC_NAME, require_configuration=False)
        settings: dict[str, Any] = dict(config or {})
        return cls(
            distance=float(settings.get("distance", cls.distance)), effort=int(settings.get("effort", cls.effort))
        )

    def to_dict(self) -> dict[str, Any]:
        return {"name": CODEC_NAME, "configuration": {"distance": self.distance, "effort": self.effort}}

    def validate(self, *, shape: tuple[int, ...], dtype: Any, chunk_grid: Any) -> None:
        if dtype.to_native_dtype() != np.uint8:
            raise ValueError(f"{CODEC_NAME} stores 8-bit images; this array is {dtype}")
        if len(shape) < 3 or shape[-1] not in (1, 3, 4):
            raise ValueError(f"{CODEC_NAME} needs (…, H, W, C) arrays with C in 1, 3, 4; got shape {shape}")

    def _image_shape(self, spec: ArraySpec) -> tuple[int, int, int]:
        lead = spec.shape[:-3]
        if any(n != 1 for n in lead):
            raise ValueError(f"{CODEC_NAME}: a chunk must hold one image, got chunk shape {spec.shape}")
        h, w, c = spec.shape[-3:]
        return h, w, c

    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer | None:
        h, w, c = self._image_shape(chunk_spec)
        image = np.ascontiguousarray(chunk_array.as_numpy_array().reshape(h, w, c))
        if self.lossless:
            data = _imagecodecs().jpegxl_encode(image, lossless=True, effort=self.effort, numthreads=1)
        else:
            data = _imagecodecs().jpegxl_encode(image, distance=self.distance, effort=self.effort, numthreads=1)
        return chunk_spec.prototype.buffer.from_bytes(data)

    def _decode_sync(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        h, w, c = self._image_shape(chunk_spec)
        image = _imagecodecs().jpegxl_decode(chunk_bytes.to_bytes(), numthreads=1)
        return chunk_spec.prototype.nd_buffer.from_numpy_array(np.asarray(image, np.uint8).reshape(chunk_spec.shape))

    # In threads, as zarr's own codecs do: the chunks of a shard then encode in parallel (libjxl releases the GIL).
    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer | None:
        return await asyncio.to_thread(self._encode_sync, chunk_array, chunk_spec)

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        return await asyncio.to_thread(self._decode_sync, chunk_bytes, chunk_spec)

    def compute_encoded_size(self, input_byte_length: int, chunk_spec: ArraySpec) -> int:
        raise NotImplementedError  # variable size
