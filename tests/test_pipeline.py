"""The whole pipeline as a user runs it: `octojax demo`, `track`, `evaluate`, and the
mistakes a user makes in a config."""

import csv
import json
import shutil

import jax
import numpy as np
import pytest
import tomlkit

from octojax.cli import main
from octojax.errors import InputError
from octojax.io import read_npz, write_npz
from octojax.io.config import load_config
from octojax.pipeline import load_recording, load_silhouettes, run


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """`octojax demo` on a short recording (reach, medium, 2 views × 4 frames, 640×480)."""
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out), "--frames", "4"]) == 0
    return out


def test_demo_accuracy_and_files(demo):
    report = json.loads((demo / "result" / "evaluation.json").read_text())
    # issue 7's targets (here on 4 frames; the README gives the 20-frame figures)
    assert report["backbone3d"]["median_percent"] <= 1.0
    assert report["backbone3d"]["p95_percent"] <= 3.0
    assert report["tip"]["median_percent"] <= 3.0
    assert report["valid_frames"] >= 0.95
    b3 = read_npz(demo / "result" / "backbone3d.npz")
    assert b3["points"].shape == (4, 100, 3) and b3["valid"].shape == (4, 100)
    assert b3["reprojection_error"].shape == (4, 100) and b3["time"].shape == (4,)
    b2 = read_npz(demo / "result" / "backbone2d.npz")
    assert b2["points"].shape == (2, 4, 100, 2) and b2["valid"].shape == (2, 4, 100)
    assert read_npz(demo / "result" / "silhouettes.npz")["masks"].shape == (2, 4, 480, 640)
    table = np.genfromtxt(demo / "result" / "backbone3d.csv", delimiter=",", names=True)
    assert table.dtype.names == ("frame", "time", "s", "x", "y", "z", "valid", "error")
    assert len(table) == 400 and np.all(np.diff(table["s"][:100]) > 0)
    run_json = json.loads((demo / "result" / "run.json").read_text())
    assert set(run_json["timings"]["compile_s"]) >= {"skeletal_points", "backbones_3d"}
    assert run_json["versions"]["jax"] and len(run_json["frames"]) == 4
    assert run_json["config"]["videos"][0].endswith("cam0.avi")
    assert run_json["units"] == "mm"  # the calibration's world unit, for the exports


def test_demo_writes_report_overlays_and_3d_figure(demo, images_in_chromium):
    result = demo / "result"
    for name in ("report.html", "overlay_cam0.mp4", "overlay_cam1.mp4", "overlay_all.mp4",
                 "backbone3d.png", "backbone3d_turn.gif", "kinematics.npz", "kinematics.png"):
        assert (result / name).stat().st_size > 0, name
    page = (result / "report.html").read_text()
    assert "<h2>Accuracy against the ground truth</h2>" in page  # the demo knows its truth
    seen = images_in_chromium(result / "report.html")
    assert seen == {"images": 5, "broken": []}


def test_track_and_evaluate_commands(demo, tmp_path, capsys):
    cfg = demo / "scene" / "config.toml"
    assert main(["track", str(cfg), "--out", str(tmp_path / "r"), "--no-report"]) == 0
    assert "3D backbones in 4/4 frames" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "r"), "--truth",
                 str(demo / "scene" / "truth.npz")]) == 0
    printed = capsys.readouterr().out
    assert "backbone, median" in printed and "silhouette IoU" in printed
    same = json.loads((tmp_path / "r" / "evaluation.json").read_text())
    first = json.loads((demo / "result" / "evaluation.json").read_text())
    assert same["backbone3d"]["median"] == pytest.approx(first["backbone3d"]["median"])


