"""Smoothing spline and arc-length resampling (paper §3.2.2 output)."""

import jax
import jax.numpy as jnp
import numpy as np

from octojax.skeleton.curve import (
    arc_length,
    evaluate_spline,
    fit_smoothing_spline,
    resample_by_arc_length,
)


def test_resample_by_arc_length_spaces_points_equally():
    t = np.sort(np.random.default_rng(0).random(300)) * np.pi  # uneven samples of a half circle
    circle = np.stack([50 * np.cos(t), 50 * np.sin(t)], -1)
    out = np.asarray(resample_by_arc_length(jnp.asarray(circle), 40))
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert out.shape == (40, 2)
    np.testing.assert_allclose(out[[0, -1]], circle[[0, -1]], atol=1e-9)
    np.testing.assert_allclose(steps, steps.mean(), rtol=2e-3)
    part = np.asarray(resample_by_arc_length(jnp.asarray(circle), 11, 10.0, 30.0))
    s = np.asarray(arc_length(jnp.asarray(part)))
    np.testing.assert_allclose(s[-1], 20.0, rtol=1e-3)


def test_smoothing_spline_removes_pixel_noise():
    rng = np.random.default_rng(1)
    u = np.linspace(0, 1, 400)
    truth = np.stack([200 * u, 40 * np.sin(3 * u)], -1)
    noisy = np.round(truth + rng.normal(0, 0.3, truth.shape))  # integer pixels, like strokes
    w = np.ones(400)
    w[350:] = 0.0  # padded points carry no weight
    noisy[350:] = 1e3
    coef = fit_smoothing_spline(jnp.asarray(noisy), jnp.asarray(w), jnp.asarray(u / u[349]))
    fit = np.asarray(evaluate_spline(coef, jnp.asarray(u[:350] / u[349])))
    rms_raw = np.sqrt(np.mean(np.sum((noisy[:350] - truth[:350]) ** 2, -1)))
    rms_fit = np.sqrt(np.mean(np.sum((fit - truth[:350]) ** 2, -1)))
    assert rms_fit < 0.5 * rms_raw


def test_arc_length_gradients_with_repeated_points():
    # repeated points (a curve padded with its last point, a spline that stalls) have
    # zero-length steps: the norm's gradient there was 0/0 = NaN
    curve = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 1.0], [3.0, 1.0]])
    valid = jnp.array([True, True, True, True, True, False])
    g = jax.grad(lambda c: arc_length(c, valid)[-1])(curve)
    # each copy moves one neighbouring step's end; the zero step itself adds 0 (a subgradient)
    np.testing.assert_allclose(np.asarray(g[1:3]), [[1.0, 0.0], [-1.0, 0.0]])
    np.testing.assert_allclose(np.asarray(g[0]), [-1.0, 0.0])
    np.testing.assert_allclose(np.asarray(g[-1]), 0.0)
    g = jax.grad(lambda c: jnp.sum(resample_by_arc_length(c, 7) ** 2))(curve)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(np.asarray(arc_length(curve)), [0, 1, 1, 2, 2 + 2**0.5, 2 + 2**0.5])
