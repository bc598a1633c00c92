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


def _rays(distortion, size=(200, 120), radius_scale=1.0, window=None):
    """A curl's spheres and the rays (h, w, 3) of one camera's pixels (or of a window
    (x0, y0, w, h) of them, or "arm": around its middle), as make_scene casts them."""
    from octojax.synth.movements import make_movement
    from octojax.synth.render import pixel_rays

    m = make_movement("curl", n_points=60, duration=1.0, fps=2, seed=0)
    centres, radii = m.backbone[1], m.radius * radius_scale
    lo, hi = centres.min(0), centres.max(0)
    cam = make_rig((lo + hi) / 2, 0.35 * np.linalg.norm(hi - lo), 2, 80.0, size,
                   distortion, 1)[0]
    if window == "arm":  # 320 × 320 pixels around the arm's middle
        u, v = np.asarray(cam.project(jnp.asarray(centres[len(centres) // 2])))
        window = (int(u) - 160, int(v) - 160, 320, 320)
    x0, y0, w, h = window or (0, 0, *size)
    gx, gy = np.meshgrid(np.arange(x0, x0 + w), np.arange(y0, y0 + h))
    pix = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], 1), jnp.float64)
    rays = np.asarray(pixel_rays(cam, pix)).reshape(h, w, 3)
    return np.asarray(cam.center), rays, centres, radii, float(np.mean(np.asarray(cam.focal)))


@pytest.mark.parametrize("distortion", [False, True])
def test_tiled_cast_gives_every_ray_against_every_sphere(distortion):
    """make_scene casts each 16×16 tile of rays against only the spheres that can reach it
    (scene._cast_arm): coverage and depth are cast_tube's over every ray and sphere, up to
    rounding (XLA's arithmetic differs between shapes in the last bits); so are the shading
    sphere and surface point wherever a sphere covers the pixel. A close camera (spheres up
    to 80 px wide) and lens distortion (rays bent away from the pinhole's)."""
    from octojax.synth.render import cast_tube
    from octojax.synth.scene import _cast_arm

    origin, rays, centres, radii, focal = _rays(distortion)
    every = [np.asarray(a) for a in cast_tube(jnp.asarray(origin), jnp.asarray(
        rays.reshape(-1, 3)), jnp.asarray(centres), jnp.asarray(radii), focal)]
    tiled = _cast_arm(origin, rays, centres, radii, focal)
    on = every[0] > 0
    assert 0.05 < on.mean() < 0.8  # the arm fills part of the image, not all of it
    np.testing.assert_allclose(tiled[0], every[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(tiled[1], every[1], rtol=1e-12)
    same = tiled[2][on] == every[2][on]  # a near-tie may go either way
    assert same.mean() > 0.999
    np.testing.assert_allclose(tiled[3][on][same], every[3][on][same], rtol=1e-9)


@pytest.mark.parametrize("case", ["close", "distorted", "4K, thin arm"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_tiles_leave_out_only_spheres_that_cover_none_of_their_rays(case, dtype):
    """The culling rule (scene._spheres_near_tiles) itself: every tile–sphere pair it leaves
    out has coverage 0 at every ray of the tile, by cast_tube's formula on the rays as they
    are (unit only to rounding: float32 rays are off by ~1e-7, which a 4K camera's focal
    length turns into pixels), evaluated in the rays' precision and in float64."""
    from octojax.synth.scene import _spheres_near_tiles, _tiles

    if case == "4K, thin arm":  # base radius 1 mm; a window over the arm's middle
        origin, rays, centres, radii, focal = _rays(False, (3840, 2160), 1 / 12, "arm")
    else:
        origin, rays, centres, radii, focal = _rays(case == "distorted")
    tiles = _tiles(rays).astype(dtype)
    near = _spheres_near_tiles(tiles, origin, centres, radii, focal)
    assert 0 < near.mean() < 0.5, near.mean()  # the arm is in view, and spheres are left out
    for dt in (dtype, np.float64):
        q = tiles.astype(dt)
        oc = (centres - origin[None]).astype(dt)
        tc = np.einsum("nqk,sk->nqs", q, oc)
        d2 = np.sum(oc * oc, 1)[None, None] - tc * tc
        edge = (radii.astype(dt)[None, None] - np.sqrt(np.maximum(d2, 0))) * dt(focal) / \
            np.maximum(tc, dt(1e-6))
        cover = np.where(tc > 0, 0.5 + edge, -np.inf)  # > 0: the sphere covers some of it
        assert cover.max(1)[~near].max() < 0, (dt, cover.max(1)[~near].max())
