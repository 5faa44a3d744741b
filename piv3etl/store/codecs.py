"""A per-chunk JPEG-XL image codec for Zarr v3 (``piv3etl.jpegxl``), for 8-bit RGB frames and photos.

Registered with zarr through the ``zarr.codecs`` entry point in ``pyproject.toml``, so plain
``zarr.open_array`` decodes these arrays wherever piv3etl is installed — no piv3etl import needed.

``distance`` is JPEG-XL's Butteraugli target: 1.0 is "visually lossless" (the JPEG-XL reference's own default),
0 is mathematically lossless (JPEG-XL's modular mode, the store's default at effort 1: 0.69× the bytes of a PNG per
frame on real footage where Zstandard 1 takes 1.73×, but ~7× slower to decode; bench/frame_codecs.py). Chunks are
single images: shape (1, …, 1, H, W, C), C in 1, 3, 4.

Two builds of libjxl do the work. Lossless chunks are encoded by the libjxl 0.12 that pillow-jxl-plugin bundles;
everything else, and every decode, goes through imagecodecs. imagecodecs' libjxl (0.11.2 in the wheel this
project installs) writes wrong bits now and then at effort 1: its fast-lossless bit writer mishandles a full
64-bit word (upstream libjxl issue 4026, fixed by PR 4027 in 0.12.0, never backported to 0.11). On x86 CPUs that
take its AVX2 path, a few chunks in a hundred of some content decode to other values, or not at all
(tests/store/test_codecs.py makes such chunks). The bitstream is the same otherwise: both builds write identical
bytes for every chunk the bug leaves alone, so stores written before this change read as they did.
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


# The channel counts this codec stores, with Pillow's image mode for each.
_MODES = {1: "L", 3: "RGB", 4: "RGBA"}


def _imagecodecs() -> Any:
    try:
        import imagecodecs
    except ImportError as exc:  # a broken environment: say which package is missing
        raise ImportError(
            "the piv3etl.jpegxl codec needs imagecodecs, a dependency of piv3etl: reinstall piv3etl in this environment"
        ) from exc
    return imagecodecs


def _pillow_jxl() -> Any:
    try:
        import pillow_jxl
    except ImportError as exc:
        raise ImportError(
            "the piv3etl.jpegxl codec encodes lossless chunks with pillow-jxl-plugin, a dependency of piv3etl: "
            "reinstall piv3etl in this environment"
        ) from exc
    return pillow_jxl


def encode_lossless(image: np.ndarray, effort: int) -> bytes:
    """Mathematically lossless JPEG-XL of one (H, W, C) uint8 image, C in 1, 3, 4, on the calling thread only.

    Through libjxl 0.12 (see the module docstring for why not imagecodecs'). ``num_threads=0`` keeps libjxl off
    its own thread pool: a chunk is one thread's work, and zarr encodes the chunks of a shard in parallel.
    """
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in _MODES:
        raise ValueError(
            f"{CODEC_NAME}: a lossless encode takes (H, W, C) uint8 with C in 1, 3, 4; got {image.shape} {image.dtype}"
        )
    h, w, c = image.shape
    encoder = _pillow_jxl().Encoder(mode=_MODES[c], lossless=True, quality=100, effort=effort, num_threads=0)
    data: bytes = encoder(image.tobytes(), w, h, jpeg_encode=False)  # tobytes: C order, whatever the strides
    return data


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
        if len(shape) < 3 or shape[-1] not in _MODES:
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
            data = encode_lossless(image, self.effort)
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
