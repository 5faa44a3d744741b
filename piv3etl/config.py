"""All tunable parameters, as frozen dataclasses with their defaults in exactly one place.

A run records the fully resolved config (``IngestConfig.to_dict()``) in the ``runs`` table, and cache keys are derived
from the parts of it that change outputs (``output_params()``), so changing one parameter recomputes only what
depends on it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, TypeVar

from piv3etl.errors import ConfigError

DEMOSAIC_ALGORITHMS = ("LINEAR", "VNG", "PPG", "AHD", "DCB", "DHT", "AAHD")
OUTPUT_COLORS = ("raw", "sRGB", "Adobe", "Wide", "ProPhoto", "XYZ", "ACES", "P3D65", "Rec2020")


@dataclass(frozen=True)
class RawConfig:
    """How LibRaw (via rawpy) develops a raw. Every field is recorded per image row."""

    demosaic: str = "AHD"
    use_camera_wb: bool = True
    output_color: str = "sRGB"
    # sRGB transfer curve (power 2.4, toe slope 12.92) rather than LibRaw's BT.709 default.
    gamma: tuple[float, float] = (2.4, 12.92)
    # Auto-brightening rescales each image by its own histogram; off keeps exposure comparable across shots.
    no_auto_bright: bool = True
    bright: float = 1.0
    # Also store linear 16-bit RGB (a second LibRaw pass with gamma 1).
    linear16: bool = False
    # Headers claiming more pixels than this are rejected as corrupt before LibRaw allocates anything.
    max_megapixels: float = 250.0

    def __post_init__(self) -> None:
        if self.demosaic not in DEMOSAIC_ALGORITHMS:
            raise ConfigError(f"raw.demosaic={self.demosaic!r}: choose one of {', '.join(DEMOSAIC_ALGORITHMS)}")
        if self.output_color not in OUTPUT_COLORS:
            raise ConfigError(f"raw.output_color={self.output_color!r}: choose one of {', '.join(OUTPUT_COLORS)}")
        if self.max_megapixels <= 0:
            raise ConfigError("raw.max_megapixels must be positive")


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the per-image quality flags (see ``piv3etl.derive.quality``)."""

    # Scores are computed on a copy resized to this long side, so they do not depend on sensor resolution.
    analysis_long_side: int = 512
    # Variance of the Laplacian (8-bit grey scale, at analysis size) below this → "blur".
    blur_threshold: float = 60.0
    # Fraction of clipped pixels above this → "saturated". Raw: mosaic ≥ clip_raw_fraction·white level.
    saturated_threshold: float = 0.10
    clip_raw_fraction: float = 0.98
    clip_level_8bit: int = 250
    # Distance of the mean chroma (CIELAB a*, b*) from neutral above this → "color_cast".
    color_cast_threshold: float = 20.0
    # Mean luminance (0–1) below this → "underexposed".
    underexposed_threshold: float = 0.012


