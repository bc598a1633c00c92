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


def test_annotate_port_must_be_a_port_number(capsys):
    for port in ("-1", "70000", "http"):
        with pytest.raises(SystemExit) as e:
            build_parser().parse_args(["annotate", "config.toml", "--port", port])
        assert e.value.code == 2
        assert "argument --port: must be a port number, 0-65535" in capsys.readouterr().err


def test_annotate_port_in_use_stops_before_the_pyramids(monkeypatch, capsys):
    import socket

    import octojax.io.annotate

    def no_session(*args, **kwargs):
        raise AssertionError("built the pyramids before checking the port")

    monkeypatch.setattr(octojax.io.annotate, "AnnotationSession", no_session)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["annotate", "config.toml", "--port", str(port), "--no-browser"]) == 2
    err = capsys.readouterr().err
    assert f"--port {port}: cannot serve on 127.0.0.1:{port}" in err and "Traceback" not in err


def test_batch_checks_cluster_options_before_any_job(tmp_path, monkeypatch, capsys):
    import octojax.batch

    def no_jobs(**kwargs):
        raise AssertionError("submitted SLURM jobs before checking the options")

    monkeypatch.setattr(octojax.batch, "slurm_cluster", no_jobs)
    (tmp_path / "data" / "rec").mkdir(parents=True)
    (tmp_path / "data" / "rec" / "config.toml").write_text("")
    base = ["batch", str(tmp_path / "data"), "--out", str(tmp_path / "out")]
    for extra in (["--slurm", "--workers", "2"], ["--scheduler", "tcp://h:8786", "--workers", "2"]):
        assert main(base + extra) == 2
        assert "--workers is for local runs" in capsys.readouterr().err
    assert main(base + ["--slurm", "--jobs", "0"]) == 2  # no worker would ever start: a hang
    assert "--jobs and --slurm-cores must be at least 1" in capsys.readouterr().err
    # SLURM options without --slurm were ignored, the batch running locally instead
    assert main(base + ["--jobs", "8", "--slurm-memory", "64GB"]) == 2
    assert ("--jobs, --slurm-memory: options of the SLURM jobs, which only --slurm starts"
            in capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_synth_does_not_overwrite_a_folder_of_other_files(tmp_path, monkeypatch, capsys):
    import octojax.synth

    def rendered(*args, **kwargs):
        raise InputError("rendering")

    monkeypatch.setattr(octojax.synth, "make_scene", rendered)
    mine = tmp_path / "recording"
    mine.mkdir()
    (mine / "config.toml").write_text("# my config\n")
    (mine / "cam0.avi").write_bytes(b"my video")
    assert main(["synth", str(mine)]) == 2
    err = capsys.readouterr().err
    assert f"{mine}: holds config.toml, cam0.avi" in err and "rendering" not in err
    assert (mine / "config.toml").read_text() == "# my config\n"
    (mine / "scene.json").write_text("{}")  # an earlier scene: written over, as documented
    assert main(["synth", str(mine)]) == 2 and "rendering" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["synth", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def test_demo_out_that_is_a_file_stops_before_rendering(tmp_path, monkeypatch, capsys):
    import octojax.demo

    def no_demo(*args, **kwargs):
        raise AssertionError("rendered before checking --out")

    monkeypatch.setattr(octojax.demo, "run_demo", no_demo)
    (tmp_path / "file").write_text("")
    assert main(["demo", "--out", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder; give --out a folder" in capsys.readouterr().err


def test_calibrate_object_does_not_write_over_its_inputs(tmp_path, capsys):
    X = calibration_frame()
    x = np.asarray(demo_rig().project(X))
    np.savetxt(tmp_path / "world.csv", X, delimiter=",")
    np.savetxt(tmp_path / "cam0.csv", x[:, 0], delimiter=",")
    marks = (tmp_path / "cam0.csv").read_text()
    assert main(["calibrate", "object", "--points-world", str(tmp_path / "world.csv"),
                 "--points-image", str(tmp_path / "cam0.csv"),
                 "--out", str(tmp_path / "." / "cam0.csv")]) == 2
    assert "is one of the input files" in capsys.readouterr().err
    assert (tmp_path / "cam0.csv").read_text() == marks


def test_calibrate_checks_out_before_the_fit(tmp_path, capsys):
    base = ["calibrate", "checkerboard", "--images", str(tmp_path / "none*.png"), "--out"]
    for out, message in ((tmp_path, "is a folder; give --out a calibration file"),
                         (tmp_path / "no" / "c.toml", f"its folder {tmp_path / 'no'} does not"),
                         (tmp_path / "c.txt", "no calibration format has the suffix '.txt'")):
        assert main(base + [str(out)]) == 2  # not "no images match": --out first
        assert f"{out}: {message}" in capsys.readouterr().err
    assert main(base + [str(tmp_path / "c.txt"), "--format", "octojax"]) == 2
    assert "no images match" in capsys.readouterr().err


def test_refine_checks_out_before_tracking(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(octojax.io.config, "load_config", lambda path: SimpleNamespace(
        videos=("cam0.avi", "cam1.avi")))

    def no_tracking(config):
        raise AssertionError("read the recording before checking --out")

    monkeypatch.setattr(octojax.pipeline, "load_recording", no_tracking)
    (tmp_path / "file").write_text("")
    args = build_parser().parse_args(["refine", "config.toml", "--out", str(tmp_path / "file")])
    with pytest.raises(InputError, match="exists and is not a folder; give --out a folder"):
        args.func(args)


def test_a_config_that_is_a_folder_or_not_text_is_named(tmp_path, capsys):
    (tmp_path / "scene").mkdir()
    (tmp_path / "truth.npz").write_bytes(b"PK\x03\x04\x00\xff\xfe binary")
    for config, message in ((tmp_path / "scene", "scene: is a folder; give the run's config "
                             "file"), (tmp_path / "truth.npz", "truth.npz: not a text file")):
        assert main(["track", str(config), "--out", str(tmp_path / "r")]) == 2
        assert message in capsys.readouterr().err


def test_ctrl_c_is_one_line_and_status_130(monkeypatch, capsys):
    import octojax.cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(octojax.cli, "cmd_report", interrupted)  # as if stopped mid-report
    assert main(["report", "somewhere"]) == 130
    assert capsys.readouterr().err.strip() == "octojax: interrupted"


@pytest.mark.parametrize("argv", [["-v", "track", "c.toml", "--out", "o"],
                                  ["track", "c.toml", "--out", "o", "-v"],
                                  ["calibrate", "checkerboard", "--images", "x", "--out", "o.toml",
                                   "--verbose"]])
def test_verbose_goes_before_or_after_the_command(argv):
    """`-v` was accepted only before the command: `octojax track config.toml -v` was an
    'unrecognized arguments' error."""
    assert build_parser().parse_args(argv).verbose
    assert not build_parser().parse_args([a for a in argv if a not in ("-v", "--verbose")]
                                         ).verbose
