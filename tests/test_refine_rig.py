"""Calibration refinement through the reconstruction (octojax.refine)."""

import logging

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from octojax.errors import InputError
from octojax.geometry import Rig, refine_calibration
from octojax.metrics import curve_distances
from octojax.reconstruct import ReconstructionParams, reconstruct
from octojax.refine import backbone_residuals, refine_rig
from octojax.skeleton.curve import resample_by_arc_length
from octojax.synth import make_movement, make_rig

PARAMS = ReconstructionParams(n_points=40, n_basis=16)


def _scene(views=3, frames=3, seed=2):
    m = make_movement("curl", n_points=60, duration=1.0, fps=frames, seed=seed)
    pts = m.backbone.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    rig = make_rig((lo + hi) / 2, 0.5 * np.linalg.norm(hi - lo) + 12, views, 80.0, (640, 480),
                   False, seed)
    x = np.moveaxis(np.asarray(rig.project(jnp.asarray(m.backbone))), 2, 0)  # (V, T, n, 2)
    return m, rig, x, np.ones(x.shape[:-1], bool)


def _moved(rig, d):
    """The rig with its focal lengths, rotations and translations shifted by d's fields."""
    c = rig.cameras
    cams = eqx.tree_at(lambda k: (k.focal, k.rotation, k.translation), c,
                       (c.focal + d["focal"], c.rotation + d["rotation"],
                        c.translation + d["translation"]))
    return Rig(cams, rig.names, rig.image_sizes)


def _perturbed(rig, focal, degrees, mm, seed=3):
    """The rig with every focal length scaled by 1 ± ``focal``, and rotation vectors and
    translations moved by random vectors of norm about ``degrees`` and ``mm``."""
    V, c = len(rig), rig.cameras
    rng = np.random.default_rng(seed)
    return _moved(rig, {
        "focal": jnp.asarray(c.focal * focal * rng.choice([-1, 1], (V, 1))),
        "rotation": jnp.asarray(np.deg2rad(degrees) * rng.normal(size=(V, 3)) / np.sqrt(3)),
        "translation": jnp.asarray(mm * rng.normal(size=(V, 3)) / np.sqrt(3))})


def _shape_error(rig, m, x, valid):
    """Median error (mm) of all distances between the reconstructed recording's points, against
    the true movement m's: blind to the world frame, which camera 0's held (perturbed) pose and
    the rescaling move."""
    truth = np.stack([np.asarray(resample_by_arc_length(jnp.asarray(b), PARAMS.n_points))
                      for b in m.backbone]).reshape(-1, 3)
    P = np.asarray(reconstruct(rig, x, valid, PARAMS).points).reshape(-1, 3)
    d = np.linalg.norm(P[:, None] - P[None], axis=-1)
    g = np.linalg.norm(truth[:, None] - truth[None], axis=-1)
    return float(np.median(np.abs(d - g)))


def test_residual_gradient_matches_finite_differences():
    """The whole residual (reconstruction by matching + DLT + smoothing, reprojected onto the
    2D backbones) has the directional derivative that central differences give. The step is
    small: the residual is piecewise smooth (matching makes discrete choices, e.g. which
    crossing is the tip's), with kinks ~1e-4 px of camera change apart near the tip."""
    _, rig, x, valid = _scene(views=2, frames=4)
    x = x + np.random.default_rng(0).normal(scale=0.3, size=x.shape)
    c = rig.cameras
    d0 = {"focal": jnp.zeros_like(c.focal), "rotation": jnp.zeros_like(c.rotation),
          "translation": jnp.zeros_like(c.translation)}
    flat0, unravel = ravel_pytree(d0)

    def residual(z):
        r = backbone_residuals(_moved(rig, unravel(z)), x, valid, PARAMS)
        return jnp.concatenate([r.curve.ravel(), r.ends.ravel()])

    rng = np.random.default_rng(1)
    scale = np.concatenate([np.full(c.focal.size, 1.0), np.full(c.rotation.size, 1e-3),
                            np.full(c.translation.size, 0.5)])  # px, rad, mm
    jvp = jax.jit(lambda z, t: jax.jvp(residual, (z,), (t,)))  # values too: one compilation
    for _ in range(2):
        t = jnp.asarray(rng.normal(size=flat0.size) * scale)
        eps = 1e-6
        fd = (jvp(flat0 + eps * t, t)[0] - jvp(flat0 - eps * t, t)[0]) / (2 * eps)
        an = jvp(flat0, t)[1]
        assert np.all(np.isfinite(np.asarray(an)))
        assert float(jnp.linalg.norm(an - fd)) <= 1e-3 * float(jnp.linalg.norm(fd)) + 1e-6


def test_refinement_reduces_the_residuals_and_keeps_the_known_length(caplog):
    """Two views, perturbed focal lengths, rotations and translations: the refined rig fits
    the 2D backbones better (the base and tip, where two views carry the information), gives
    the known length exactly, and reconstructs the known curves better than the perturbed
    one. (Accuracy against the truth at full size: experiments/refine_calibration.py.)"""
    m, rig, x, valid = _scene(views=2, frames=4)
    bad = _perturbed(rig, focal=0.01, degrees=0.5, mm=2.0)
    length = float(np.median(m.length))

    def shape_error(r):
        return _shape_error(r, m, x, valid)

    fit = refine_rig(bad, x, valid, known_length=length, params=PARAMS, max_steps=15)
    assert fit.after["ends_px"] < 0.5 * fit.before["ends_px"], (fit.before, fit.after)
    assert 0.8 < fit.scale < 1.25
    assert fit.curves3d is None  # the curves are reconstructed, not fitted
    lengths = np.asarray(reconstruct(fit.rig, x, valid, PARAMS).length)
    assert np.isclose(np.median(lengths), length, rtol=1e-6)
    assert shape_error(fit.rig) < shape_error(bad), (shape_error(fit.rig), shape_error(bad))

    # Another recording of the same size reuses the compiled fit: its curves are traced
    # arguments, not constants of the program (which cost a recompilation per call).
    x2 = x + np.random.default_rng(4).normal(scale=0.2, size=x.shape)
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        again = refine_rig(bad, x2, valid, known_length=length, params=PARAMS, max_steps=15)
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert not [m for m in compiled if "_bundle_adjust" in m], compiled
    assert again.after["ends_px"] < 0.5 * again.before["ends_px"]