@dataclass(frozen=True)
class StoreConfig:
    """Chunking and compression of the arrays in data.zarr."""

    # Chunks of 512×512 px serve 256–512 px training crops with at most 4 chunk reads.
    chunk_px: int = 512
    # Images larger than one chunk are sharded: one shard (file) per image, chunks indexed inside it.
    shard_images: bool = True
    # Tiles of video frames, depth and confidence (a shard holds many frames): ~256 px, cut to divide the frame
    # (216×240 at 1080p, 240×256 at 4K). A random 256² training crop then decodes ~4.5 tiles, 3.6× its pixels,
    # where ~512 px tiles (360×480) decode ~4, 10.5× them: 1.5-2.2× faster crops at the same bytes, whole frames
    # about as fast (`python bench/loader.py`). Not part of the cache key: tiling does not change a value.
    frame_tile_px: int = 256
    # fsync arrays before they become visible, so a power loss cannot leave a committed array with unflushed data.
    fsync: bool = True
    # On a local disk, write objects of 1 MiB or more with O_DIRECT: the page cache's copy of them cost 0.15-0.19 s
    # of CPU per photo here, O_DIRECT 0.005-0.007 s (`python bench/store_writes.py`). Off: what was just written
    # stays in the page cache for a reader on the same machine. Either way the same bytes (piv3etl.store.direct_io).
    direct_writes: bool = True
    codec: str = "zstd"
    # Level 1 takes 0.54–0.77× level 3's CPU at 98 % of its ratio on raw mosaics; bit-shuffle helps 10–14-bit
    # data in uint16 and hurts 8-bit RGB ("auto" picks per dtype). "lz4" takes under half of the mosaic's CPU for
    # 3–9 % more bytes: the bytes are paid for as long as they are kept, the CPU once, so zstd stays the default
    # (`python bench/raw_codecs.py`).
    clevel: int = 1
    shuffle: str = "auto"
    # 8-bit RGB images and video frames: "jpegxl" (per-chunk JPEG-XL, read back by plain zarr through our registered
    # codec) or "blosc" (the lossless codec above). Mosaics and linear16 always stay lossless. The default, JPEG-XL
    # lossless at effort 1, stores 0.69x the bytes of a PNG per frame on the corpus's camera clips, where Zstandard 1
    # stores 1.73x, and encodes ~10x faster than PNG (bench/frame_codecs.py); it decodes ~7x slower than Zstandard.
    rgb_codec: str = "jpegxl"
    # JPEG-XL Butteraugli distance: 0 lossless (the default), 1.0 visually lossless; effort 1 (fast) … 9 (small).
    jpegxl_distance: float = 0.0
    jpegxl_effort: int = 1

    def __post_init__(self) -> None:
        if self.chunk_px < 64 or self.chunk_px % 2:
            raise ConfigError(f"store.chunk_px={self.chunk_px}: use an even number ≥ 64 (keeps the CFA phase)")
        if self.frame_tile_px < 64 or self.frame_tile_px % 2:
            raise ConfigError(f"store.frame_tile_px={self.frame_tile_px}: use an even number ≥ 64")
        if self.codec not in ("zstd", "lz4", "zlib", "blosclz"):
            raise ConfigError(f"store.codec={self.codec!r}: choose zstd, lz4, zlib or blosclz")
        if self.shuffle not in ("auto", "bitshuffle", "shuffle", "noshuffle"):
            raise ConfigError(f"store.shuffle={self.shuffle!r}: choose auto, bitshuffle, shuffle or noshuffle")
        if not 0 <= self.clevel <= 9:
            raise ConfigError(f"store.clevel={self.clevel}: use 0–9")
        if self.rgb_codec not in ("blosc", "jpegxl"):
            raise ConfigError(f"store.rgb_codec={self.rgb_codec!r}: choose blosc or jpegxl")
        if not 0 <= self.jpegxl_distance <= 25 or not 1 <= self.jpegxl_effort <= 9:
            raise ConfigError(
                "store.jpegxl_distance must be 0–25 (1 = visually lossless, 0 = lossless) and store.jpegxl_effort 1–9"
            )

    @property
    def rgb_lossless(self) -> bool:
        return self.rgb_codec == "blosc" or self.jpegxl_distance == 0

    def keyed_params(self) -> dict[str, Any]:
        """The settings that enter a unit's cache key (and so its array paths).

        How a lossless codec encodes a chunk does not change what it decodes to, so those settings enter the key at
        fixed values: the values they had when the key was defined. A store then keeps its keys and paths when the
        codec changes (as the default did, from Zstandard to lossless JPEG-XL), a rerun re-encodes nothing, and
        each array's own codec is in the ``arrays`` table. A lossy RGB codec changes values: it enters as set.
        """
        # How the bytes reach the disk is not what they are.
        settings = {
            k: v for k, v in dataclasses.asdict(self).items() if k not in ("fsync", "direct_writes", "frame_tile_px")
        }
        settings.update(codec="zstd", clevel=1, shuffle="auto")
        if self.rgb_lossless:
            settings.update(rgb_codec="blosc", jpegxl_distance=1.0, jpegxl_effort=3)
        return settings


