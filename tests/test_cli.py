"""The command line, as a user runs it."""

import numpy as np
import pytest

from octojax.cli import main
from octojax.demo import calibration_frame, demo_rig
from octojax.io import read_calibration


def test_calibrate_checkerboard_writes_file(shared_data, tmp_path, capsys):
    d = shared_data / "opencv_stereo"
    out = tmp_path / "stereo.yml"
    rc = main(["calibrate", "checkerboard", "--images", str(d / "left*.jpg"),
               "--images", str(d / "right*.jpg"), "--board", "9x6", "--square", "1",
               "--names", "left,right", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "left" in printed and "13/13" in printed
    rig = read_calibration(out)
    assert rig.names == ("left", "right")
    assert np.asarray(rig.cameras.translation[1])[0] == pytest.approx(-3.34, rel=0.01)


def test_calibrate_object_from_csv(tmp_path, capsys):
    rng = np.random.default_rng(0)
    rig = demo_rig()
    X = calibration_frame()
    x = np.asarray(rig.project(X)) + rng.normal(scale=0.2, size=(len(X), 2, 2))
    np.savetxt(tmp_path / "world.csv", X, delimiter=",", header="x,y,z", comments="")
    for v in range(2):
        pts = x[:, v].copy()
        pts[3] = np.nan  # a point this camera did not mark
        np.savetxt(tmp_path / f"cam{v}.csv", pts, delimiter=",", header="x,y", comments="")
    out = tmp_path / "calib.toml"
    rc = main(["calibrate", "object", "--points-world", str(tmp_path / "world.csv"),
               "--points-image", str(tmp_path / "cam0.csv"),
               "--points-image", str(tmp_path / "cam1.csv"), "--distortion", "radial",
               "--image-size", "640x480", "--out", str(out)])
    assert rc == 0
    assert "63/64" in capsys.readouterr().out
    got = read_calibration(out)
    assert got.image_sizes == ((640, 480), (640, 480))
    np.testing.assert_allclose(got.cameras.focal, rig.cameras.focal, rtol=0.01)
    rc = main(["calibrate", "object", "--points-world", str(tmp_path / "world.csv"),
               "--points-image", str(tmp_path / "cam0.csv"),
               "--points-image", str(tmp_path / "cam1.csv"), "--names", "left",
               "--out", str(tmp_path / "named.toml")])
    assert rc == 2 and "--names gives 1 name(s) for 2 cameras" in capsys.readouterr().err


def test_user_errors_are_one_clear_message(tmp_path, capsys):
    rc = main(["calibrate", "object", "--points-world", str(tmp_path / "missing.csv"),
               "--points-image", str(tmp_path / "cam0.csv"), "--out", str(tmp_path / "c.toml")])
    assert rc == 2
    assert "missing.csv: file not found" in capsys.readouterr().err
    rc = main(["calibrate", "checkerboard", "--images", str(tmp_path / "none*.png"),
               "--out", str(tmp_path / "c.toml")])
    assert rc == 2
    assert "no images match" in capsys.readouterr().err
