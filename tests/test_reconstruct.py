"""3D reconstruction from 2D backbones: epipolar curve matching + triangulation (§3.3)."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.geometry import fundamental_from_projections, match_curves
from octojax.metrics import curve_distances, curve_errors, nearest_on_polyline
from octojax.reconstruct import FLAGS, ReconstructionParams, reconstruct
from octojax.synth import make_movement, make_rig


def _setup(preset, views=2, distortion=False, frames=8, seed=0):
    m = make_movement(preset, n_points=100, duration=1.0, fps=frames, seed=seed)
    pts = m.backbone.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    rig = make_rig((lo + hi) / 2, 0.5 * np.linalg.norm(hi - lo) + 12, views, 80.0, (640, 480),
                   distortion, seed)
    x = np.moveaxis(np.asarray(rig.project(jnp.asarray(m.backbone))), 2, 0)  # (V, T, n, 2)
    return m, rig, x


def _relative_errors(result, truth):
    """Per frame: distances of every point to the truth, as % of the true length."""
    out = []
    for f in range(truth.shape[0]):
        L = np.sum(np.linalg.norm(np.diff(truth[f], axis=0), axis=-1))
        out.append(curve_distances(np.asarray(result.points[f]), truth[f]) / L * 100)
    return np.stack(out)


@pytest.mark.parametrize("preset", ["reach", "curl", "swing"])
def test_known_curves_recovered_with_noise(preset, caplog):
    m, rig, x = _setup(preset)
    rng = np.random.default_rng(1)
    noisy = x + rng.normal(scale=0.5, size=x.shape)
    result = reconstruct(rig, noisy, np.ones(x.shape[:-1], bool))
    err = _relative_errors(result, m.backbone)
    assert np.all(np.asarray(result.valid))
    assert np.all(np.median(err, axis=1) < 0.5), np.median(err, axis=1)
    assert np.percentile(err, 95) < 1.0
    for f in range(m.backbone.shape[0]):
        e = curve_errors(np.asarray(result.points[f]), m.backbone[f])
        assert e["ordered"] and e["coverage"] > 0.97
    # the reprojection error reflects the 0.5 px noise, not a mismatch
    assert float(np.nanmedian(result.reprojection_error)) < 1.0
    # other values of the float parameters reuse the compiled kernel (traced, not static) and
    # take effect: at max_error 0.1 px some points of the noisy curves are marked invalid
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        strict = reconstruct(rig, noisy, np.ones(x.shape[:-1], bool),
                             ReconstructionParams(smoothing=1.0, max_error=0.1))
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert not [c for c in compiled if "_reconstruct" in c], compiled
    assert np.mean(np.asarray(strict.valid)) < np.mean(np.asarray(result.valid))


def _slerp(a, b, w):
    ang = np.arccos(np.clip(a @ b, -1, 1))
    return (np.sin((1 - w) * ang)[:, None] * a + np.sin(w * ang)[:, None] * b) / np.sin(ang)


def test_stretch_along_epipolar_lines_is_flagged_and_bridged():
    """A straight stretch parallel to the baseline lies in an epipolar plane: in the other
    view the epipolar lines run along it. It is bridged, flagged, and still accurate."""
    m, rig, _ = _setup("reach")
    C = np.asarray(rig.cameras.center)
    b = (C[1] - C[0]) / np.linalg.norm(C[1] - C[0])
    centre = m.backbone.reshape(-1, 3).mean(0)
    n = np.cross(b, centre - C[0])  # normal of the epipolar plane through the centre
    n /= np.linalg.norm(n)
    d0, d1 = n, -n  # the ends cross the epipolar planes at right angles
    s = np.linspace(0.0, 1.0, 400)
    smooth = lambda x: x * x * (3 - 2 * x)  # noqa: E731
    tangent = np.where((s < 0.35)[:, None], _slerp(d0, b, smooth(np.clip(s / 0.35, 0, 1))),
                       np.where((s > 0.65)[:, None],
                                _slerp(b, d1, smooth(np.clip((s - 0.65) / 0.35, 0, 1))), b))
    curve = np.cumsum(tangent, axis=0) * (200.0 / 400)
    truth = np.repeat((curve - curve.mean(0) + centre)[None, ::4], 8, axis=0)  # 8 frames: the
    # shapes of the test above, one compilation
    x = np.moveaxis(np.asarray(rig.project(jnp.asarray(truth))), 2, 0)
    F = fundamental_from_projections(rig.P[0], rig.P[1])
    match = jax.jit(match_curves)(F, x[0, 0], x[1, 0])
    bridged = np.asarray(match.bridged)
    assert bridged[40:60].mean() > 0.5 and bridged[:30].mean() < 0.2
    noisy = x + np.random.default_rng(2).normal(scale=0.5, size=x.shape)
    result = reconstruct(rig, noisy, np.ones(x.shape[:-1], bool))
    assert int(result.flags[0]) & FLAGS["bridged"]
    err = _relative_errors(result, truth)
    # a third of the curve is bridged by interpolation: its points are looser than the rest
    assert np.median(err) < 0.5 and np.percentile(err, 95) < 1.5, (np.median(err),
                                                                   np.percentile(err, 95))


def test_lens_distortion_and_three_views():
    """2D backbones live in the distorted images; three cameras; a view missing in a frame."""
    m, rig, x = _setup("reach", views=3, distortion=True, frames=4)
    assert np.any(np.asarray(rig.cameras.distortion) != 0)
    valid = np.ones(x.shape[:-1], bool)
    valid[2, 1] = False  # view 2 lost frame 1
    valid[1:, 3] = False  # only one view left in frame 3
    result = reconstruct(rig, x, valid)
    err = _relative_errors(result, m.backbone)
    flags = np.asarray(result.flags)
    assert np.all(np.median(err[:3], axis=1) < 0.1)
    assert flags[1] & FLAGS["view_missing"] and not flags[0] & FLAGS["view_missing"]
    assert flags[3] & FLAGS["too_few_views"]
    assert np.all(np.isnan(np.asarray(result.points[3]))) and not np.any(result.valid[3])
    # ignoring the distortion would cost accuracy: the undistortion step matters
    plain = reconstruct(type(rig)(rig.cameras.__class__(
        rig.cameras.focal, rig.cameras.principal, rig.cameras.rotation,
        rig.cameras.translation, rig.cameras.skew)), x, valid)
    assert np.median(_relative_errors(plain, m.backbone)[0]) > 3 * np.median(err[0])


def test_differentiable_with_respect_to_the_cameras():
    m, rig, x = _setup("curl")  # the shapes of the first test: its forward pass is compiled
    valid = np.ones(x.shape[:-1], bool)
    truth = jnp.asarray(m.backbone)

    def loss(translation):
        cams = rig.cameras
        moved = type(rig)(cams.__class__(cams.focal, cams.principal, cams.rotation, translation,
                                         cams.skew, cams.distortion))
        out = reconstruct(moved, x, valid)
        return jnp.mean(jnp.sum((out.points - truth) ** 2, -1))

    t0 = rig.cameras.translation
    g = jax.jit(jax.grad(loss))(t0)
    assert np.all(np.isfinite(np.asarray(g)))
    # the gradient agrees with a central difference along one coordinate
    e = jnp.zeros_like(t0).at[1, 0].set(1e-3)
    fd = (loss(t0 + e) - loss(t0 - e)) / 2e-3
    assert np.isclose(float(g[1, 0]), float(fd), rtol=0.05, atol=1e-6)


def test_bad_inputs():
    _, rig, x = _setup("reach", frames=2)
    valid = np.ones(x.shape[:-1], bool)
    with pytest.raises(InputError, match="views but the rig has"):
        reconstruct(rig, x[:1], valid[:1])
    with pytest.raises(InputError, match="valid"):
        reconstruct(rig, x, valid[:, :1])
    with pytest.raises(InputError, match="n_basis = 10000 exceeds the"):
        reconstruct(rig, x, valid, ReconstructionParams(n_basis=10000))


@pytest.mark.parametrize("field, value", [
    ("n_points", 1), ("n_points", 100.0), ("min_angle", -1.0), ("min_angle", 90.0),
    ("max_candidates", 0), ("n_basis", 3), ("smoothing", -1.0),
    ("smoothing", 0.0), ("smoothing_2d", -0.3), ("robust_iterations", -1),
    ("min_matched", 1.5), ("max_error", -1.0), ("max_error", 0.0), ("max_view_error", -1.0),
    ("min_parallax", -1.0), ("min_parallax", 90.0)])
def test_bad_params_name_the_field(field, value):
    ReconstructionParams()  # the defaults are valid
    with pytest.raises(InputError, match=f"ReconstructionParams.{field} must be"):
        ReconstructionParams(**{field: value})


def test_nearest_points_on_a_polyline():
    """The metrics' closest points: on an L-shaped polyline, a point beside each leg lands at
    its foot, one beyond the end at the end, one inside the corner on the nearer leg."""
    L = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    pts = np.array([[3.0, 2.0], [12.0, 4.0], [-1.0, -1.0], [9.0, 0.5]])
    near = nearest_on_polyline(pts, L)
    np.testing.assert_allclose(near, [[3, 0], [10, 4], [0, 0], [9, 0]], atol=1e-12)
    np.testing.assert_allclose(curve_distances(pts, L), np.linalg.norm(pts - near, axis=1))



def test_points_beyond_the_lens_fold_are_left_out_not_nan():
    """A strong barrel lens has no preimage for the image's corner: undistortion gives NaN
    there, and the curves' validity drops that point instead of passing the NaN on."""
    from octojax.geometry import Camera, Rig
    from octojax.reconstruct import undistorted_curves

    cam = Camera([500.0, 500.0], [320.0, 240.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0],
                 distortion=[-0.3, 0.0, 0.0, 0.0, 0.0])
    rig = Rig.from_cameras([cam, cam])
    curves = jnp.broadcast_to(jnp.array([[639.0, 479.0], [500.0, 400.0]]), (2, 1, 2, 2))
    x, valid = undistorted_curves(rig, curves, jnp.ones((2, 1, 2), bool))
    assert np.asarray(valid).tolist() == [[[False, True]]] * 2
    assert np.all(np.isfinite(np.asarray(x))) and np.all(np.asarray(x)[:, :, 0] == 0)