@dataclass(frozen=True)
class VideoConfig:
    """How MOV/MP4 videos are decoded and stored (``piv3etl.decode.video``)."""

    # Downscale so the long side is at most this many pixels (None: native resolution).
    max_side: int | None = None
    # Resize every frame by this factor (e.g. 0.5: 4K → 1080p); max_side still caps the result.
    scale: float | None = None
    # Frames per shard: as many as fit in this many MiB (uncompressed), at most ``max_frames_per_shard``.
    shard_mib: int = 64
    max_frames_per_shard: int = 30
    # A decoder that produces nothing for this long is stopped (and its file recorded as damaged).
    stall_timeout_s: float = 60.0
    # ffmpeg decoder threads; 0: one thread up to 1920×1080 (it decodes H.264 at ~135 fps here, and frame
    # threading costs ~25 % more CPU that ingest needs for compression), ffmpeg's own choice above.
    decoder_threads: int = 0

    def threads_for(self, width: int, height: int) -> int | None:
        if self.decoder_threads:
            return self.decoder_threads
        return 1 if width * height <= 1920 * 1088 else None

    def __post_init__(self) -> None:
        if self.max_side is not None and self.max_side < 16:
            raise ConfigError(f"video.max_side={self.max_side}: use ≥ 16 or null")
        if self.scale is not None and not 0.01 <= self.scale <= 1.0:
            raise ConfigError(f"video.scale={self.scale}: use 0.01–1 (downscaling only) or null")
        if self.shard_mib < 1 or self.max_frames_per_shard < 1:
            raise ConfigError("video.shard_mib and video.max_frames_per_shard must be ≥ 1")

    def frames_per_shard(self, frame_bytes: int) -> int:
        return max(1, min(self.max_frames_per_shard, (self.shard_mib << 20) // max(1, frame_bytes)))


SGBM_MODES = ("sgbm", "sgbm3way", "hh", "hh4")


@dataclass(frozen=True)
class StereoConfig:
    """Semi-global matching and depth range of the ZED stereo pairs (``piv3etl.derive.stereo``)."""

    block_size: int = 5
    # None: enough disparities for min_depth_mm at the rectified focal length and baseline (multiple of 16).
    num_disparities: int | None = None
    max_num_disparities: int = 320
    # P1/P2 follow OpenCV's advice, 8·3·b² and 32·3·b² (b = block size, 3 channels).
    p1_factor: int = 8
    p2_factor: int = 32
    uniqueness_ratio: int = 10
    disp12_max_diff: int = 1
    speckle_window_size: int = 100
    speckle_range: int = 2
    # "sgbm" (5 paths) matches bare OpenCV SGBM; "sgbm3way" is ~3× faster and, on the nine Middlebury pairs of
    # the corpus, better on 7 and up to 12 % worse (bad-2.0) on 2.
    mode: str = "sgbm"
    # Depth outside [min, max] is invalid (0): the ZED's own range, 0.5–20 m.
    min_depth_mm: float = 500.0
    max_depth_mm: float = 20000.0
    # Left/right disparities further apart than this (px) → "occluded" (with right_depth = "match").
    lr_max_diff_px: float = 1.0
    # ZED PNG pairs as the vendor exports them are already rectified; False: undistort and rectify first.
    inputs_rectified: bool = True
    # ZED recordings: also compute left depth and confidence for every frame (needs a calibration; SGBM costs
    # ~1.5 s per FHD frame on 2 cores).
    video_depth: bool = True
    # Right-view depth: "warp" the left disparity (one SGBM per pair) or "match" with the right view as
    # reference (a second SGBM: twice the time; also covers what only the right camera sees).
    right_depth: str = "warp"

    def __post_init__(self) -> None:
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ConfigError(f"stereo.block_size={self.block_size}: use an odd number ≥ 1")
        if self.num_disparities is not None and (self.num_disparities < 16 or self.num_disparities % 16):
            raise ConfigError(f"stereo.num_disparities={self.num_disparities}: use a multiple of 16 or null")
        if self.right_depth not in ("warp", "match"):
            raise ConfigError(f"stereo.right_depth={self.right_depth!r}: choose warp or match")
        if self.mode not in SGBM_MODES:
            raise ConfigError(f"stereo.mode={self.mode!r}: choose {', '.join(SGBM_MODES)}")
        if not 0 < self.min_depth_mm < self.max_depth_mm <= 65535:
            raise ConfigError("stereo: need 0 < min_depth_mm < max_depth_mm ≤ 65535 (uint16 millimetres)")


CAMERA_ORDER = ("canon", "p20", "zed", "unknown")


@dataclass(frozen=True)
class AlignConfig:
    """Start alignment and trimming of the videos of one set (``piv3etl.ingest.alignment``)."""

    # The first of these cameras present in a set is its reference (offset 0).
    reference_cameras: tuple[str, ...] = CAMERA_ORDER
    # Frame rate of the common grid that numbers aligned frames; None: the reference video's own rate.
    grid_fps: float | None = None
    # Offsets searched: ±0.75 s covers the rig's ~0.5 s trigger jitter (15 frames) with margin.
    max_offset_s: float = 0.75
    # Estimates below this confidence are flagged and not used (motion: peak correlation; audio: peak sharpness).
    min_confidence: float = 0.5
    # Audio and motion estimates further apart than this many grid frames → "methods_disagree", not used.
    max_disagreement_frames: float = 1.5
    # Clip-length limits of the original dataset: shorter common overlaps are flagged "too_short" and get no
    # aligned_index; longer ones are trimmed to max_clip_s. None switches a limit off (short samples).
    min_clip_s: float | None = 25.0
    max_clip_s: float | None = 50.0
    # Hand-set offsets, seconds: {"set01": {"p20": 0.233}} (t_reference = t_camera + offset). They replace the
    # estimate for that camera, as the original workflow's on-screen-timer alignment did.
    offsets: dict[str, dict[str, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.reference_cameras) - set(CAMERA_ORDER))
        if unknown:
            raise ConfigError(f"align.reference_cameras: unknown camera(s) {unknown}; use {', '.join(CAMERA_ORDER)}")
        if self.grid_fps is not None and not 1 <= self.grid_fps <= 1000:
            raise ConfigError(f"align.grid_fps={self.grid_fps}: use 1–1000 or null")
        if not 0 < self.max_offset_s <= 30:
            raise ConfigError(f"align.max_offset_s={self.max_offset_s}: use (0, 30] seconds")
        if self.min_clip_s is not None and self.max_clip_s is not None and self.min_clip_s > self.max_clip_s:
            raise ConfigError(f"align.min_clip_s={self.min_clip_s} exceeds align.max_clip_s={self.max_clip_s}")
        if not isinstance(self.offsets, dict):
            raise ConfigError("align.offsets must map set → {camera: seconds}")
        for scene, per_camera in self.offsets.items():
            if not isinstance(per_camera, dict):
                raise ConfigError(f"align.offsets[{scene!r}] must map camera → seconds")
            for camera, value in per_camera.items():
                if camera not in CAMERA_ORDER or not isinstance(value, (int, float)):
                    raise ConfigError(
                        f"align.offsets[{scene!r}][{camera!r}]={value!r}: camera must be one of "
                        f"{', '.join(CAMERA_ORDER)} and the offset a number of seconds"
                    )
                if abs(value) > 3600:
                    raise ConfigError(f"align.offsets[{scene!r}][{camera!r}]={value}: more than an hour")

    def with_offset(self, scene: str, camera: str, seconds: float) -> AlignConfig:
        offsets = {k: dict(v) for k, v in self.offsets.items()}
        offsets.setdefault(scene, {})[camera] = float(seconds)
        return dataclasses.replace(self, offsets=offsets)


@dataclass(frozen=True)
class IngestConfig:
    raw: RawConfig = field(default_factory=RawConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    video: VideoConfig = field(default_factory=VideoConfig)
    # Not part of the videos' cache keys: changing it re-aligns sets without decoding their videos again.
    align: AlignConfig = field(default_factory=AlignConfig)
    # Only stereo pairs' cache keys include it.
    stereo: StereoConfig = field(default_factory=StereoConfig)
    # EXIF and time.txt disagreeing by more than this → "time_mismatch".
    time_tolerance_s: float = 2.0
    # Re-attempt inputs that failed before with the same content and parameters.
    retry_failed: bool = False

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def output_params(self) -> dict[str, Any]:
        """The parameters that change what ingest writes for an image; they enter its cache key."""
        video = {
            k: v for k, v in dataclasses.asdict(self.video).items() if k not in ("stall_timeout_s", "decoder_threads")
        }  # speed, not content
        return {
            "raw": dataclasses.asdict(self.raw),
            "quality": dataclasses.asdict(self.quality),
            "store": self.store.keyed_params(),
            "video": video,
            "time_tolerance_s": self.time_tolerance_s,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> IngestConfig:
        """Build from a (partial) nested dict; unknown keys are an error, not silently ignored."""
        data = dict(data or {})
        sections = {
            "raw": RawConfig,
            "quality": QualityConfig,
            "store": StoreConfig,
            "video": VideoConfig,
            "align": AlignConfig,
            "stereo": StereoConfig,
        }
        kwargs: dict[str, Any] = {}
        for name, klass in sections.items():
            if name in data:
                kwargs[name] = _build(klass, data.pop(name), name)
        for key in list(data):
            if key not in {f.name for f in dataclasses.fields(cls)}:
                raise ConfigError(
                    f"unknown config key {key!r}; known: raw, quality, store, video, align, stereo, "
                    "time_tolerance_s, retry_failed"
                )
            kwargs[key] = data.pop(key)
        return cls(**kwargs)


@dataclass(frozen=True)
class DetectConfig:
    """Object detector of the statistics flow (``piv3etl.detect``)."""

    # A TensorFlow frozen graph (.pb, with its OpenCV text graph .pbtxt next to it or in `graph_config`) or an
    # ONNX file. None: the `detect` extra's SSD MobileNet v2 (COCO) if installed, else objects are skipped.
    model_path: str | None = None
    graph_config: str | None = None
    # Label map for an ONNX model: a JSON file {"<id>": "<name>"}; TensorFlow COCO models use the built-in map.
    labels_path: str | None = None
    input_size: int = 300
    score_threshold: float = 0.5
    # Class-agnostic NMS over the detector's per-class output: one object, one box.
    nms_iou: float = 0.7
    max_detections: int = 100
    enabled: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.score_threshold < 1.0 or not 0.0 < self.nms_iou <= 1.0:
            raise ConfigError("detect.score_threshold must be in (0, 1) and detect.nms_iou in (0, 1]")
        if self.input_size < 32 or self.max_detections < 1:
            raise ConfigError("detect.input_size must be ≥ 32 and detect.max_detections ≥ 1")


@dataclass(frozen=True)
class StatsConfig:
    """Dataset statistics (``piv3etl.stats``). The measurement fields (not ``detect``, ``top_k``, ``plots``) enter
    the partials' keys, so changing a bin count recomputes the colour partials but not the detections."""

    # Video frames sampled for colour and objects: every Nth frame (the original work used every 10th).
    video_every: int = 10
    hue_bins: int = 36
    saturation_bins: int = 32
    value_bins: int = 32
    # Hue of near-grey or near-black pixels is noise: only pixels with S and V above these (0–1) count for hue.
    hue_min_saturation: float = 0.1
    hue_min_value: float = 0.1
    depth_min_mm: int = 500
    depth_max_mm: int = 20_000
    depth_bin_mm: int = 250
    density_bins: int = 20
    top_k: int = 30
    # Write the PNG figures (STORE/stats/plots) after the tables.
    plots: bool = True
    detect: DetectConfig = field(default_factory=DetectConfig)

    def __post_init__(self) -> None:
        if self.video_every < 1 or min(self.hue_bins, self.saturation_bins, self.value_bins, self.density_bins) < 1:
            raise ConfigError("stats.video_every and every bin count must be ≥ 1")
        if not 0 < self.depth_min_mm < self.depth_max_mm or self.depth_bin_mm < 1:
            raise ConfigError("stats: need 0 < depth_min_mm < depth_max_mm and depth_bin_mm ≥ 1")
        if (self.depth_max_mm - self.depth_min_mm) % self.depth_bin_mm:
            raise ConfigError("stats: depth_bin_mm must divide depth_max_mm − depth_min_mm")

    def measure_params(self) -> dict[str, Any]:
        """What the colour/depth partials depend on (their cache key)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in ("detect", "top_k", "plots")}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> StatsConfig:
        data = dict(data or {})
        if "detect" in data:
            data["detect"] = _build(DetectConfig, data["detect"], "stats.detect")
        return _build(cls, data, "stats")


@dataclass(frozen=True)
class NVSVariant:
    """One NVS model variant: which depth drives the warp and which visibility mask it uses."""

    name: str
    depth: str  # "pred", "tgt", "src", "mean"
    visibility: str | None  # None, "sparse", "dense"
    visibility_from: str | None = None  # "tgt" (z-buffer test of the GT target depth) or "src" (splat coverage)


NVS_VARIANTS: dict[str, NVSVariant] = {
    v.name: v
    for v in (
        NVSVariant("baseline", "pred", None),
        NVSVariant("nd-tgt", "tgt", None),
        NVSVariant("nd-src", "src", None),
        NVSVariant("ndnm-tgt", "mean", None),
        NVSVariant("ndvm-tgt-sparse", "tgt", "sparse", "tgt"),
        NVSVariant("ndvm-tgt-dense", "tgt", "dense", "tgt"),
        NVSVariant("ndvm-src-sparse", "src", "sparse", "src"),
        NVSVariant("ndvm-src-dense", "src", "dense", "src"),
    )
}


@dataclass(frozen=True)
class NVSConfig:
    """Novel-view-synthesis training (``piv3etl.nvs``): the model of Chen et al. (2019) and its depth variants."""

    variant: str = "baseline"
    image_size: int = 256  # crops S × S; the encoder has log2(S) − 1 layers (7 at 256)
    base_channels: int = 32  # first conv width, doubling per layer up to 512
    points: int = 200  # latent z ∈ R^{points × 3}
    use_translation: bool = True  # z' = R z + t (t in metres) rather than R z alone
    max_gap: int = 3  # source/target pairs at most this many frames apart
    short_side: int | None = None  # resize frames so their short side is this before cropping (None: as stored)
    held_out: float = 0.25  # the last quarter of each sequence's frames is evaluation data
    batch_size: int = 16
    lr: float = 6e-5
    betas: tuple[float, float] = (0.5, 0.999)
    l1_weight: float = 10.0
    gan_weight: float = 2.0
    vgg_weight: float = 0.5
    # A local VGG16 state dict (torchvision layout) for the perceptual loss; None or missing: λ_VGG = 0, warned.
    vgg_weights: str | None = None
    disc_channels: int = 64
    seed: int = 0
    loader_workers: int = 0
    checkpoint_every: int = 50
    # torch CPU threads while training (None: torch's default). With more than one, some backward passes
    # (grid_sample's) accumulate in a timing-dependent order: runs agree only to ~1e-3 after a few Adam steps.
    # threads = 1 makes a run bit-for-bit reproducible (and a resumed run equal to an uninterrupted one).
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.variant not in NVS_VARIANTS:
            raise ConfigError(f"nvs.variant {self.variant!r}: choose one of {', '.join(NVS_VARIANTS)}")
        if self.image_size < 16 or self.image_size & (self.image_size - 1):
            raise ConfigError("nvs.image_size must be a power of two ≥ 16")
        if not 0 < self.held_out < 1 or self.batch_size < 1 or self.max_gap < 1:
            raise ConfigError("nvs: need 0 < held_out < 1, batch_size ≥ 1 and max_gap ≥ 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> NVSConfig:
        return _build(cls, dict(data or {}), "nvs")


@dataclass(frozen=True)
class RegisterConfig:
    """Cross-camera registration (``piv3etl.register``): SIFT + MAGSAC++ homography, ECC refinement, scores."""

    # Camera pairs registered by `piv3etl register` (from → to: H maps `from` pixels to `to` pixels).
    pairs: tuple[tuple[str, str], ...] = (("p20", "canon"), ("zed", "canon"), ("zed", "p20"))
    analysis_px: int = 1600  # features are found with the long side scaled to at most this
    features: int = 4000
    ratio: float = 0.75  # Lowe's ratio test
    ransac_px: float = 3.0  # at analysis size
    min_inliers: int = 15  # fewer → failed
    weak_inliers: int = 40  # fewer → weak
    ecc: bool = True
    ecc_px: int = 1600  # ECC refinement starts at this long side …
    ecc_fine_px: int = 8192  # … and finishes at this one (at most full resolution)
    ecc_splits: int = 2  # the fine level runs twice this many times (two halves of B per split); see refine.py
    # ECC is kept only when its uncertainty is below the features' and it moved A's corners by no more than
    # ecc_agreement × both uncertainties combined + ecc_agreement_px (full-res px of `to`): a wrong basin is further.
    ecc_agreement: float = 3.0
    ecc_agreement_px: float = 1.0
    # An ECC run that converges does so well within 30 iterations (the accuracy sweep's 42 pairs: the same errors and
    # scores with 30 as with 100); one that cannot (parallax, the half-masks of a weak pair) only spends the rest:
    # 100 made `piv3etl register` 2.6 times as slow on the sample store, with the same statuses.
    ecc_iterations: int = 30
    # The split-half corner uncertainty of the kept homography (refine.py; full-res px of `to`) decides the status:
    # above weak_uncertainty_px → weak, above max_uncertainty_px → failed. In the accuracy sweep the true corner
    # error was at most a few times the uncertainty (tests/register/test_register.py prints the ratio).
    weak_uncertainty_px: float = 0.15
    max_uncertainty_px: float = 2.0
    min_overlap: float = 0.2  # fraction of `to` covered by the warped `from`
    min_photometric: float = 0.5  # NCC of grey warped from vs to over the overlap; below → failed
    weak_photometric: float = 0.8
    max_scale: float = 6.0  # |scale| outside [1/max, max] → failed
    parallax: bool = True  # measure residual flow after warping (content off the homography's plane)
    parallax_px: float = 2.0
    max_parallax_fraction: float = 0.2  # more of the overlap off the plane → weak
    video_every: int = 30  # aligned video frames: register every Nth grid index

    def params(self) -> dict[str, Any]:
        """What a registration depends on (its cache key): everything but the camera pairs to run."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "pairs"}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> RegisterConfig:
        data = dict(data or {})
        if "pairs" in data:
            data["pairs"] = tuple(tuple(p) for p in data["pairs"])
        return _build(cls, data, "register")


_T = TypeVar("_T")


def _build(klass: type[_T], values: Any, section: str) -> _T:
    if isinstance(values, klass):
        return values
    if not isinstance(values, dict):
        raise ConfigError(f"config section {section!r} must be a mapping, got {type(values).__name__}")
    known = {f.name: f for f in dataclasses.fields(klass)}  # type: ignore[arg-type]  # every config is a dataclass
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in config section {section!r}; known: {sorted(known)}")
    cleaned = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return klass(**cleaned)
    except TypeError as exc:
        raise ConfigError(f"config section {section!r}: {exc}") from exc
