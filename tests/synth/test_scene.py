"""The synthetic benchmark: truth consistent with the files, determinism, calibration object."""

import tomllib

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from octojax.cli import main
from octojax.errors import InputError
from octojax.geometry import calibrate_dlt, fit_camera, normalize_projection, project
from octojax.io import read_calibration, read_npz, read_video
from octojax.io.scene import write_scene
from octojax.synth import make_scene

SMALL = dict(frames=6, size=(320, 240))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    scenes, dirs = {}, {}
    for preset in ("reach", "curl", "swing"):
        scenes[preset] = make_scene(preset, "medium", seed=1, **SMALL)
        dirs[preset] = tmp_path_factory.mktemp(preset)
        write_scene(scenes[preset], dirs[preset], preview=True)
    return scenes, dirs


def _inside_fraction(b2d, masks):
    V, T, n, _ = b2d.shape
    H, W = masks.shape[-2:]
    x = np.clip(np.round(b2d[..., 0]).astype(int), 0, W - 1)
    y = np.clip(np.round(b2d[..., 1]).astype(int), 0, H - 1)
    v, t = np.meshgrid(np.arange(V), np.arange(T), indexing="ij")
    return masks[v[..., None], t[..., None], y, x].mean()


@pytest.mark.parametrize("preset", ["reach", "curl", "swing"])
def test_written_truth_is_consistent(written, preset):
    scenes, dirs = written
    d = dirs[preset]
    rig = read_calibration(d / "calibration.toml")
    truth = read_npz(d / "truth.npz", required=("backbone3d", "backbone2d", "masks", "radius"))
    proj = np.moveaxis(np.asarray(rig.project(jnp.asarray(truth["backbone3d"]))), 2, 0)
    assert np.abs(proj - truth["backbone2d"]).max() < 0.01
    dlt = read_calibration(d / "calibration_dlt.csv")
    np.testing.assert_allclose(normalize_projection(dlt.P), normalize_projection(rig.P),
                               rtol=1e-9, atol=1e-9)
    assert truth["masks"].dtype == bool and truth["masks"].shape == (2, 6, 240, 320)
    assert _inside_fraction(truth["backbone2d"], truth["masks"]) == 1.0
    assert truth["radius"][0] == pytest.approx(12.0)
    # The videos decode to the rendered frames (lossless up to 8-bit quantisation).
    video = read_video(d / "cam0.avi")
    assert video.shape == (6, 240, 320)
    assert np.abs(video - scenes[preset].videos[0]).max() <= 0.5 / 255 + 1e-6


def test_config_annotations_match_the_truth(written):
    scenes, dirs = written
    scene, d = scenes["reach"], dirs["reach"]
    cfg = tomllib.loads((d / "config.toml").read_text())
    assert cfg["recording"]["videos"] == ["cam0.avi", "cam1.avi"]
    assert cfg["recording"]["frames"] == [0, 6]
    assert len(cfg["annotation"]) == 2
    for v, note in enumerate(cfg["annotation"]):
        x, y, f = note["clicks"][0]
        assert scene.masks[v, int(f), int(round(y)), int(round(x))]
        for key, k in (("proximal_polygon", 0), ("distal_polygon", -1)):
            poly = np.asarray(note[key], np.float32)
            assert len(poly) >= 3
            for p in scene.backbone2d[v, :, k]:
                assert cv2.pointPolygonTest(poly, (float(p[0]), float(p[1])), False) >= 0


def test_same_seed_byte_identical_and_presets_differ(written, tmp_path):
    scenes, dirs = written
    again = tmp_path / "again"
    write_scene(make_scene("reach", "medium", seed=1, **SMALL), again, preview=True)
    for f in sorted(p.relative_to(dirs["reach"]) for p in dirs["reach"].rglob("*")
                    if p.is_file()):
        assert (again / f).read_bytes() == (dirs["reach"] / f).read_bytes(), f
    # Different presets: different silhouettes and different-looking preview sheets.
    m = {k: s.masks for k, s in scenes.items()}
    for a, b in (("reach", "curl"), ("reach", "swing"), ("curl", "swing")):
        iou = (m[a] & m[b]).sum() / (m[a] | m[b]).sum()
        assert iou < 0.6
        pa = cv2.imread(str(dirs[a] / "preview.png")).astype(float)
        pb = cv2.imread(str(dirs[b] / "preview.png")).astype(float)
        assert pa.shape == pb.shape and np.abs(pa - pb).mean() > 1.0