def test_free_curves_recover_three_cameras():
    """method="curves" (the 3D curves as free points, fitted with the cameras): three views of
    exact curves, every camera perturbed by 2 % focal length, 1.5° and 5 mm. The refined rig
    reconstructs the recording's shape within 20 % of the true rig's error (the floor set by
    the reconstruction's smoothing), and the base and tip reproject onto every view."""
    m, rig, x, valid = _scene(views=3, frames=4)
    bad = _perturbed(rig, focal=0.02, degrees=1.5, mm=5.0)
    fit = refine_rig(bad, x, valid, params=PARAMS, method="curves", max_steps=30)
    assert fit.after["ends_px"] < 0.1, fit.after
    errors = [_shape_error(r, m, x, valid) for r in (fit.rig, rig, bad)]
    assert errors[0] <= 1.2 * errors[1] < errors[2], errors
    # the fitted 3D curves come back, and project onto every view's 2D backbone
    assert fit.curves3d.shape == (x.shape[1], 24, 3)
    proj = np.asarray(fit.rig.project(fit.curves3d))  # (T, K, V, 2)
    for v in range(3):
        for t in range(x.shape[1]):
            gap = curve_distances(proj[t, :, v], x[v, t])
            assert np.median(gap) < 0.5, (v, t, gap)


def test_free_curves_with_markers_recover_the_world_frame():
    """method="curves" with eight calibration markers in view (known world points, pixels with
    0.3 px noise): the markers fix the gauge, so the recording is reconstructed in the true
    world frame (camera 0 included, which the fit without markers holds where it was), within
    50 % of the true rig's error there, and closer than the markers alone place it."""
    m, rig, x, valid = _scene(views=3, frames=4)
    bad = _perturbed(rig, focal=0.02, degrees=1.5, mm=5.0)
    pts = m.backbone.reshape(-1, 3)
    lo, hi = pts.min(0) - 15, pts.max(0) + 15
    rng = np.random.default_rng(5)
    world = lo + rng.uniform(size=(8, 3)) * (hi - lo)
    image = np.moveaxis(np.asarray(rig.project(jnp.asarray(world))), 1, 0)  # (V, 8, 2)
    image = image + rng.normal(scale=0.3, size=image.shape)
    image[1, 0] = np.nan  # a marker view 1 does not see
    # exact curves are as precise as the markers: weigh them alike (the default, 10, is for
    # tracked backbones, pixels off at the ends; with it here: 0.49 mm, ×1.7 the true rig's)
    fit = refine_rig(bad, x, valid, points_world=world, points_image=image, params=PARAMS,
                     method="curves", max_steps=20, calibration_weight=1.0)
    assert fit.scale == 1.0
    assert np.all(np.asarray(fit.calibration_rms) < 0.6), fit.calibration_rms
    alone = refine_calibration(bad.cameras, image, world, refine_points=False, throw=False)
    truth = np.stack([np.asarray(resample_by_arc_length(jnp.asarray(b), PARAMS.n_points))
                      for b in m.backbone])

    def world_error(r):  # median distance to the truth, no alignment (mm)
        P = np.asarray(reconstruct(r, x, valid, PARAMS).points)
        return float(np.median(np.linalg.norm(P - truth, axis=-1)))

    errors = [world_error(r) for r in (fit.rig, rig, bad,
                                       Rig(alone.cameras, rig.names, rig.image_sizes))]
    assert errors[0] <= 1.5 * errors[1] and errors[0] < 0.1 * errors[2], errors
    assert errors[0] < errors[3], errors  # the backbones add to what the markers tell
    shapes = [_shape_error(r, m, x, valid) for r in (fit.rig, rig)]
    assert shapes[0] <= 1.2 * shapes[1], shapes


def test_mistakes_are_named():
    _, rig, x, valid = _scene(views=2, frames=4)
    with pytest.raises(InputError, match="curves"):
        refine_rig(rig, x[:1], valid[:1])
    with pytest.raises(InputError, match="known_length"):
        refine_rig(rig, x, valid, known_length=-1.0)
    with pytest.raises(InputError, match="not both"):
        refine_rig(rig, x, valid, known_length=100.0, points_world=np.zeros((6, 3)),
                   points_image=np.zeros((2, 6, 2)))
    with pytest.raises(InputError, match="method"):
        refine_rig(rig, x, valid, method="free")
    with pytest.raises(InputError, match="points_image"):
        refine_rig(rig, x, valid, method="curves", points_world=np.zeros((6, 3)),
                   points_image=np.zeros((3, 6, 2)))
    with pytest.raises(InputError, match="calibration_weight"):
        refine_rig(rig, x, valid, calibration_weight=-1.0)
    with pytest.raises(InputError, match="n_curve_points"):
        refine_rig(rig, x, valid, method="curves", n_curve_points=2)
