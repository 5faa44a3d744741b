"""``piv3etl sample OUT``: a synthetic capture in the PIV3CAMS IMAGE_DATA layout with exact ground truth.

Layout written::

    OUT/IMAGE_DATA/RAW/Canon/Canon_000001.dng      Make=Canon (a CR2 cannot be synthesised; LibRaw's path is the same)
    OUT/IMAGE_DATA/RAW/P20/P20_000001.dng          Make=HUAWEI
    OUT/IMAGE_DATA/Compressed/Canon/Canon_000001.JPG   JPEG companions with EXIF times
    OUT/IMAGE_DATA/Compressed/P20/P20_000001.jpg
    OUT/IMAGE_DATA/time.txt                        trigger time per pairing index
    OUT/VIDEO_DATA/RAW/setNN/Canon_NN.MOV          H.264, 29.97 fps, PCM audio (reference camera)
    OUT/VIDEO_DATA/RAW/setNN/P20_NN.mp4            H.265, 29.76 fps, AAC audio, another framing; starts up to
                                                   ±15 Canon frames off (exact offsets in the ground truth)
    OUT/ground_truth.json                          what ingest must find

Scene 2 (Canon) is blurred, scene 3 (P20) over-exposed, scene 4 (Canon) colour-cast, scene 5's P20 clock is an hour
off; one P20 JPEG has no raw; six broken files (empty, JPEG named .CR2, truncated DNG, plain TIFF named .CR2,
absurd header dimensions, truncated JPEG) and one unknown file are added.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass
from datetime import datetime, timedelta
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tifffile
from PIL import Image

from piv3etl.sample.dng import write_dng
from piv3etl.sample.render import encode_srgb, mosaic_rggb_like, render_scene, view
from piv3etl.sample.rig import Rig, rig_audio
from piv3etl.sample.video import encode_video


@dataclass(frozen=True)
class PhotoCamera:
    """How the sample writes one camera's photos (``size`` at full resolution: the default divides it by
    ``SMALL_DIVISOR``)."""

    folder: str
    prefix: str
    raw_ext: str
    jpg_ext: str
    make: str
    model: str
    cfa: str
    black: int
    white: int
    neutral: tuple[float, float, float]  # AsShotNeutral
    size: tuple[int, int]  # (H, W)
    zoom: float  # framing relative to the Canon's
    shift: tuple[float, float]


@dataclass(frozen=True)
class VideoCamera:
    """How the sample writes one camera's clips."""

    name: str  # file name, formatted with the set number
    fps: str  # the exact rate, as ffmpeg takes it
    codec: str
    audio_codec: str
    size: tuple[int, int]  # (W, H) of the default sample
    full_size: tuple[int, int]  # (W, H) with --full-res
    zoom: float
    shift: tuple[float, float]  # mount offset in pixels
    gain: float  # microphone level


@dataclass(frozen=True)
class ZedVideo:
    """How the sample writes the ZED's side-by-side recording."""

    name: str
    fps: int
    size: tuple[int, int]  # (W, H) per eye
    zoom: float
    shift: tuple[float, float]
    eye_shift: float  # the right eye's offset in pixels (rendered views are rectified)


CAMERAS = {
    "canon": PhotoCamera(
        folder="Canon",
        prefix="Canon",
        raw_ext=".dng",
        jpg_ext=".JPG",
        make="Canon",
        model="Canon EOS 5D Mark IV",
        cfa="RGGB",
        black=512,
        white=16383,
        neutral=(0.48, 1.0, 0.62),
        size=(4480, 6720),
        zoom=1.0,
        shift=(0.0, 0.0),
    ),
    "p20": PhotoCamera(
        folder="P20",
        prefix="P20",
        raw_ext=".dng",
        jpg_ext=".jpg",
        make="HUAWEI",
        model="EML-L29",
        cfa="GRBG",
        black=64,
        white=1023,
        neutral=(0.55, 1.0, 0.70),
        size=(3840, 5120),
        zoom=1.25,
        shift=(0.03, -0.02),
    ),
}
SMALL_DIVISOR = 10
BASE_TIME = datetime(2019, 7, 12, 10, 0, 0)
SCENE_INTERVAL_S = 53


