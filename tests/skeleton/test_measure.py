"""The skeletal measure: the disk formula, NaN-free values and gradients, medial ridges."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree
from skimage import data, measure, morphology

from octojax.errors import InputError
from octojax.skeleton import (
    ridge_maxima,
    skeletal_measure,
    skeletal_points,
    skeletal_points_and_solution,
    skeletal_points_from_masks,
    solve_poisson,
    solve_poisson_stack,
)
from octojax.synth import make_scene


def test_disk_formula():
    R = 60
    n = 2 * R + 24
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - n / 2 + 0.3, yy - n / 2 + 0.1)
    mask = r <= R - 0.5
    U = solve_poisson(jnp.asarray(mask, jnp.float32)).U
    kappa, kt = (np.asarray(a) for a in skeletal_measure(U))
    ring = (r > 0.3 * R) & (r < 0.8 * R)  # away from the centre and the rim
    exact = (R**2 - r**2) / (2 * r**2)
    rel = np.abs(kt[ring] / exact[ring] - 1)
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.05  # max 7 % by the rim
    np.testing.assert_allclose(kappa[ring], 1 / r[ring], rtol=0.05)
    assert np.all(kt[~mask] == 0)


def test_nan_free_values_and_gradients():
    # an empty image, a single pixel, a thin strip: one shape (one compilation of each)
    cases = [np.zeros((14, 38), np.float32),
             np.pad(np.ones((1, 1), np.float32), ((6, 7), (18, 19))),
             np.pad(np.ones((6, 30), np.float32), 4)]
    assert {c.shape for c in cases} == {(14, 38)}
    for m in cases:
        U = solve_poisson(jnp.asarray(m)).U
        k, kt = skeletal_measure(U)
        assert np.all(np.isfinite(k)) and np.all(np.isfinite(kt))
        g = jax.grad(lambda u: jnp.sum(skeletal_measure(u)[1] ** 2))(U)
        assert np.all(np.isfinite(g))
        g = jax.grad(lambda m: jnp.sum(skeletal_measure(solve_poisson(m).U)[1]))(jnp.asarray(m))
        assert np.all(np.isfinite(g))


def _centreline_distances(scene, threshold):
    sol = solve_poisson_stack(scene.masks)
    out = []
    V, T = scene.masks.shape[:2]
    for v in range(V):
        for t in range(T):
            U = sol.U[v, t]
            _, kt = skeletal_measure(U)
            pts = np.argwhere(np.asarray(skeletal_points(kt, scene.masks[v, t], threshold,
                                                         U=U)))[:, ::-1]
            b = scene.backbone2d[v, t]
            dense = np.concatenate([np.linspace(b[i], b[i + 1], 10) for i in range(len(b) - 1)])
            out.append(cKDTree(dense).query(pts)[0])
    return np.concatenate(out)


@pytest.mark.parametrize("preset", ["reach", "curl", "swing"])
def test_synthetic_arm_points_on_true_centreline(preset):
    scene = make_scene(preset, "medium", frames=3, seed=5)
    for threshold in (1.0, 4.0):
        d = _centreline_distances(scene, threshold)
        assert len(d) > 300
        assert np.mean(d <= 1.5) >= 0.95  # measured 0.96–1.00 at 640×480


def test_real_silhouettes_horse_and_worm(shared_data):
    horse = ~data.horse()  # skimage's horse is dark on white
    worm_files = sorted((shared_data / "worm_wormtracer" / "masks").glob("WT*.png"))[::125]
    shapes = [("horse", horse)]
    for f in worm_files:
        m = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127
        lab = measure.label(m)  # keep the worm, drop debris blobs
        shapes.append((f.name, lab == np.bincount(lab.ravel())[1:].argmax() + 1))
    for name, mask in shapes:
        U = solve_poisson(jnp.asarray(mask, jnp.float32)).U
        _, kt = skeletal_measure(U)
        pts = np.asarray(skeletal_points(kt, mask, 2.0, U=U))
        assert pts.sum() > 50 and np.all(mask[pts]), name
        d = distance_transform_edt(~morphology.medial_axis(mask))[pts]
        if name == "horse":
            # A blobby shape: the Poisson ridge is smoother than the medial axis in the body.
            assert np.mean(d <= 1.5) > 0.75 and np.mean(d <= 3.0) > 0.9, name
        else:
            assert np.mean(d <= 1.5) > 0.97, name


def _border_cases():
    H, W = 30, 40
    yy, xx = np.mgrid[0:H, 0:W]
    arm = (np.abs(yy - 15 - 0.2 * xx) <= 6 - 0.1 * xx) & (xx < 35)  # enters from the left
    column = np.zeros((9, 13), bool)
    column[:, 0] = True  # a one-pixel line along the border
    return [arm, column, np.ones((1, 1), bool), np.ones((1, 7), bool), np.ones((6, 5), bool)]


@pytest.mark.parametrize("case", range(5))
def test_border_pixels_as_in_a_larger_image(case):
    # U is 0 beyond the grid (the solve's boundary condition), so a mask touching the border
    # has the same U as that mask inside a larger image: κ, κ̃ and the ridge must not change.
    mask = _border_cases()[case]
    U = solve_poisson(jnp.asarray(mask, jnp.float64)).U
    k, kt = skeletal_measure(U)
    Up = jnp.pad(U, 3)
    kp, ktp = (a[3:-3, 3:-3] for a in skeletal_measure(Up))
    np.testing.assert_allclose(np.asarray(k), np.asarray(kp), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(kt), np.asarray(ktp), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(ridge_maxima(U, kt)),
                                  np.asarray(ridge_maxima(Up, jnp.pad(kt, 3)))[3:-3, 3:-3])
    g = jax.grad(lambda m: jnp.sum(skeletal_measure(solve_poisson(m).U)[1]))(
        jnp.asarray(mask, jnp.float64))
    assert np.all(np.isfinite(np.asarray(g)))


def test_single_pixel_image_is_a_skeletal_point():
    # one pixel is its own medial axis, on the border or not (it was κ̃ = 0 in a 1 × 1 image)
    for shape in ((1, 1), (5, 6)):
        mask = np.zeros(shape, bool)
        mask[0, 0] = True
        assert np.asarray(skeletal_points_from_masks(mask)).sum() == 1, shape
    # a one-row image: the whole row is the ridge, as for a one-pixel line inside an image
    row = np.asarray(skeletal_points_from_masks(np.ones((1, 7), bool)))
    line = np.asarray(skeletal_points_from_masks(np.pad(np.ones((1, 7), bool), 3)))[3:-3, 3:-3]
    np.testing.assert_array_equal(row, line)


def test_integer_masks_are_masks():
    # 0/255 masks (PNG files) gave U = NaN with result SUCCESS and no points, silently
    mask = np.zeros((20, 30), bool)
    mask[5:14, 3:25] = True
    expected = np.asarray(skeletal_points_from_masks(mask))
    assert expected.sum() > 0
    for m in (mask.astype(np.uint8) * 255, mask.astype(np.int32) * 7):
        points, solution = skeletal_points_and_solution(m)
        np.testing.assert_array_equal(np.asarray(points), expected)
        assert np.all(np.isfinite(np.asarray(solution.U)))
        U = solve_poisson(jnp.asarray(m)).U
        np.testing.assert_allclose(np.asarray(U), np.asarray(solve_poisson(mask).U))
    for bad in (mask * 255.0, np.where(mask, np.nan, 0.0), -mask.astype(float)):
        with pytest.raises(InputError, match="masks"):
            skeletal_points_from_masks(bad)


def test_parameters_out_of_range_are_refused():
    one = np.pad(np.ones((3, 1)), 4)
    U = solve_poisson(jnp.asarray(one)).U
    # grad_floor = 0 gave κ = NaN beside the line's middle pixel (∇U = 0 there exactly)
    for grad_floor in (0.0, -1e-6, np.nan, np.inf):
        with pytest.raises(InputError, match="grad_floor"):
            skeletal_measure(U, grad_floor)
    _, kt = skeletal_measure(U)
    # a threshold ≤ 0 took the whole silhouette, NaN none of it
    for threshold in (0.0, -1.0, np.nan, np.inf, True, "2", None):  # bools, strings: wrong type
        with pytest.raises(InputError, match="threshold"):
            skeletal_points(kt, one, threshold)
    # traced values (a vmapped sweep over thresholds, a traced floor) pass unchecked
    jax.vmap(lambda t: skeletal_points(kt, one, t, U=U))(jnp.array([1.0, 2.0]))
    jax.jit(skeletal_measure)(U, 1e-6)


@pytest.mark.parametrize("width", [1, 3])
def test_thin_vertical_strip_float32_as_transposed(width):
    # float32 (the pipeline's U): across a vertical strip uxy = 0 and λ ≈ uxx, so the ridge
    # normal (uxy, λ − uxx) was rounding noise, often along the strip: points were lost
    # (32 of 48 for width 1) where the same strip lying horizontally kept them all
    mask = np.zeros((60, 30), bool)
    mask[5:55, 15 - width // 2 : 15 - width // 2 + width] = True
    points = np.asarray(skeletal_points_from_masks(mask))
    np.testing.assert_array_equal(points, np.asarray(skeletal_points_from_masks(mask.T)).T)
    np.testing.assert_array_equal(points, np.asarray(skeletal_points_from_masks(mask * 1.0)))
