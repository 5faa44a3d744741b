"""Start alignment on synthetic rigs with exact offsets: every offset −15…+15 frames, different frame rates,
framings and resolutions; real encode/decode for a few; unrelated videos give low confidence; GCC-PHAT."""

import numpy as np
import pytest

from piv3etl.decode.video import VideoReader
from piv3etl.derive.align import LOW_CONFIDENCE, align_motion, gcc_phat, motion_signal
from piv3etl.sample.rig import Rig
from tests.helpers_video import encode

CANON_FPS, P20_FPS, ZED_FPS = 30000 / 1001, 29.76, 30.0


@pytest.mark.slow
def test_every_offset_from_minus_15_to_15_frames_within_one_frame():
    rig = Rig.make(3, duration_s=8)
    reference = motion_signal(rig.record(start_s=1.0, fps=CANON_FPS, seconds=4.0))
    errors = []
    for k in range(-15, 16):
        start = 1.0 + k / CANON_FPS  # the other camera started k Canon frames later (earlier if k < 0)
        for fps, size, zoom in ((P20_FPS, (128, 96), 1.25), (ZED_FPS, (176, 99), 0.9)):
            other = motion_signal(
                rig.record(start_s=start, fps=fps, seconds=4.0, size=size, zoom=zoom, shift=(15, -10))
            )
            found = align_motion(reference, other)
            errors.append(abs(found.offset_s - k / CANON_FPS) * CANON_FPS)
            assert found.confidence > LOW_CONFIDENCE, (k, fps, found)
    errors = np.asarray(errors)
    assert np.all(errors <= 1.0), errors.max()
    print(
        f"alignment sweep: {len(errors)} cases, max error {errors.max():.3f} frames, "
        f"{int(np.sum(errors < 0.5))} exact to the nearest frame"
    )
    assert np.mean(errors < 0.5) >= 0.95


@pytest.mark.slow
@pytest.mark.parametrize("k,codec", [(-11, "libx264"), (7, "libx265")])
def test_through_real_encoding_at_different_resolutions(tmp_path, k, codec):
    rig = Rig.make(5, duration_s=8)
    ref_frames = rig.record(start_s=1.0, fps=CANON_FPS, seconds=4.0, size=(192, 108))
    oth_frames = rig.record(start_s=1.0 + k / CANON_FPS, fps=P20_FPS, seconds=4.0, size=(128, 96), zoom=1.3)
    a = encode(np.stack([f for _, f in ref_frames]), tmp_path / "canon.mov", fps="30000/1001")
    b = encode(np.stack([f for _, f in oth_frames]), tmp_path / "p20.mp4", fps="29.76", codec=codec)
    signals = []
    for path in (a, b):
        with VideoReader(path) as reader:
            signals.append(motion_signal((f.pts_s, f.image) for f in reader.frames()))
    found = align_motion(*signals)
    assert abs(found.offset_s - k / CANON_FPS) * CANON_FPS <= 1.0 and found.confidence > LOW_CONFIDENCE, found


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_unrelated_recordings_have_low_confidence(seed):
    rig_a, rig_b = Rig.make(seed, duration_s=8), Rig.make(seed + 100, duration_s=8)
    a = motion_signal(rig_a.record(start_s=1.0, fps=CANON_FPS, seconds=4.0))
    b = motion_signal(rig_b.record(start_s=1.0, fps=P20_FPS, seconds=4.0, size=(128, 96)))
    assert align_motion(a, b).confidence < LOW_CONFIDENCE


@pytest.mark.parametrize("k", [-9000, -1234, 0, 777, 11000])
def test_gcc_phat_recovers_audio_offsets_to_the_sample(k):
    rate = 16000
    rng = np.random.default_rng(abs(k))
    common = rng.normal(size=rate * 8)
    start = rate * 2
    ref = common[start : start + rate * 5] + 0.1 * rng.normal(size=rate * 5)
    oth = 0.6 * common[start + k : start + k + rate * 5] + 0.1 * rng.normal(size=rate * 5)
    found = gcc_phat(ref, oth, rate)
    # other starts k samples later: an event at reference time t is at other time t - k / rate
    assert abs(found.offset_s - k / rate) < 0.5 / rate and found.confidence > 0.5, found


def test_gcc_phat_on_unrelated_audio_is_not_confident():
    rng = np.random.default_rng(0)
    assert gcc_phat(rng.normal(size=80000), rng.normal(size=80000), 16000).confidence < 0.2