def test_evaluate_prints_the_results_own_unit(demo, tmp_path, capsys):
    """`evaluate` said "world units = mm" and headed the column mm whatever unit the result
    was tracked in (a rig calibrated in metres got its figures labelled mm)."""
    result = tmp_path / "r"
    shutil.copytree(demo / "result", result)
    run = json.loads((result / "run.json").read_text())
    for units, said in (("cm", "world units = cm"), (None, "world units = unknown")):
        (result / "run.json").write_text(json.dumps(run | {"units": units}))
        assert main(["evaluate", str(result), "--truth", str(demo / "scene" / "truth.npz")]) == 0
        printed = capsys.readouterr().out
        assert said in printed and (units is None or f" {units} " in printed), printed


def test_evaluate_refuses_a_truth_of_fewer_frames_or_views(demo, tmp_path, capsys):
    truth = read_npz(demo / "scene" / "truth.npz")
    for key, cut in (("masks", np.s_[:, :2]), ("backbone2d", np.s_[:1])):
        write_npz(tmp_path / "short.npz", **truth | {key: truth[key][cut]})
        assert main(["evaluate", str(demo / "result"), "--truth",
                     str(tmp_path / "short.npz")]) == 2
        assert f"the truth's {key} has shape" in capsys.readouterr().err


def _edit(demo, tmp_path, change):
    """A copy of the demo's scene folder with its config changed by ``change(doc)``."""
    scene = tmp_path / "scene"
    shutil.copytree(demo / "scene", scene)
    doc = tomlkit.parse((scene / "config.toml").read_text())
    change(doc, scene)
    (scene / "config.toml").write_text(tomlkit.dumps(doc))
    return scene / "config.toml"


@pytest.mark.parametrize("change, message", [
    (lambda d, s: d["recording"].__setitem__("fsp", 3), "unknown key"),
    (lambda d, s: d["recording"]["videos"].append("cam2.avi"), "annotation"),
    (lambda d, s: d["backbone"] if False else d.add("backbone", {"th_dist": "3"}),
     "backbone.th_dist must be a float"),
    (lambda d, s: d["annotation"][0].__setitem__("clicks", [[1, 2]]), "clicks"),
    (lambda d, s: d["recording"].__setitem__("frames", [3, 2]), "recording.frames"),
])
def test_config_mistakes_name_the_key(demo, tmp_path, change, message):
    with pytest.raises(InputError, match=message):
        load_config(_edit(demo, tmp_path, change))


def _two_cams_three_videos(doc, scene):
    shutil.copy(scene / "cam0.avi", scene / "cam2.avi")
    doc["recording"]["videos"].append("cam2.avi")
    doc["annotation"].append(doc["annotation"][0])
    doc["segmentation"]["masks"].append("masks_cam0.npz")


def _camera_named(name):
    def rename(doc, scene):
        path = scene / "calibration.toml"
        path.write_text(path.read_text().replace('name = "cam1"', f'name = "{name}"'))
    return rename


def _short_video(doc, scene):
    from octojax.io import read_video, write_video

    write_video(scene / "cam1.avi", read_video(scene / "cam1.avi")[:3], 20.0)
    doc["recording"].remove("frames")  # read whole videos: their lengths differ


def _cam1_at_30_fps(doc, scene):
    from octojax.io import read_video, write_video

    write_video(scene / "cam1.avi", read_video(scene / "cam1.avi"), 30.0)
    doc["recording"].remove("fps")  # the videos' own rates: 20 and 30


