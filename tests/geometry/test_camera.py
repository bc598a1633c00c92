import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scenes import random_rig

from octojax.errors import InputError
from octojax.geometry import (
    Camera,
    Rig,
    compose_projection,
    decompose_projection,
    depth,
    distort,
    normalize_projection,
    project,
    rotation_matrix,
    rotation_vector,
)

vectors = st.lists(st.floats(-1, 1), min_size=3, max_size=3).map(np.array)


@settings(max_examples=60, deadline=None)
@given(axis=vectors, angle=st.floats(0.0, np.pi))
def test_rotation_vector_round_trip_and_opencv(axis, angle):
    n = np.linalg.norm(axis)
    r = axis / n * angle if n > 1e-3 else np.zeros(3)
    R = np.asarray(rotation_matrix(r))
    np.testing.assert_allclose(R, cv2.Rodrigues(r)[0], atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    back = np.asarray(rotation_vector(R))
    # Near π the vector's sign is ambiguous: compare the rotations.
    np.testing.assert_allclose(np.asarray(rotation_matrix(back)), R, atol=1e-10)
    if angle < np.pi - 1e-3:
        np.testing.assert_allclose(back, r, atol=1e-9)


def test_rotation_gradients_finite_at_identity():
    g = jax.jacfwd(rotation_matrix)(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    g = jax.grad(lambda R: jnp.sum(rotation_vector(R) ** 2) + rotation_vector(R)[0])(jnp.eye(3))
    assert np.all(np.isfinite(g))
    # d R / d r at 0 is the hat operator.
    np.testing.assert_allclose(np.asarray(g).shape, (3, 3))
    hat_x = np.asarray(jax.jacfwd(rotation_matrix)(jnp.zeros(3)))[..., 0]
    np.testing.assert_allclose(hat_x, [[0, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_projection_with_distortion_matches_opencv():
    rng = np.random.default_rng(0)
    rig = random_rig(rng, V=3, distortion=True)
    X = rng.uniform(-100, 100, (50, 3))
    for v in range(3):
        cam = rig[v]
        cam = Camera(cam.focal, cam.principal, cam.rotation, cam.translation, 0.0,
                     cam.distortion)  # OpenCV has no skew
        ours = np.asarray(cam.project(X))
        ref = cv2.projectPoints(X, np.asarray(cam.rotation), np.asarray(cam.translation),
                                np.asarray(cam.K), np.asarray(cam.distortion))[0][:, 0]
        np.testing.assert_allclose(ours, ref, atol=1e-9)


def test_undistort_inverts_distortion_and_matches_opencv():
    rng = np.random.default_rng(1)
    cam = random_rig(rng, V=1, distortion=True)[0]
    cam = Camera(cam.focal, cam.principal, cam.rotation, cam.translation, 0.0, cam.distortion)
    X = rng.uniform(-100, 100, (200, 3))
    distorted = cam.project(X)
    ideal = np.asarray(cam.undistort_points(distorted))
    np.testing.assert_allclose(ideal, np.asarray(project(cam.P, X)), atol=1e-8)
    K = np.asarray(cam.K)
    ref = cv2.undistortPoints(np.asarray(distorted)[:, None], K, np.asarray(cam.distortion),
                              P=K, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                             100, 1e-14))[:, 0]
    np.testing.assert_allclose(ideal, ref, atol=1e-6)


def test_decompose_compose_round_trip():
    rng = np.random.default_rng(2)
    rig = random_rig(rng, V=4)
    for v in range(4):
        cam = rig[v]
        for scale in (1.0, -3.7, 1e-3):
            K, R, t = decompose_projection(cam.P * scale)
            np.testing.assert_allclose(K, cam.K, rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(R, cam.R, atol=1e-12)
            np.testing.assert_allclose(t, cam.translation, rtol=1e-10, atol=1e-9)
            assert np.linalg.det(np.asarray(R)) == pytest.approx(1.0)
            assert np.all(np.diag(np.asarray(K)) > 0)
        back = Camera.from_projection(cam.P)
        np.testing.assert_allclose(normalize_projection(back.P), normalize_projection(cam.P),
                                   atol=1e-10)
    # Batched over a leading axis, and jit agrees with eager.
    K, R, t = jax.jit(decompose_projection)(rig.P)
    np.testing.assert_allclose(compose_projection(K, R, t), normalize_projection(rig.P),
                               atol=1e-9)


def test_depth_and_centre():
    rng = np.random.default_rng(3)
    cam = random_rig(rng, V=1)[0]
    X = rng.uniform(-50, 50, (10, 3))
    z = np.asarray(cam.to_camera(X))[:, 2]
    np.testing.assert_allclose(depth(cam.P * -2.0, X), z, rtol=1e-10)
    assert np.all(z > 0)
    np.testing.assert_allclose(cam.P @ np.append(np.asarray(cam.center), 1.0), 0, atol=1e-6)


def test_rig_vmap_matches_loop():
    rng = np.random.default_rng(4)
    rig = random_rig(rng, V=3, distortion=True)
    X = rng.uniform(-50, 50, (7, 3))
    x = np.asarray(rig.project(X))
    for v in range(3):
        np.testing.assert_allclose(x[:, v], rig[v].project(X), atol=1e-10)
    np.testing.assert_allclose(rig.undistort_points(x)[:, 1], rig[1].undistort_points(x[:, 1]),
                               atol=1e-10)


def test_float32_stays_float32():
    rng = np.random.default_rng(5)
    rig = random_rig(rng, V=2, dtype=np.float32)
    X = jnp.asarray(rng.uniform(-50, 50, (5, 3)), jnp.float32)
    assert rig.project(X).dtype == jnp.float32
    assert rig.P.dtype == jnp.float32


def test_integer_arguments_become_floats():
    cam = Camera([500, 500], [320, 240], [0, 0, 0], [0, 0, 1000])
    assert jnp.issubdtype(cam.principal.dtype, jnp.floating)
    np.testing.assert_allclose(cam.project(np.array([[0.5, 0.25, 0.0]])), [[320.25, 240.125]])


def test_bad_input_messages():
    with pytest.raises(InputError, match="Camera.focal"):
        Camera([1.0, 2.0, 3.0], [0, 0], [0, 0, 0], [0, 0, 1])
    with pytest.raises(InputError, match="points_world"):
        project(np.eye(3, 4), np.zeros((4, 2)))
    with pytest.raises(InputError, match=r"P.*\(\.\.\., 3, 4\)"):
        Camera.from_projection(np.eye(3))
    with pytest.raises(InputError, match="names"):
        Rig.from_cameras([Camera([1.0, 1.0], [0, 0], [0, 0, 0], [0, 0, 1])], names=["a", "b"])

    P = np.array([[900.0, 0, 320, 0], [0, 900, 240, 0], [0, 0, 0, 1]])  # affine: singular
    with pytest.raises(InputError, match="singular"):
        Camera.from_projection(P)
    with pytest.raises(InputError, match=r"singular \(matrices \[1\]"):
        Rig.from_projections(np.stack([np.eye(3, 4), P]))
    with pytest.raises(InputError, match="NaN"):
        Camera.from_projection(np.full((3, 4), np.nan))
    jax.jit(Camera.from_projection)(P)  # traced input is not checked
    cam = Camera([1.0, 1.0], [0, 0], [0, 0, 0], [0, 0, 1])
    for size in [(0, 480), (640.5, 480), (np.inf, 480), (640,), "640x480", (True, 480)]:
        with pytest.raises(InputError, match="image_sizes"):
            Rig.from_cameras([cam], image_sizes=[size])
    assert Rig.from_cameras([cam], image_sizes=[(640.0, np.int64(480))]).image_sizes == (
        (640, 480),)


def test_undistort_flags_points_without_preimage_as_nan():
    # k1 = -0.3 folds inside a 640x480 image: the corner has no preimage
    cam = Camera([500.0, 500.0], [320.0, 240.0], [0, 0, 0], [0, 0, 1.0],
                 distortion=[-0.3, 0, 0, 0, 0])
    q = jnp.array([[639.0, 479.0], [500.0, 400.0]])
    u = np.asarray(cam.undistort_points(q))
    assert np.all(np.isnan(u[0]))
    back = cam.normalized_to_pixels(distort(cam.pixels_to_normalized(u[1]), cam.distortion))
    np.testing.assert_allclose(back, q[1], atol=1e-9)
    g = jax.grad(lambda x: jnp.nansum(cam.undistort_points(x)))(q)
    assert np.all(np.isfinite(g)) and np.all(g[0] == 0) and np.any(g[1] != 0)
    # the gradient at converged points is the one without the flag (inverse Jacobian)
    J = jax.jacfwd(lambda p: cam.normalized_to_pixels(
        distort(cam.pixels_to_normalized(p), cam.distortion)))(jnp.asarray(u[1]))
    np.testing.assert_allclose(g[1], np.linalg.solve(J.T, np.ones(2)), rtol=1e-8)


def test_a_lens_model_that_folds_inside_the_image_is_found():
    from octojax.geometry import distortion_folds_inside

    def cam(k):
        return Camera([500.0, 500.0], [320.0, 240.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0],
                      distortion=k)

    assert distortion_folds_inside(cam([0.518, -17.6, 0.0, 0.0, 0.0]), (640, 480))
    assert distortion_folds_inside(cam([-0.9, 0.0, 0.0, 0.0, 0.0]), (640, 480))
    for k in ([0.0] * 5, [-0.15, 0.05, 0.001, -0.001, 0.0], [0.8, 0.8, 0.0, 0.0, 0.0]):
        assert not distortion_folds_inside(cam(k), (640, 480))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("k", [(0.0, 0.0, 0.0, 0.0, 0.0), (0.1, 0.01, 0.001, -0.001, 0.001)])
def test_projection_is_finite_with_finite_gradients_on_the_principal_plane(dtype, k):
    # A point at depth 0 (or just off it) once overflowed float32 in the distortion polynomial:
    # the value became inf and every gradient NaN, poisoning a whole bundle-adjustment step.
    cam = Camera(np.array([500.0, 480.0], dtype), [320.0, 240.0], [0.1, -0.2, 0.05],
                 [1.0, 2.0, 0.0], distortion=np.array(k, dtype))
    X = jnp.asarray([[0.0, 0.0, 0.0], [3.0, -1.0, 1e-6], [2.0, 1.0, 5.0]], dtype)
    X = X @ cam.R.astype(dtype)  # camera depth 0, ~1e-6, 5 (R orthonormal; t has z = 0)
    loss = lambda cam, X: jnp.sum(jnp.tanh(cam.project(X) * 1e-3))  # noqa: E731
    assert np.all(np.isfinite(cam.project(X)))
    g_cam, g_X = jax.grad(loss, argnums=(0, 1))(cam, X)
    for leaf in jax.tree_util.tree_leaves(g_cam) + [g_X]:
        assert np.all(np.isfinite(leaf))
    # an ordinary point is untouched by the far-field hold
    near = jnp.asarray([[0.3, -0.2]], dtype)
    x, y = near[0]
    r2 = x * x + y * y
    radial = 1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3
    want = [x * radial + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x),
            y * radial + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y]
    np.testing.assert_allclose(distort(near, cam.distortion)[0], want, rtol=1e-6)
