import jax
import jax.numpy as jnp
import numpy as np
from scenes import random_points, random_rig, same_up_to_scale

from octojax.geometry import (
    camera_centre_homogeneous,
    epipolar_lines,
    fundamental_from_projections,
    sampson_distance,
)


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def test_fundamental_convention_and_textbook_formula():
    rng = np.random.default_rng(0)
    for _ in range(3):
        rig = random_rig(rng, V=2)
        X = random_points(rng, 100)
        x = np.asarray(rig.project(X))
        F = np.asarray(fundamental_from_projections(rig.P[0], rig.P[1]))
        h1, h2 = np.c_[x[:, 0], np.ones(100)], np.c_[x[:, 1], np.ones(100)]
        assert np.abs(np.sum(h2 * (h1 @ F.T), axis=1)).max() < 1e-12
        P1, P2 = np.asarray(rig.P)
        C1 = np.asarray(camera_centre_homogeneous(P1))
        ref = _skew(P2 @ C1) @ P2 @ np.linalg.pinv(P1)
        assert same_up_to_scale(F, ref) < 1e-8
        F21 = np.asarray(fundamental_from_projections(rig.P[1], rig.P[0]))
        assert same_up_to_scale(F21, F.T) < 1e-10


def test_epipolar_lines_and_sampson():
    rng = np.random.default_rng(1)
    rig = random_rig(rng, V=2)
    X = random_points(rng, 50)
    x = np.asarray(rig.project(X))
    F = fundamental_from_projections(rig.P[0], rig.P[1])
    lines = np.asarray(epipolar_lines(F, x[:, 0]))
    np.testing.assert_allclose(np.hypot(lines[:, 0], lines[:, 1]), 1.0)
    dist = np.sum(lines[:, :2] * x[:, 1], axis=1) + lines[:, 2]
    assert np.abs(dist).max() < 1e-9
    assert np.asarray(sampson_distance(F, x[:, 0], x[:, 1])).max() < 1e-9
    # Moving a point 2 px perpendicular to its line: Sampson ≈ 2/√2 px (shared by both views).
    moved = x[:, 1] + 2.0 * lines[:, :2]
    s = np.asarray(sampson_distance(F, x[:, 0], moved))
    assert np.all(s > 0.5) and np.all(s < 2.0)
    g = jax.grad(lambda p: jnp.sum(sampson_distance(F, p, jnp.asarray(x[:, 1]))))(
        jnp.asarray(x[:, 0]))
    assert np.all(np.isfinite(g))


def test_fundamental_of_identical_cameras_has_finite_gradient():
    P = random_rig(np.random.default_rng(5), V=1).P[0]
    W = jnp.arange(9.0).reshape(3, 3)
    assert np.all(np.asarray(fundamental_from_projections(P, P)) == 0)
    g = jax.grad(lambda Q: jnp.sum(W * fundamental_from_projections(Q, P)))(P)
    assert np.all(np.isfinite(g))