@pytest.mark.parametrize("change, message", [
    (lambda d, s: (s / "cam1.avi").unlink(), "cam1.avi: video not found"),
    (_two_cams_three_videos, "holds 2 cameras but the config lists 3 videos"),
    (_short_video, "differ in length"),
    (_camera_named("top/left"), "camera name 'top/left' cannot name its result files"),
    (_camera_named("all"), "camera name 'all' cannot name its result files"),
    (lambda d, s: d["recording"].__setitem__("frames", [0, 9]), "frame"),
    (lambda d, s: d["annotation"][1].__setitem__("clicks", [[900.0, 10.0, 1]]),
     "outside the 640×480 image"),
    (lambda d, s: d["annotation"][0].__setitem__("clicks", [[100.0, 10.0, 7]]),
     "outside the frames"),
    # past the last pixel centre: once let through, then refused by the segmentation unnamed
    (lambda d, s: d["annotation"][0].__setitem__("clicks", [[639.5, 10.0, 1]]),
     "annotation[0] (cam0): click (639.5, 10) lies outside the 640×480 image (x in 0–639"),
    (lambda d, s: d["annotation"][0].__setitem__(
        "distal_polygon", [[1.0, 1.0], [30.0, 1.0], [30.0, 30.0]]), "does not overlap"),
    (lambda d, s: (d.remove("segmentation"), d["annotation"][1].remove("clicks")),
     "annotation[1] (cam1): no clicks for the SWA segmentation"),
    (lambda d, s: d["segmentation"].__setitem__("scale", 2.0), "scale must be in (0, 1]"),
    (lambda d, s: d["annotation"][0].__setitem__("level", 0), "pyramid level ≥ 1"),
    (lambda d, s: d["segmentation"].__setitem__("sclae", 0.5), "sclae"),
    (lambda d, s: write_npz(s / "masks_cam1.npz", masks=np.zeros((4, 240, 320), bool)),
     "masks_cam1.npz (camera cam1): masks of shape (4, 240, 320)"),
    (_cam1_at_30_fps, "frame rates differ"),
    (lambda d, s: d.add("skeleton", {"threshold": -1.0}), "must be finite and > 0"),
    (lambda d, s: d.add("skeleton", {"levels": 0}), "levels"),
])
def test_user_mistakes_stop_with_one_message(demo, tmp_path, change, message, capsys):
    cfg = _edit(demo, tmp_path, change)
    assert main(["track", str(cfg), "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_empty_silhouette_is_flagged_and_the_run_goes_on(demo, tmp_path):
    def empty_frame(doc, scene):
        m = read_npz(scene / "masks_cam1.npz")["masks"]
        m[2] = False
        write_npz(scene / "masks_cam1.npz", masks=m)

    config = load_config(_edit(demo, tmp_path, empty_frame))
    with jax.enable_x64(False):  # as the CLI runs it: the demo's compiled kernels serve
        result = run(config)
    assert not result.valid_frames[2] and result.valid_frames[[0, 1, 3]].all()
    assert "cam1: empty" in result.reasons[2] and "3d: too_few_views" in result.reasons[2]
    assert np.all(np.isnan(result.points3d[2]))
    assert np.isfinite(result.points3d[[0, 1, 3]]).all()
    recording = load_recording(config)
    assert load_silhouettes(config, recording).shape == recording.videos.shape


def test_a_poisson_solve_stopped_at_max_steps_is_flagged(demo, tmp_path):
    """A frame whose Poisson solve did not converge keeps its curve but says so."""
    config = load_config(_edit(demo, tmp_path, lambda d, s: d.add("skeleton",
                                                                  {"max_steps": 2})))
    with jax.enable_x64(False):
        result = run(config)
    assert all("cam0: poisson_max_steps" in r and "cam1: poisson_max_steps" in r
               for r in result.reasons)
    assert "poisson_max_steps" not in str(json.loads(
        (demo / "result" / "run.json").read_text())["frames"])  # the defaults converge


def test_refine_command_writes_a_calibration_and_a_report(demo, tmp_path, capsys):
    """`octojax refine CONFIG --out DIR`: tracks the config (as `octojax track` does), refines
    its cameras with the calibration object's markers (the scene's CSVs), writes a calibration
    the configs read and refine.json; a wrong --length, or a length with markers, is refused
    before any work."""
    from octojax.io import read_calibration

    cfg, out = demo / "scene" / "config.toml", tmp_path / "refined"
    obj = demo / "scene" / "calibration_object"
    markers = ["--points-world", str(obj / "points_world.csv"), "--points-image",
               str(obj / "points_cam0.csv"), str(obj / "points_cam1.csv")]
    assert main(["refine", str(cfg), "--out", str(out), "--length", "-3"]) == 2
    assert "--length must be" in capsys.readouterr().err and not out.exists()
    assert main(["refine", str(cfg), "--out", str(out), "--length", "150", *markers]) == 2
    assert "not both" in capsys.readouterr().err and not out.exists()
    assert main(["refine", str(cfg), "--out", str(out), "--method", "curves", *markers,
                 "--max-steps", "2"]) == 0
    printed = capsys.readouterr().out
    assert "backbone residuals: curve" in printed and "calibration_refined.toml" in printed
    assert "marker reprojection error (px): cam0" in printed
    report = json.loads((out / "refine.json").read_text())
    assert report["method"] == "curves" and report["known_length"] is None
    assert report["markers"]["points"] == 54 and len(report["markers"]["rms_px"]) == 2
    # exact markers of the true cameras: the fit keeps them on their pixels
    assert max(report["markers"]["rms_px"]) < 0.5, report["markers"]
    assert 1 <= report["steps"] <= 2 and set(report["cameras"]) == {"cam0", "cam1"}
    for key in ("curve_px", "ends_px"):
        assert np.isfinite(report["residuals_before_px"][key])
        assert np.isfinite(report["residuals_after_px"][key])
    assert report["residuals_before_px"]["frames"] == report["residuals_after_px"]["frames"] >= 1
    refined, initial = read_calibration(out / "calibration_refined.toml"), read_calibration(
        load_config(cfg).calibration)
    assert refined.names == initial.names and refined.image_sizes == initial.image_sizes
    assert np.all(np.isfinite(np.asarray(refined.cameras.focal)))


def test_segment_command_keeps_the_views_done_when_a_later_one_fails(demo, tmp_path,
                                                                     monkeypatch, capsys):
    """`octojax segment`: a view that fails after another was segmented leaves the first
    view's silhouettes written, and the error says where."""
    import octojax.segment as segment

    def swa(doc, scene):
        doc["segmentation"].remove("masks")
        doc["segmentation"]["scale"] = 0.25

    cfg = _edit(demo, tmp_path, swa)
    real, calls = segment.segment_video, []

    def second_fails(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise InputError("frames 0–4 do not coarsen")
        return real(*args, **kwargs)

    monkeypatch.setattr(segment, "segment_video", second_fails)
    assert main(["segment", str(cfg), "--out", str(tmp_path / "seg")]) == 2
    err = capsys.readouterr().err
    assert "do not coarsen" in err and "masks_cam0.npz" in err
    masks = read_npz(tmp_path / "seg" / "masks_cam0.npz")["masks"]
    assert masks.shape == (4, 480, 640) and masks.any()
    assert not (tmp_path / "seg" / "masks_cam1.npz").exists()


@pytest.mark.parametrize("frames", [None, (1, 4)])
def test_segment_command_writes_silhouettes_and_pyramid_pictures(demo, tmp_path, capsys,
                                                                 frames):
    """`octojax segment`: SWA from the config's clicks (here at a quarter of the size); with
    a frame range, every frame number written is the video's."""
    def swa(doc, scene):
        doc["segmentation"].remove("masks")
        doc["segmentation"]["scale"] = 0.25
        if frames is not None:
            doc["recording"]["frames"] = list(frames)
            for note in doc["annotation"]:
                note["clicks"] = [[x, y, max(f, frames[0])] for x, y, f in note["clicks"]]

    cfg = _edit(demo, tmp_path, swa)
    assert main(["segment", str(cfg), "--out", str(tmp_path / "seg")]) == 0
    assert "masks = [" in capsys.readouterr().out
    config = load_config(cfg)
    start, T = (0, 4) if frames is None else (frames[0], frames[1] - frames[0])
    for v, name in enumerate(("cam0", "cam1")):
        written = read_npz(tmp_path / "seg" / f"masks_{name}.npz")
        masks = written["masks"]
        np.testing.assert_array_equal(written["frame"], start + np.arange(T))
        assert masks.shape == (T, 480, 640) and masks.any(axis=(1, 2))[0]
        for x, y, f in config.annotations[v].clicks:  # the clicked segment is in the silhouette
            assert masks[int(f) - start, int(round(y)), int(round(x))]
        picture = (tmp_path / "seg" / f"pyramid_{name}.png").read_bytes()
        assert picture.startswith(b"\x89PNG")
        # the level's segments, in video pixels: each click inside a chosen segment's box
        with (tmp_path / "seg" / f"segments_{name}.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        chosen = [r for r in rows if r["chosen"] == "1"]
        assert 1 <= len(chosen) < len(rows)
        for x, y, f in config.annotations[v].clicks:
            assert any(float(r["x_min"]) - 4 <= x <= float(r["x_max"]) + 4
                       and float(r["y_min"]) - 4 <= y <= float(r["y_max"]) + 4
                       and float(r["frame_min"]) <= f <= float(r["frame_max"]) for r in chosen)
        assert max(float(r["x_max"]) for r in rows) <= 639
        assert max(float(r["y_max"]) for r in rows) <= 479
        # the segments cover the clip: video frames start … start + T - 1
        assert min(float(r["frame_min"]) for r in rows) == start
        assert max(float(r["frame_max"]) for r in rows) == start + T - 1


def test_track_output_folder_mistakes_stop_before_the_work(demo, tmp_path, capsys):
    cfg = demo / "scene" / "config.toml"
    (tmp_path / "afile").write_text("")
    for out in (tmp_path / "afile", tmp_path / "afile" / "r"):
        assert main(["track", str(cfg), "--out", str(out), "--no-report"]) == 2
        assert "give --out a folder" in capsys.readouterr().err


def test_track_into_an_earlier_result_keeps_nothing_stale(demo, tmp_path, monkeypatch):
    """Re-running into a folder: an earlier evaluation, pyramid pictures and report are
    removed (they would pass for this run's); run.json's paths are absolute."""
    out = tmp_path / "r"
    out.mkdir()
    old = ["evaluation.json", "pyramid_cam0.png", "report.html", "overlay_cam0.mp4",
           "overlay_all.mp4", "backbone3d.png", "backbone3d_turn.gif", "kinematics.npz",
           "kinematics.png", "quality.png"]
    for name in old + ["notes.txt"]:
        (out / name).write_bytes(b"old")
    monkeypatch.chdir(demo)
    assert main(["track", "scene/config.toml", "--out", str(out), "--no-report"]) == 0
    assert not [name for name in old if (out / name).exists()]
    assert (out / "notes.txt").read_bytes() == b"old"  # not a result file: kept
    config = json.loads((out / "run.json").read_text())["config"]
    assert config["calibration"] == str(demo / "scene" / "calibration.toml")
    assert all(p.startswith("/") for p in config["videos"] + config["masks"])


def test_swa_silhouettes_refused_later_are_written_to_look_at(demo, tmp_path, monkeypatch,
                                                             capsys):
    """When the annotations' check refuses SWA's silhouettes, they (and the pyramid
    pictures) are written, and the error says they may be what is wrong."""
    import octojax.segment as segment

    def swa(doc, scene):
        doc["segmentation"].remove("masks")
        doc["segmentation"]["scale"] = 0.25

    real = segment.segment_video

    def a_corner_only(*args, **kwargs):  # as if SWA had chosen a segment off the arm
        seg = real(*args, **kwargs)
        seg.masks = np.zeros_like(seg.masks)
        seg.masks[:, :20, :20] = True
        return seg

    monkeypatch.setattr(segment, "segment_video", a_corner_only)
    cfg = _edit(demo, tmp_path, swa)
    out = tmp_path / "out"
    assert main(["track", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "does not overlap" in err and "came from the SWA segmentation" in err
    kept = read_npz(out / "silhouettes.npz")
    assert kept["masks"].shape == (2, 4, 480, 640) and kept["masks"][:, :, :20, :20].all()
    assert kept["frame"].tolist() == [0, 1, 2, 3]
    assert (out / "pyramid_cam0.png").read_bytes().startswith(b"\x89PNG")
