"""The five real ZED calibration files of the corpus all parse, for every resolution, with their quirks (no
k3/TY/TZ, `BaseLine` spelling, keys in another order, extra DISTO sections); calib.txt round-trips them."""

import dataclasses

import numpy as np
import pytest

from piv3etl.decode.zed_calib import RESOLUTIONS, read_calib_txt, read_conf, write_calib_txt
from piv3etl.derive.stereo import rectification


def _confs(corpus):
    files = sorted((corpus / "zed").glob("*.conf"))
    assert len(files) == 5
    return files


def test_every_corpus_conf_parses(corpus):
    for path in _confs(corpus):
        calibs = read_conf(path)
        assert set(calibs) == set(RESOLUTIONS), path.name
        for name, c in calibs.items():
            assert (c.width, c.height) == RESOLUTIONS[name]
            assert 110 < c.baseline_mm < 130 and c.left.fx > 200 and 0 < c.left.cx < c.width
            assert all(abs(v) < 0.05 for v in c.rotation), "stereo rotations are small angles (radians)"
            rect = rectification(c)
            assert abs(rect.baseline_mm - np.linalg.norm(c.T)) < 1e-6
            assert 0.5 * c.left.fx < rect.focal_px < 1.5 * c.left.fx
    sn2358 = read_conf(corpus / "zed" / "SN2358.conf")["FHD"]
    assert sn2358.baseline_mm == pytest.approx(119.997) and sn2358.left.p1 == 0 and sn2358.left.k3 == 0
    sn2029 = read_conf(corpus / "zed" / "SN20292994.conf")["2K"]
    assert sn2029.ty_mm == pytest.approx(-0.0349145) and sn2029.left.k3 == pytest.approx(-0.0129101)


def test_calib_txt_round_trips_every_corpus_resolution(corpus):
    for path in _confs(corpus):
        for calib in read_conf(path).values():
            back = read_calib_txt("calib.txt", text=write_calib_txt(calib))
            assert back == dataclasses.replace(calib, source="calib.txt")
