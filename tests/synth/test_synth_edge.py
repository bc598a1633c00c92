"""Edge cases of the synthetic benchmark: parameters at and past their limits."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from octojax.cli import main
from octojax.errors import InputError
from octojax.io.scene import write_scene
from octojax.synth import make_rig, make_scene


@pytest.mark.parametrize("preset, seed", [("reach", 6), ("curl", 29)])
def test_smallest_size_keeps_the_whole_arm_in_every_view(preset, seed):
    # At 64×48 an 8 px principal-point jitter (a third of the half-height) pushed the arm out.
    scene = make_scene(preset, "easy", views=4, frames=3, size=(64, 48), seed=seed)
    W, H = 64, 48
    b2d = scene.backbone2d
    assert np.all((b2d >= 0) & (b2d <= [W - 1, H - 1]))
    for v in range(4):
        cam = scene.rig[v]
        depth = np.asarray(cam.to_camera(jnp.asarray(scene.movement.backbone)))[..., 2]
        r_px = scene.movement.radius * float(np.mean(np.asarray(cam.focal))) / depth
        x, y = b2d[v, ..., 0], b2d[v, ..., 1]
        assert np.all((x - r_px >= -0.5) & (x + r_px <= W - 0.5))
        assert np.all((y - r_px >= -0.5) & (y + r_px <= H - 0.5))


@pytest.mark.parametrize("seed", [-1, 1.5, "0", True])
def test_bad_seed_is_refused(seed):
    with pytest.raises(InputError, match=r"`seed` \(--seed\) must be an integer ≥ 0"):
        make_scene("reach", frames=2, size=(64, 48), seed=seed)


def test_cli_synth_negative_seed(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "s"), "--frames", "2", "--size", "64x48",
                 "--seed", "-1"]) == 2
    assert "error: `seed` (--seed) must be an integer ≥ 0" in capsys.readouterr().err


@pytest.mark.parametrize("views", [2.0, "3", 1, 0])
def test_bad_views_is_refused(views):
    with pytest.raises(InputError, match=r"`views` \(--views\) must be an integer ≥ 2"):
        make_rig(np.zeros(3), 100.0, views=views)


def test_bad_baseline_type_is_refused():
    with pytest.raises(InputError, match=r"`baseline_deg` \(--baseline\) must be in"):
        make_rig(np.zeros(3), 100.0, baseline_deg="80")


@pytest.mark.parametrize("views, baseline", [(5, 90.0), (5, 80.0), (7, 60.0), (8, 100.0)])
def test_cameras_going_round_the_workspace_are_refused(views, baseline):
    # 5 cameras 90° apart: the first and the last stood at the same place (−180° and +180°).
    with pytest.raises(InputError, match=r"`views` × `baseline_deg` \(--views, --baseline\)"):
        make_rig(np.zeros(3), 100.0, views=views, baseline_deg=baseline)


@pytest.mark.parametrize("views, baseline", [(4, 100.0), (6, 60.0), (5, 75.0)])
def test_cameras_stay_apart(views, baseline):
    c = np.asarray(make_rig(np.zeros(3), 100.0, views=views, baseline_deg=baseline)
                   .cameras.center)
    az = np.degrees(np.arctan2(c[:, 1], c[:, 0]))
    gap = np.abs((az[:, None] - az[None, :] + 180.0) % 360.0 - 180.0)
    assert gap[~np.eye(views, dtype=bool)].min() > 50.0


def test_numpy_parameters_write_the_same_scene(tmp_path):
    kw = dict(views=2, frames=2, fps=20.0, size=(64, 48), seed=1, baseline_deg=80.0)
    write_scene(make_scene("reach", "easy", **kw), tmp_path / "py")
    np_kw = dict(views=np.int64(2), frames=np.int64(2), fps=np.float32(20.0),
                 size=(np.int64(64), np.int32(48)), seed=np.int64(1),
                 baseline_deg=np.float32(80.0))
    write_scene(make_scene("reach", "easy", **np_kw), tmp_path / "np")
    for name in ("scene.json", "truth.npz", "config.toml", "cam0.avi"):
        assert (tmp_path / "np" / name).read_bytes() == (tmp_path / "py" / name).read_bytes()
    assert json.loads((tmp_path / "np" / "scene.json").read_text())["fps"] == 20.0


def test_thin_arm_renders_as_a_smooth_tube():
    # 120 spheres along a 200 mm arm of 2 mm base radius sit 2.1 radii apart: a string of beads
    # whose silhouette missed a fifth of the true tube's pixels.
    kw = dict(views=2, frames=2, size=(320, 240), base_radius=2.0, seed=0)
    scene = make_scene("swing", "easy", **kw)
    dense = make_scene("swing", "easy", n_spheres=1500, **kw)
    assert (scene.masks != dense.masks).sum() < 0.02 * dense.masks.sum()


@pytest.mark.parametrize("distortion", [False, True])
def test_tiled_cast_gives_every_ray_against_every_sphere(distortion):
    """make_scene casts each 16×16 tile of rays against only the spheres that can reach it
    (scene._cast_arm): coverage and depth equal cast_tube's over every ray and sphere; the
    shading sphere and surface point too wherever a sphere covers the pixel. A close camera
    (spheres up to 80 px wide) and lens distortion (rays bent away from the pinhole's)."""
    from octojax.synth.movements import make_movement
    from octojax.synth.render import cast_tube, pixel_rays
    from octojax.synth.scene import _cast_arm

    m = make_movement("curl", n_points=60, duration=1.0, fps=2, seed=0)
    centres, radii = m.backbone[1], m.radius
    lo, hi = centres.min(0), centres.max(0)
    cam = make_rig((lo + hi) / 2, 0.35 * np.linalg.norm(hi - lo), 2, 80.0, (200, 120),
                   distortion, 1)[0]
    gx, gy = np.meshgrid(np.arange(200), np.arange(120))
    pix = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], 1), jnp.float64)
    rays = np.asarray(pixel_rays(cam, pix)).reshape(120, 200, 3)
    focal = float(np.mean(np.asarray(cam.focal)))
    origin = np.asarray(cam.center)
    every = [np.asarray(a) for a in cast_tube(jnp.asarray(origin), jnp.asarray(
        rays.reshape(-1, 3)), jnp.asarray(centres), jnp.asarray(radii), focal)]
    tiled = _cast_arm(origin, rays, centres, radii, focal)
    on = every[0] > 0
    assert 0.05 < on.mean() < 0.8  # the arm fills part of the image, not all of it
    np.testing.assert_array_equal(tiled[0], every[0])
    np.testing.assert_array_equal(tiled[1], every[1])
    np.testing.assert_array_equal(tiled[2][on], every[2][on])
    np.testing.assert_array_equal(tiled[3][on], every[3][on])
