import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scenes import random_points, random_rig

from octojax.errors import InputError
from octojax.geometry import (
    fundamental_from_projections,
    optimal_two_view_correction,
    reprojection_error,
    triangulate,
)

RIG3 = random_rig(np.random.default_rng(99), V=3)


def _scene(seed, V, n=200):
    rng = np.random.default_rng(seed)
    rig = random_rig(rng, V=V)
    X = random_points(rng, n)
    return rng, rig, X, np.asarray(rig.project(X))


@pytest.mark.parametrize("V", [2, 4])
@pytest.mark.parametrize("normalize", [True, False])
def test_noise_free_recovery_float64(V, normalize):
    for seed in range(3):
        _, rig, X, x = _scene(seed, V)
        Xr = np.asarray(triangulate(rig.P, x, normalize=normalize))
        rel = np.linalg.norm(Xr - X, axis=-1) / np.linalg.norm(X, axis=-1)
        assert rel.max() < 1e-8


def test_float32_conditioned_accuracy():
    _, rig, X, x = _scene(10, 2, n=2000)
    Xr = np.asarray(triangulate(rig.P.astype(jnp.float32), x.astype(np.float32)))
    assert Xr.dtype == np.float32
    # Single precision, world ≈ 1 m from the cameras: a few micrometres.
    assert np.abs(Xr - X).max() < 5e-3


def test_agrees_with_opencv_on_noisy_two_view_data():
    rng, rig, X, x = _scene(11, 2, n=1000)
    xn = x + rng.normal(scale=1.0, size=x.shape)
    P = np.asarray(rig.P)
    ref = cv2.triangulatePoints(P[0], P[1], xn[:, 0].T.copy(), xn[:, 1].T.copy())
    ref = (ref[:3] / ref[3]).T
    ours = np.asarray(triangulate(P, xn, normalize=False))
    rel = np.linalg.norm(ours - ref, axis=-1) / np.linalg.norm(ref, axis=-1)
    assert rel.max() < 1e-6
    # The conditioned system is another algebraic error: as accurate against the truth.
    cond = np.asarray(triangulate(P, xn))
    e_ours = np.linalg.norm(cond - X, axis=-1).mean()
    e_cv = np.linalg.norm(ref - X, axis=-1).mean()
    assert e_ours < 1.02 * e_cv


@settings(max_examples=8, deadline=None)
@given(batch=st.lists(st.integers(1, 4), min_size=0, max_size=3))
def test_batch_shapes_and_vmap(batch):
    rng = np.random.default_rng(len(batch))
    rig = RIG3
    X = rng.uniform(-100, 100, tuple(batch) + (3,))
    x = np.asarray(rig.project(X))
    Xr = triangulate(rig.P, x)
    assert Xr.shape == tuple(batch) + (3,)
    np.testing.assert_allclose(Xr, X, atol=1e-7)
    flat = x.reshape(-1, 3, 2)[:4]
    looped = np.stack([np.asarray(triangulate(rig.P, p)) for p in flat])
    np.testing.assert_allclose(np.asarray(Xr).reshape(-1, 3)[:4], looped, atol=1e-9)
    vm = jax.vmap(lambda p: triangulate(rig.P, p))(jnp.asarray(flat))
    np.testing.assert_allclose(vm, looped.reshape(-1, 3), atol=1e-9)


def test_valid_mask_drops_views():
    rng, rig, X, x = _scene(12, 4, n=50)
    xn = x + rng.normal(scale=0.5, size=x.shape)
    valid = np.ones((50, 4), bool)
    valid[:, 2] = False
    garbage = xn.copy()
    garbage[:, 2] = np.nan
    other = xn.copy()
    other[:, 2] += 100.0
    for normalize in (True, False):
        masked = np.asarray(triangulate(rig.P, garbage, valid, normalize=normalize))
        assert np.all(np.isfinite(masked))
        # The masked view's coordinates do not matter at all.
        np.testing.assert_array_equal(
            masked, np.asarray(triangulate(rig.P, other, valid, normalize=normalize)))
    # Without conditioning the system is exactly the one of the remaining views.
    raw = np.asarray(triangulate(rig.P, garbage, valid, normalize=False))
    raw_subset = np.asarray(triangulate(rig.P[np.array([0, 1, 3])], xn[:, [0, 1, 3]],
                                        normalize=False))
    np.testing.assert_allclose(raw, raw_subset, rtol=1e-9)


