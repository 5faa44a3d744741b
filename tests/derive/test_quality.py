import cv2
import numpy as np

from piv3etl.config import QualityConfig
from piv3etl.derive.quality import flags_for, score_image
from tests.helpers import textured

CFG = QualityConfig()


def flags(img, **kw):
    return flags_for(score_image(img, CFG, **kw), CFG)


def test_sharp_neutral_image_fires_nothing():
    assert flags(textured()) == []


def test_blur_fires_blur_only():
    blurred = cv2.GaussianBlur(textured(), (0, 0), 6)
    assert flags(blurred) == ["blur"]


def test_saturation_from_8bit_and_from_raw_mosaic():
    img = textured().copy()
    img[: img.shape[0] // 2] = 255
    assert "saturated" in flags(img)
    mosaic = np.full((64, 64), 1000, np.uint16)
    assert "saturated" not in flags(textured(), mosaic=mosaic, white_level=16383)
    mosaic[:20] = 16383
    assert "saturated" in flags(textured(), mosaic=mosaic, white_level=16383)


def test_colour_cast():
    warm = np.clip(textured().astype(np.float32) * np.array([1.2, 0.95, 0.45]), 0, 255).astype(np.uint8)
    assert flags(warm) == ["color_cast"]


def test_underexposed():
    dark = (textured() // 12).astype(np.uint8)
    assert "underexposed" in flags(dark)


def test_scores_do_not_depend_on_resolution():
    small = textured(256, 384)
    big = cv2.resize(small, (384 * 4, 256 * 4), interpolation=cv2.INTER_NEAREST)
    a, b = score_image(small, CFG), score_image(big, CFG)
    assert abs(a.color_cast - b.color_cast) < 0.5 and abs(a.mean_luma - b.mean_luma) < 0.01
    assert flags_for(a, CFG) == flags_for(b, CFG) == []
