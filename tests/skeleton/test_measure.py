"""The skeletal measure: the disk formula, NaN-free values and gradients, medial ridges."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree
from skimage import data, measure, morphology

from octojax.skeleton import skeletal_measure, skeletal_points, solve_poisson, solve_poisson_stack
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
    cases = [np.zeros((20, 24), np.float32), np.pad(np.ones((1, 1), np.float32), 5),
             np.pad(np.ones((6, 30), np.float32), 4)]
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
