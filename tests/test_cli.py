"""The command line, as a user runs it."""

from types import SimpleNamespace

import numpy as np
import pytest

import octojax.io.config
import octojax.pipeline
from octojax.cli import build_parser, main
from octojax.demo import calibration_frame, demo_rig
from octojax.errors import InputError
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
    assert "536.1 ± 0.9" in printed  # fx of the left camera and OpenCV's standard error
    rig = read_calibration(out)
    assert rig.names == ("left", "right") and rig.units is None  # OpenCV files hold no unit
    assert np.asarray(rig.cameras.translation[1])[0] == pytest.approx(-3.34, rel=0.01)


def test_calibrate_object_from_csv(tmp_path, capsys, caplog):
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
    printed = capsys.readouterr().out
    assert "63/64" in printed and "±" in printed  # the standard errors of K are shown
    assert not [r for r in caplog.records if "uncertain" in r.getMessage()]
    got = read_calibration(out)
    assert got.image_sizes == ((640, 480), (640, 480))
    np.testing.assert_allclose(got.cameras.focal, rig.cameras.focal, rtol=0.01)
    rc = main(["calibrate", "object", "--points-world", str(tmp_path / "world.csv"),
               "--points-image", str(tmp_path / "cam0.csv"),
               "--points-image", str(tmp_path / "cam1.csv"), "--names", "left",
               "--out", str(tmp_path / "named.toml")])
    assert rc == 2 and "--names gives 1 name(s) for 2 cameras" in capsys.readouterr().err


def test_calibrate_object_warns_when_a_nearly_flat_object_leaves_k_uncertain(tmp_path, capsys,
                                                                              caplog):
    rng = np.random.default_rng(1)
    rig = demo_rig()
    X = calibration_frame() * np.array([1.0, 1.0, 0.02])  # a plate 3 mm thick, 150 mm wide
    x = np.asarray(rig.project(X)) + rng.normal(scale=0.5, size=(len(X), 2, 2))
    np.savetxt(tmp_path / "world.csv", X, delimiter=",", header="x,y,z", comments="")
    np.savetxt(tmp_path / "cam0.csv", x[:, 0], delimiter=",", header="x,y", comments="")
    rc = main(["calibrate", "object", "--points-world", str(tmp_path / "world.csv"),
               "--points-image", str(tmp_path / "cam0.csv"), "--out", str(tmp_path / "c.toml")])
    assert rc == 0  # written, since the user may have no better object, but with the warning
    warned = [r.getMessage() for r in caplog.records if "uncertain" in r.getMessage()]
    assert len(warned) == 1 and "cam0" in warned[0] and "fx ±" in warned[0]


def test_user_errors_are_one_clear_message(tmp_path, capsys):
    rc = main(["calibrate", "object", "--points-world", str(tmp_path / "missing.csv"),
               "--points-image", str(tmp_path / "cam0.csv"), "--out", str(tmp_path / "c.toml")])
    assert rc == 2
    assert "missing.csv: file not found" in capsys.readouterr().err
    rc = main(["calibrate", "checkerboard", "--images", str(tmp_path / "none*.png"),
               "--out", str(tmp_path / "c.toml")])
    assert rc == 2
    assert "no images match" in capsys.readouterr().err


def test_calibrate_object_checks_inputs_before_fitting(tmp_path, capsys):
    X = calibration_frame()
    x = np.asarray(demo_rig().project(X))
    world, cam0, cam1 = (tmp_path / n for n in ("world.csv", "cam0.csv", "cam1.csv"))
    rows = "\n".join(",".join(map(str, p)) for p in X)
    world.write_text("x,y,z\n" + rows + "\n", encoding="utf-8-sig")  # Excel's BOM
    np.savetxt(cam0, x[:, 0], delimiter=",")
    few = x[:, 1].copy()
    few[5:] = np.nan
    np.savetxt(cam1, few, delimiter=",")
    base = ["calibrate", "object", "--points-world", str(world), "--points-image", str(cam0),
            "--points-image", str(cam1)]
    assert main(base + ["--out", str(tmp_path / "c.toml")]) == 2
    assert f"{cam1}: only 5 of {len(X)} points marked" in capsys.readouterr().err
    np.savetxt(cam1, x[:, 1], delimiter=",")
    assert main(base + ["--distortion", "radial", "--out", str(tmp_path / "c.csv")]) == 2
    assert "cannot store lens distortion" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(base + ["--image-size", "0x480", "--out", str(tmp_path / "c.toml")])
    assert "must be WIDTHxHEIGHT positive integers" in capsys.readouterr().err
    lines = cam0.read_text().splitlines()
    lines[3] = ""  # a point camera 0 did not see
    cam0.write_text("\n".join(lines) + "\n\n")
    assert main(base + ["--out", str(tmp_path / "c.toml")]) == 0
    assert f"{len(X) - 1}/{len(X)}" in capsys.readouterr().out


def test_refine_checks_markers_before_tracking(tmp_path, monkeypatch):
    monkeypatch.setattr(octojax.io.config, "load_config",
                        lambda path: SimpleNamespace(videos=("cam0.avi", "cam1.avi")))

    def no_tracking(config):
        raise AssertionError("read the recording before checking the markers")

    monkeypatch.setattr(octojax.pipeline, "load_recording", no_tracking)
    world, cam0 = tmp_path / "world.csv", tmp_path / "cam0.csv"
    np.savetxt(world, calibration_frame()[:8], delimiter=",")
    np.savetxt(cam0, np.zeros((8, 2)), delimiter=",")

    def refine(*extra):  # the command, without main()'s float32 switch for the whole session
        args = build_parser().parse_args(["refine", "config.toml", "--out", str(tmp_path)]
                                         + list(extra))
        return args.func(args)

    with pytest.raises(InputError, match="missing.csv: file not found"):
        refine("--points-world", str(world), "--points-image", str(cam0),
               str(tmp_path / "missing.csv"))
    with pytest.raises(InputError, match="1 files for 2 cameras"):
        refine("--points-world", str(world), "--points-image", str(cam0))
    with pytest.raises(InputError, match="--marker-weight must be a positive number"):
        refine("--marker-weight", "nan")