def test_fewer_than_two_views_gives_nan_and_finite_gradients():
    _, rig, X, x = _scene(13, 3, n=3)
    valid = np.array([[True, True, True], [True, False, False], [False, False, False]])
    Xr = np.asarray(triangulate(rig.P, x, valid))
    assert np.all(np.isfinite(Xr[0])) and np.all(np.isnan(Xr[1:]))

    def loss(P, pts):
        out = triangulate(P, pts, valid)
        return jnp.sum(jnp.where(jnp.isfinite(out), out, 0.0) ** 2)

    gP, gx = jax.grad(loss, argnums=(0, 1))(rig.P, jnp.asarray(x))
    assert np.all(np.isfinite(gP)) and np.all(np.isfinite(gx))


@pytest.mark.parametrize("normalize", [True, False])
def test_gradients_match_finite_differences(normalize):
    rng, rig, X, x = _scene(14, 2, n=4)
    xn = jnp.asarray(x + rng.normal(scale=0.5, size=x.shape))
    P = rig.P

    def f(P, pts):
        return triangulate(P, pts, normalize=normalize)

    # Directional derivatives along random directions, central differences with steps sized
    # to each argument (P's entries span 1e-3 … 1e5), against forward and reverse mode.
    for _ in range(3):
        dP = jnp.asarray(rng.normal(size=P.shape)) * jnp.abs(P) * 1e-7
        dx = jnp.asarray(rng.normal(size=xn.shape)) * 1e-4
        fd = (f(P + dP, xn + dx) - f(P - dP, xn - dx)) / 2.0
        _, jvp = jax.jvp(f, (P, xn), (dP, dx))
        np.testing.assert_allclose(jvp, fd, rtol=1e-5, atol=1e-9)
        w = jnp.asarray(rng.normal(size=X.shape))
        gP, gx = jax.grad(lambda P, p, w=w: jnp.sum(w * f(P, p)), argnums=(0, 1))(P, xn)
        np.testing.assert_allclose(jnp.sum(gP * dP) + jnp.sum(gx * dx), jnp.sum(w * fd),
                                   rtol=1e-5, atol=1e-9)


def test_swapped_views_same_point():
    rng, rig, X, x = _scene(15, 2, n=20)
    xn = x + rng.normal(scale=0.5, size=x.shape)
    a = np.asarray(triangulate(rig.P, xn))
    b = np.asarray(triangulate(rig.P[::-1], xn[:, ::-1]))
    np.testing.assert_allclose(a, b, rtol=1e-10)


def test_reprojection_error():
    rng, rig, X, x = _scene(16, 3, n=10)
    err = np.asarray(reprojection_error(rig.P, X, x))
    assert err.shape == (10, 3) and err.max() < 1e-8
    shifted = x.copy()
    shifted[:, 1, 0] += 3.0
    err = np.asarray(reprojection_error(rig.P, X, shifted, np.array([True, True, False])[None]
                                        .repeat(10, 0)))
    np.testing.assert_allclose(err[:, 1], 3.0, atol=1e-8)
    assert np.all(np.isnan(err[:, 2]))


def test_optimal_correction_matches_opencv():
    rng, rig, X, x = _scene(17, 2, n=300)
    xn = x + rng.normal(scale=1.0, size=x.shape)
    F = np.asarray(fundamental_from_projections(rig.P[0], rig.P[1]))
    c1, c2 = (np.asarray(c) for c in optimal_two_view_correction(F, xn[:, 0], xn[:, 1]))
    h = lambda p: np.c_[p, np.ones(len(p))]  # noqa: E731
    assert np.abs(np.sum(h(c2) * (h(c1) @ F.T), axis=1)).max() < 1e-10
    r1, r2 = cv2.correctMatches(F, xn[None, :, 0], xn[None, :, 1])
    assert np.abs(c1 - r1[0]).max() < 1e-4 and np.abs(c2 - r2[0]).max() < 1e-4
    # Corrected points triangulate to rays that meet: zero reprojection error.
    Xc = triangulate(rig.P, np.stack([c1, c2], axis=1))
    assert np.asarray(reprojection_error(rig.P, Xc, np.stack([c1, c2], 1))).max() < 1e-6


def test_bad_inputs():
    _, rig, X, x = _scene(18, 2, n=5)
    with pytest.raises(InputError, match="points_image"):
        triangulate(rig.P, x[:, :1])
    with pytest.raises(InputError, match="valid"):
        triangulate(rig.P, x, np.ones((5, 3), bool))
    with pytest.raises(InputError, match="P"):
        triangulate(rig.P[0], x)