def test_calibration_object_recovers_the_cameras(written):
    scenes, dirs = written
    d = dirs["reach"]
    rig = read_calibration(d / "calibration.toml")
    world = np.loadtxt(d / "calibration_object" / "points_world.csv", delimiter=",", skiprows=1)
    for v, name in enumerate(rig.names):
        image = np.loadtxt(d / "calibration_object" / f"points_{name}.csv", delimiter=",",
                           skiprows=1)
        P = calibrate_dlt(world, image)
        reproj = np.asarray(rig[v].project(jnp.asarray(world)))
        assert np.abs(np.asarray(project(P, world)) - image).max() < 0.1
        np.testing.assert_allclose(normalize_projection(P), normalize_projection(rig.P[v]),
                                   rtol=1e-6, atol=1e-6)
        # The markers in the written image sit at the written points.
        img = cv2.imread(str(d / "calibration_object" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        w = np.clip(img.astype(float) / 255 - 0.2, 0, None)
        n, lab = cv2.connectedComponents((w > 0).astype(np.uint8))
        yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
        cents = np.array([[np.sum(xx * w * (lab == k)) / np.sum(w * (lab == k)),
                           np.sum(yy * w * (lab == k)) / np.sum(w * (lab == k))]
                          for k in range(1, n)])
        inside = np.all((reproj > 8) & (reproj < np.array(img.shape[::-1]) - 8), axis=1)
        assert inside.mean() > 0.9  # the frame fills the view; markers do not merge
        for p in image[inside]:
            assert np.min(np.linalg.norm(cents - p, axis=1)) < 0.1


def test_distorted_rig_round_trip(tmp_path):
    scene = make_scene("swing", "easy", distortion=True, seed=2, **SMALL)
    files = write_scene(scene, tmp_path)
    assert "calibration_dlt" not in files  # no distortion in the DLT format
    rig = read_calibration(tmp_path / "calibration.toml")
    assert np.any(np.asarray(rig.cameras.distortion) != 0)
    truth = read_npz(tmp_path / "truth.npz")
    proj = np.moveaxis(np.asarray(rig.project(jnp.asarray(truth["backbone3d"]))), 2, 0)
    assert np.abs(proj - truth["backbone2d"]).max() < 0.01
    assert _inside_fraction(truth["backbone2d"], truth["masks"]) == 1.0
    # With distortion the calibration object needs the lens model: fit_camera does it.
    co = scene.calibration_object
    fit = fit_camera(co.points_world, co.points_image[0], distortion="radial")
    assert float(fit.rms) < 0.1


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "scene"
    assert main(["synth", str(out), "--preset", "curl", "--difficulty", "hard", "--frames",
                 "4", "--size", "320x240", "--views", "3", "--preview"]) == 0
    assert "config.toml" in capsys.readouterr().out
    assert (out / "preview.png").is_file() and (out / "cam2.avi").is_file()
    assert read_npz(out / "truth.npz")["masks"].shape == (3, 4, 240, 320)


def test_a_scene_written_over_another_leaves_none_of_its_files(tmp_path):
    """3 cameras without distortion, with a preview, then 2 distorted cameras as image folders
    into the same folder: the old third camera, the DLT CSV that no longer matches the rig,
    the preview and the .avi videos are gone; a file of the user's stays."""
    out = tmp_path / "scene"
    write_scene(make_scene("reach", "easy", views=3, frames=2, size=(64, 48), seed=0), out,
                preview=True)
    (out / "notes.txt").write_text("mine")
    assert {p.name for p in out.iterdir()} >= {"cam2.avi", "calibration_dlt.csv",
                                               "preview.png"}
    write_scene(make_scene("reach", "easy", views=2, frames=2, size=(64, 48), seed=0,
                           distortion=True), out, video_format="images")
    assert sorted(p.name for p in out.iterdir()) == [
        "calibration.toml", "calibration_object", "cam0", "cam1", "config.toml", "notes.txt",
        "scene.json", "truth.npz"]
    assert sorted(p.name for p in (out / "calibration_object").iterdir()) == [
        "cam0.png", "cam1.png", "points_cam0.csv", "points_cam1.csv", "points_world.csv"]
    assert read_video(out / "cam1").shape == (2, 48, 64)


def test_bad_parameters():
    with pytest.raises(InputError, match="difficulty"):
        make_scene("reach", "extreme", **SMALL)
    with pytest.raises(InputError, match="views"):
        make_scene("reach", views=1, **SMALL)


@pytest.mark.parametrize("fps", [0, -5, 0.0, float("nan"), float("inf"), "20"])
def test_bad_fps_is_refused_before_rendering(fps, monkeypatch):
    import octojax.synth.scene

    def no_rendering(*args, **kwargs):
        raise AssertionError("rendered before checking")

    monkeypatch.setattr(octojax.synth.scene, "make_movement", no_rendering)
    with pytest.raises(InputError, match=r"`fps` \(--fps\) must be a finite number > 0"):
        make_scene("reach", frames=6, fps=fps)


@pytest.mark.parametrize("frames", [0, 1, -3, 6.0])
def test_bad_frames_is_refused(frames):
    with pytest.raises(InputError, match=r"`frames` \(--frames\) must be an integer ≥ 2"):
        make_scene("reach", frames=frames, size=(64, 48))


@pytest.mark.parametrize("size", [(0, 0), (-320, 240), (320, -240), (8, 6), (16, 12),
                                  (63, 48), (64, 47), (240, 320), (320.0, 240), (320,),
                                  (True, 1), "320x240"])
def test_bad_size_is_refused_before_rendering(size, monkeypatch):
    import octojax.synth.scene

    def no_rendering(*args, **kwargs):
        raise AssertionError("rendered before checking")

    monkeypatch.setattr(octojax.synth.scene, "make_movement", no_rendering)
    with pytest.raises(InputError, match=r"`size` \(--size\) must be WIDTHxHEIGHT .* at least"
                                         r" 64x48 and no taller than wide; got "):
        make_scene("reach", frames=6, size=size)


def test_smallest_size_keeps_the_arm_in_view():
    scene = make_scene("swing", "easy", views=3, frames=3, size=(64, 48), seed=3)
    b2d = scene.backbone2d
    assert np.all((b2d >= 0) & (b2d <= [63, 47]))
    assert _inside_fraction(b2d, scene.masks) > 0.8
    for v, note in enumerate(scene.annotations):
        x, y, f = note.click
        assert scene.masks[v, f, int(round(y)), int(round(x))]


def test_cli_synth_bad_fps_and_size(tmp_path, capsys):
    for flags, name in ((["--fps", "0"], "fps"), (["--size", "32x24"], "size")):
        assert main(["synth", str(tmp_path / "s"), "--frames", "3", *flags]) == 2
        assert f"error: `{name}` (--{name}) must be" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