def _exif_bytes(make: str, model: str, when: datetime) -> bytes:
    exif = Image.Exif()
    stamp = when.strftime("%Y:%m:%d %H:%M:%S")
    exif[271], exif[272], exif[306] = make, model, stamp
    sub = exif.get_ifd(0x8769)
    sub[36867] = stamp
    sub[37521] = f"{when.microsecond // 10000:02d}"
    return exif.tobytes()


def _write_jpeg(path: Path, rgb: np.ndarray, make: str, model: str, when: datetime, quality: int = 92) -> None:
    Image.fromarray(rgb).save(path, "JPEG", quality=quality, exif=_exif_bytes(make, model, when))


def _exif_stamp(when: datetime) -> tuple[str, str]:
    return when.strftime("%Y:%m:%d %H:%M:%S"), f"{when.microsecond // 10000:02d}"


def _patch_dimensions(path: Path, width: int, height: int) -> None:
    """Rewrite ImageWidth/ImageLength of the first IFD in place (to fabricate an absurd header)."""
    data = bytearray(path.read_bytes())
    (ifd,) = struct.unpack_from("<I", data, 4)
    (count,) = struct.unpack_from("<H", data, ifd)
    for i in range(count):
        entry = ifd + 2 + 12 * i
        tag, typ = struct.unpack_from("<HH", data, entry)
        if tag in (256, 257):
            value = width if tag == 256 else height
            struct.pack_into("<HHII", data, entry, tag, 4, 1, value)
    path.write_bytes(bytes(data))


VIDEO_CAMERAS = {
    "canon": VideoCamera(
        name="Canon_{:02d}.MOV",
        fps="30000/1001",
        codec="libx264",
        audio_codec="pcm_s16le",
        size=(320, 180),
        full_size=(1920, 1080),
        zoom=1.0,
        shift=(0.0, 0.0),
        gain=1.0,
    ),
    "p20": VideoCamera(
        name="P20_{:02d}.mp4",
        fps="2976/100",
        codec="libx265",
        audio_codec="aac",
        size=(256, 144),
        full_size=(3840, 2160),
        zoom=1.3,
        shift=(25.0, -12.0),
        gain=0.6,
    ),
}
VIDEO_SECONDS = 8.0
AUDIO_RATE = 48000


ZED_VIDEO = ZedVideo(name="ZED_{:02d}.svo2", fps=30, size=(336, 188), zoom=0.9, shift=(-30.0, 10.0), eye_shift=6.0)


