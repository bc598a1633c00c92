"""Thinning, pruning, junctions and the Euler number (paper §3.2.2 preprocessing)."""

import jax
import numpy as np
import pytest
import scipy.ndimage as ndi
import skimage.measure
import skimage.morphology
from skimage.draw import line

from octojax.skeleton.strokes import euler_number, junction_points, prune, thin


def blobs(seed, shape=(48, 64), sigma=2.5):
    rng = np.random.default_rng(seed)
    return ndi.gaussian_filter(rng.random(shape), sigma) > 0.5


@pytest.mark.parametrize("seed", range(6))
def test_thin_equals_scikit_image(seed):
    image = blobs(seed)
    np.testing.assert_array_equal(np.asarray(thin(image)), skimage.morphology.thin(image))


@pytest.mark.parametrize("seed", range(6))
def test_euler_number_equals_scikit_image(seed):
    image = blobs(seed, sigma=1.5)
    assert int(euler_number(image)) == skimage.measure.euler_number(image, connectivity=2)


def test_thin_edge_cases():
    empty = np.zeros((5, 7), bool)
    assert not np.asarray(thin(empty)).any()
    one = empty.copy()
    one[2, 3] = True
    np.testing.assert_array_equal(np.asarray(thin(one)), one)
    border = np.ones((4, 9), bool)  # touches every border
    assert np.asarray(thin(border)).sum() >= 1


def test_prune_cuts_short_branches_and_keeps_long_strokes():
    image = np.zeros((50, 60), bool)
    rr, cc = line(25, 5, 25, 55)
    image[rr, cc] = True  # the main stroke, 51 px
    main = image.copy()
    rr, cc = line(26, 15, 29, 15)
    image[rr, cc] = True  # a 4 px branch 10 px from an end (a plain peel-and-regrow keeps it)
    rr, cc = line(26, 30, 31, 30)
    image[rr, cc] = True  # a 6 px branch in the middle
    rr, cc = line(26, 42, 40, 42)
    image[rr, cc] = True  # a 15 px branch: kept
    image[5:7, 5:7] = True  # a speck
    out = np.asarray(prune(thin(image), 8))
    assert out[main].all()  # the main stroke keeps its full length, ends included
    assert not out[26:32, 15].any() and not out[26:32, 30].any()
    assert out[26:41, 42].all()
    assert not out[:10, :10].any()
    ring = np.zeros((30, 30), bool)
    ring[5, 5:25] = ring[24, 5:25] = ring[5:25, 5] = ring[5:25, 24] = True
    np.testing.assert_array_equal(np.asarray(prune(ring, 8)), ring)  # a loop has no end
    junction = np.asarray(junction_points(thin(image)))
    assert junction[24:27, 41:44].any() and junction.sum() <= 12


def test_kernels_vmap_equals_loop():
    stack = np.stack([blobs(s) for s in range(3)])
    batched = np.asarray(jax.vmap(lambda m: prune(thin(m), 6))(stack))
    for i, m in enumerate(stack):
        np.testing.assert_array_equal(batched[i], np.asarray(prune(thin(m), 6)))
