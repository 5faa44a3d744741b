"""ZED calibration parsing: bad files get errors naming the key and the file; resolution picked by width."""

import pytest

from piv3etl.decode.zed_calib import (
    CalibrationError,
    conf_for_size,
    read_calib_txt,
    read_calibration,
    read_conf,
    resolution_for,
    write_calib_txt,
)
from piv3etl.errors import CorruptInputError, InputError

CONF = """[LEFT_CAM_HD]
fx=700.1
fy=700.2
cx=640.5
cy=360.5
k1=-0.17
k2=0.027
[RIGHT_CAM_HD]
cx=641.0
cy=359.0
fx=699.0
fy=699.5
[STEREO]
BaseLine=119.9
RX_HD=0.001
CV_HD=0.002
RZ_HD=-0.0005
"""


def test_parse_and_pick_by_width(tmp_path):
    path = tmp_path / "SN1234.conf"
    path.write_text(CONF)
    hd = conf_for_size(path, 1280, 720)
    assert (hd.left.fx, hd.right.cx, hd.baseline_mm, hd.rotation) == (700.1, 641.0, 119.9, (0.001, 0.002, -0.0005))
    assert hd.right.k1 == 0 and hd.ty_mm == 0, "missing optional terms are 0"
    assert hd.T.tolist() == [-119.9, 0.0, 0.0]
    assert resolution_for(2208) == "2K" and resolution_for(672, 376) == "VGA"
    with pytest.raises(CalibrationError, match="no calibration for FHD"):
        conf_for_size(path, 1920)
    with pytest.raises(CalibrationError, match="no ZED resolution is 1000 px wide"):
        resolution_for(1000)
    (tmp_path / "calib.txt").write_text(write_calib_txt(hd))
    assert set(read_calibration(tmp_path / "calib.txt")) == {"HD"} and set(read_calibration(path)) == {"HD"}


@pytest.mark.parametrize(
    "broken,message",
    [
        (CONF.replace("fy=700.2\n", ""), "LEFT_CAM_HD] has no fy"),
        (CONF.replace("BaseLine=119.9\n", ""), "STEREO] has no baseline"),
        (CONF.replace("cx=641.0", "cx=abc"), "cx='abc' is not a number"),
        (CONF.replace("[STEREO]", "[OTHER]"), "no [STEREO] section"),
        (CONF.replace("RIGHT_CAM_HD", "RIGHT_CAM_XX"), "no LEFT_CAM_<RES>/RIGHT_CAM_<RES> section pair"),
    ],
)
def test_bad_conf_names_the_key_and_the_file(tmp_path, broken, message):
    path = tmp_path / "SN9.conf"
    path.write_text(broken)
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]")) as info:
        read_conf(path)
    assert "SN9.conf" in str(info.value)


def test_not_an_ini_file(tmp_path):
    path = tmp_path / "SN9.conf"
    path.write_text("fx=1\n[broken")
    with pytest.raises(CorruptInputError, match="not a ZED calibration file"):
        read_conf(path)


def test_calib_txt_errors():
    with pytest.raises(CalibrationError, match="no right line"):
        read_calib_txt("calib.txt", text="resolution 1280 720\nleft 1 1 1 1 0 0 0 0 0\n")
    with pytest.raises(CorruptInputError, match="calib.txt:1: resolution"):
        read_calib_txt("calib.txt", text="resolution 1280 x\n")


def test_conf_writer_round_trips(tmp_path):
    import dataclasses

    from piv3etl.decode.zed_calib import write_conf

    path = tmp_path / "SN1234.conf"
    path.write_text(CONF)
    hd = read_conf(path)["HD"]
    again = tmp_path / "SN5678.conf"
    again.write_text(write_conf([hd]))
    assert read_conf(again)["HD"] == dataclasses.replace(hd, source=str(again))
    with pytest.raises(CalibrationError, match="not a ZED resolution"):
        write_conf([dataclasses.replace(hd, width=1000)])