def _write_zed_video(
    folder: Path, n: int, rig: Rig, canon_fps: float, k: int, out: Path, entry: dict[str, Any]
) -> None:
    """An SVO2-style ZED recording of the same rig, starting k Canon frames after the Canon (no audio)."""
    from piv3etl.sample.svo2 import write_svo2

    spec = ZED_VIDEO
    start, fps = 1.0 + k / canon_fps, spec.fps
    count = int(VIDEO_SECONDS * fps)
    dx, dy = spec.shift
    pairs = [
        (
            rig.view(start + j / fps, spec.size, spec.zoom, (dx, dy)),
            rig.view(start + j / fps, spec.size, spec.zoom, (dx + spec.eye_shift, dy)),
        )
        for j in range(count)
    ]
    path = folder / spec.name.format(n)
    recorded = datetime.fromisoformat(entry["recorded_at"]) + timedelta(seconds=start - 1.0)
    write_svo2(
        path,
        pairs,
        size=spec.size,
        fps=fps,
        serial=20000000 + n,
        start_ns=round((recorded - datetime(1970, 1, 1)).total_seconds() * 1e6) * 1000,
    )
    from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration, write_calib_txt

    w, h = spec.size
    eye = Intrinsics(0.8 * w, 0.8 * w, w / 2, h / 2)  # rendered views: already rectified, so no distortion
    (folder / "calib.txt").write_text(
        write_calib_txt(StereoCalibration(f"{w}x{h}", w, h, eye, eye, 120.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
    )
    entry["offset_frames"]["zed"], entry["offset_s"]["zed"] = k, start - 1.0
    entry["paths"]["zed"] = path.relative_to(out).as_posix()
    entry["frames"]["zed"], entry["fps"]["zed"] = count, float(fps)


def _write_video_sets(
    out: Path, n_sets: int, seed: int, full_res: bool, truth: dict[str, Any], rng: np.random.Generator, zed: bool = True
) -> None:
    """Rigid-rig recordings with exactly known start offsets: t_reference = t_camera + offset_s."""
    canon_fps = float(Fraction(VIDEO_CAMERAS["canon"].fps))
    for n in range(1, n_sets + 1):
        folder = out / "VIDEO_DATA" / "RAW" / f"set{n:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        rig = Rig.make(seed * 1000 + n, duration_s=VIDEO_SECONDS + 4)
        sound = rig_audio(seed * 1000 + n, AUDIO_RATE, VIDEO_SECONDS + 4)
        k = int(rng.integers(-15, 16))
        starts = {"canon": 1.0, "p20": 1.0 + k / canon_fps}  # the P20 started k Canon frames later
        # Sets are recorded in the afternoon, 40 min apart (the photos are taken in the morning).
        recorded = BASE_TIME + timedelta(hours=4, minutes=40 * (n - 1))
        entry: dict[str, Any] = {
            "set": f"set{n:02d}",
            "reference": "canon",
            "offset_frames": {"canon": 0, "p20": k},
            "offset_s": {},
            "paths": {},
            "frames": {},
            "fps": {},
            "recorded_at": recorded.isoformat(),
        }
        for cam, spec in VIDEO_CAMERAS.items():
            fps = float(Fraction(spec.fps))
            size = spec.full_size if full_res else spec.size
            count = int(VIDEO_SECONDS * fps)
            frames = (rig.view(starts[cam] + j / fps, size, spec.zoom, spec.shift) for j in range(count))
            a0 = int(starts[cam] * AUDIO_RATE)
            mic = spec.gain * sound[a0 : a0 + int(VIDEO_SECONDS * AUDIO_RATE)]
            mic = mic + 0.01 * rng.normal(size=mic.shape).astype(np.float32)
            path = folder / spec.name.format(n)
            encode_video(
                frames,
                path,
                size=size,
                fps=spec.fps,
                codec=spec.codec,
                audio=(mic, AUDIO_RATE),
                audio_codec=spec.audio_codec,
                creation_time=recorded + timedelta(seconds=starts[cam] - starts["canon"]),
            )
            entry["offset_s"][cam] = starts[cam] - starts["canon"]
            entry["paths"][cam] = path.relative_to(out).as_posix()
            entry["frames"][cam], entry["fps"][cam] = count, fps
        if zed:
            _write_zed_video(folder, n, rig, canon_fps, int(rng.integers(-15, 16)), out, entry)
        truth["videos"].append(entry)


def _write_zed_pairs(out: Path, n_pairs: int, seed: int, truth: dict[str, Any]) -> None:
    """Rectified ZED-style PNG pairs (VGA, 672×376 per eye) with exact depth, and the calib.txt that goes with
    them, in the dataset's layout: IMAGE_DATA/Compressed/ZED/color/{left,right}/ZED_{left,right}_NNNNNN.png."""
    if n_pairs == 0:
        return
    from piv3etl.decode.zed_calib import Intrinsics, StereoCalibration, write_calib_txt, write_conf
    from piv3etl.sample.stereo import make_spec, render_pair

    color = out / "IMAGE_DATA" / "Compressed" / "ZED" / "color"
    for side in ("left", "right"):
        (color / side).mkdir(parents=True, exist_ok=True)
    for n in range(1, n_pairs + 1):
        tag = f"{n:06d}"
        spec = make_spec(seed * 100 + n)
        left, right, _ = render_pair(spec)
        paths = {}
        for side, image in (("left", left), ("right", right)):
            path = color / side / f"ZED_{side}_{tag}.png"
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            paths[side] = path.relative_to(out).as_posix()
        truth["stereo"].append({"pair_index": tag, **paths, "spec": spec})
    w, h = truth["stereo"][0]["spec"]["size"]
    f, b = truth["stereo"][0]["spec"]["focal_px"], truth["stereo"][0]["spec"]["baseline_mm"]
    eye = Intrinsics(f, f, w / 2, h / 2)
    calib = StereoCalibration("VGA", w, h, eye, eye, b, 0.0, 0.0, (0.0, 0.0, 0.0))
    (out / "IMAGE_DATA" / "RAW" / "ZED").mkdir(parents=True, exist_ok=True)
    (out / "IMAGE_DATA" / "RAW" / "calib.txt").write_text(write_calib_txt(calib))
    # The vendor's file for the same camera, as a capture folder would carry it (calib.txt is nearer: used).
    (out / "IMAGE_DATA" / "RAW" / "ZED" / "SN20000000.conf").write_text(write_conf([calib]))


def make_sample(
    out: str | Path, *, scenes: int = 6, seed: int = 0, full_res: bool = False, video_sets: int = 1, zed_pairs: int = 2
) -> dict[str, Any]:
    """Write the sample capture under ``out`` and return (and write) its ground truth."""
    if scenes < 1 or video_sets < 0 or zed_pairs < 0:
        raise ValueError("scenes must be ≥ 1, video_sets and zed_pairs ≥ 0")
    out = Path(out)
    rng = np.random.default_rng(seed)
    image_root = out / "IMAGE_DATA"
    raw_dirs = {cam: image_root / "RAW" / spec.folder for cam, spec in CAMERAS.items()}
    jpg_dirs = {cam: image_root / "Compressed" / spec.folder for cam, spec in CAMERAS.items()}
    for d in (*raw_dirs.values(), *jpg_dirs.values()):
        d.mkdir(parents=True, exist_ok=True)

    bad = {(2, "canon"): "blur", (3, "p20"): "saturated", (4, "canon"): "color_cast"}
    clock_off = {(5, "p20"): timedelta(hours=1)}
    truth: dict[str, Any] = {
        "seed": seed,
        "scenes": scenes,
        "full_res": full_res,
        "images": [],
        "failures": [],
        "ignored": [],
        "time_txt": {},
        "videos": [],
        "stereo": [],
    }
    time_lines = ["# pairing index   trigger time (camera clock)"]
    for index in range(1, scenes + 2):
        tag = f"{index:06d}"
        trigger = BASE_TIME + timedelta(seconds=SCENE_INTERVAL_S * index, milliseconds=int(rng.integers(0, 1000)))
        time_lines.append(f"{tag}  {trigger.isoformat(sep=' ', timespec='milliseconds')}")
        truth["time_txt"][tag] = trigger.isoformat(timespec="milliseconds")
        jpeg_only = index == scenes + 1
        h0, w0 = CAMERAS["canon"].size
        div = 1 if full_res else SMALL_DIVISOR
        master = render_scene(rng, h0 // div, w0 // div)
        for cam, spec in CAMERAS.items():
            if jpeg_only and cam != "p20":
                continue
            h, w = (s // div for s in spec.size)
            linear = view(master, h, w, zoom=spec.zoom, shift=spec.shift)
            kind = bad.get((index, cam))
            exposure = 0.75
            if kind == "blur":
                sigma = 0.012 * w
                linear = cv2.GaussianBlur(linear, (0, 0), sigma)
            elif kind == "saturated":
                exposure = 9.0
            elif kind == "color_cast":
                linear = np.clip(linear * np.array([1.9, 1.0, 0.45], np.float32), 0, 1)
            when = (
                trigger
                + timedelta(milliseconds=int(rng.integers(-400, 400)))
                + clock_off.get((index, cam), timedelta())
            )
            stem = f"{spec.prefix}_{tag}"
            raw_path = raw_dirs[cam] / f"{stem}{spec.raw_ext}"
            jpg_path = jpg_dirs[cam] / f"{stem}{spec.jpg_ext}"
            if not jpeg_only:
                mosaic = mosaic_rggb_like(linear, spec.cfa, spec.neutral, spec.black, spec.white, exposure, rng)
                stamp, subsec = _exif_stamp(when)
                write_dng(
                    raw_path,
                    mosaic,
                    make=spec.make,
                    model=spec.model,
                    cfa=spec.cfa,
                    black=spec.black,
                    white=spec.white,
                    as_shot_neutral=spec.neutral,
                    datetime_original=stamp,
                    subsec=subsec,
                )
            _write_jpeg(jpg_path, encode_srgb(np.clip(linear * exposure / 0.75, 0, 1)), spec.make, spec.model, when)
            flags = [kind] if kind else []
            if (index, cam) in clock_off:
                flags.append("time_mismatch")
            truth["images"].append(
                {
                    "scene": tag,
                    "camera": cam,
                    "pair_index": tag,
                    "source_path": (raw_path if not jpeg_only else jpg_path).relative_to(out).as_posix(),
                    "companion_path": jpg_path.relative_to(out).as_posix() if not jpeg_only else None,
                    "height": h,
                    "width": w,
                    "flags": flags,
                    "exif_time": when.replace(microsecond=(when.microsecond // 10000) * 10000).isoformat(),
                }
            )
    (image_root / "time.txt").write_text("\n".join(time_lines) + "\n")
    _write_broken(out, raw_dirs, jpg_dirs, truth, rng)
    _write_video_sets(out, video_sets, seed, full_res, truth, rng)
    _write_zed_pairs(out, zed_pairs, seed, truth)
    # images: every images row a full ingest writes (photos + one per ZED stereo pair)
    truth["counts"] = {
        "images": len(truth["images"]) + zed_pairs,
        "failures": len(truth["failures"]),
        "ignored": len(truth["ignored"]),
        "videos": 3 * video_sets,
        "stereo_pairs": zed_pairs,
    }
    (out / "ground_truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    truth["ignored"].append("ground_truth.json")
    return truth


def _write_broken(
    out: Path, raw_dirs: dict[str, Path], jpg_dirs: dict[str, Path], truth: dict[str, Any], rng: np.random.Generator
) -> None:
    def record(path: Path, error_type: str, stage: str, says: str) -> None:
        truth["failures"].append(
            {
                "path": path.relative_to(out).as_posix(),
                "error_type": error_type,
                "stage": stage,
                "message_contains": says,
            }
        )

    empty = raw_dirs["canon"] / "Canon_000090.CR2"
    empty.write_bytes(b"")
    record(empty, "EmptyInputError", "inspect", "empty")

    small = encode_srgb(render_scene(rng, 96, 128))
    buf = io.BytesIO()
    Image.fromarray(small).save(buf, "JPEG", quality=85)
    renamed = raw_dirs["canon"] / "Canon_000091.CR2"
    renamed.write_bytes(buf.getvalue())
    record(renamed, "ExtensionMismatchError", "inspect", "JPEG")

    whole = raw_dirs["p20"] / "_whole.dng"
    write_dng(
        whole, np.full((256, 384), 300, np.uint16), make="HUAWEI", model="EML-L29", cfa="GRBG", black=64, white=1023
    )
    truncated = raw_dirs["p20"] / "P20_000092.dng"
    data = whole.read_bytes()
    truncated.write_bytes(data[: len(data) // 3])
    record(truncated, "CorruptInputError", "inspect", "truncated")

    plain = raw_dirs["canon"] / "Canon_000093.CR2"
    tifffile.imwrite(plain, small, photometric="rgb")
    record(plain, "ExtensionMismatchError", "inspect", "plain TIFF")

    absurd = raw_dirs["p20"] / "P20_000094.dng"
    absurd.write_bytes(data)
    _patch_dimensions(absurd, 60000, 60000)
    record(absurd, "CorruptInputError", "inspect", "60000×60000")
    whole.unlink()

    cut = jpg_dirs["canon"] / "Canon_000095.JPG"
    cut.write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    record(cut, "CorruptInputError", "inspect", "truncated")

    unknown = out / "IMAGE_DATA" / "RAW" / "notes.bin"
    unknown.write_bytes(rng.integers(0, 256, 512, dtype=np.uint8).tobytes())
    truth["ignored"].append(unknown.relative_to(out).as_posix())
