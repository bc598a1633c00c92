"""The Poisson solve against analytic shapes and SciPy's direct solve of the same system."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import spsolve_poisson

from octojax.errors import InputError
from octojax.skeleton import (
    RESULT_NOT_FINITE,
    PoissonParams,
    skeletal_points_from_masks,
    solve_poisson,
    solve_poisson_stack,
)


def _grid(n):
    yy, xx = np.mgrid[0:n, 0:n]
    return xx - n / 2 + 0.3, yy - n / 2 + 0.1  # off-centre: no accidental symmetry


def _disk(R):
    x, y = _grid(2 * R + 24)
    r = np.hypot(x, y)
    # Zero level at radius R: U = 0 at the first exterior pixel centres, r > R − 1/2.
    return r <= R - 0.5, (R**2 - r**2) / 4


def _rel(a, b, where):
    return np.abs(a - b)[where].max() / np.abs(b)[where].max()


def _rms_rel(a, b, where):
    return np.sqrt(np.mean((a - b)[where] ** 2) / np.mean(b[where] ** 2))


@pytest.mark.parametrize("R", [20, 50, 100])
def test_disk_matches_spsolve_and_analytic(R):
    mask, exact = _disk(R)
    sol = solve_poisson(jnp.asarray(mask, jnp.float32))
    U = np.asarray(sol.U)
    assert U.dtype == np.float32 and int(sol.result) == 0 and not bool(sol.empty)
    assert _rel(U, spsolve_poisson(mask), mask) < 1e-4
    assert np.all(U[~mask] == 0)
    # Discretisation-limited: the pixelated rim costs O(1/R) (measured: RMS 2.3 % at R = 20,
    # 0.9 % at 50, 0.5 % at 100).
    err = _rms_rel(U, exact, mask)
    assert err < 0.5 / R
    if R >= 50:
        assert err < 0.01


def test_iterations_nearly_independent_of_size():
    steps = [int(solve_poisson(jnp.asarray(_disk(R)[0], jnp.float32)).steps)
             for R in (20, 50, 100)]
    # R grows 5×; unpreconditioned CG's count would grow about as much (measured 13, 15, 21).
    assert max(steps) < 2 * min(steps) and max(steps) < 30


def test_ellipse_and_strip():
    x, y = _grid(220)
    a, b = 90.0, 45.0
    mask = (x / (a - 0.5)) ** 2 + (y / (b - 0.5)) ** 2 <= 1
    exact = (1 - x**2 / a**2 - y**2 / b**2) / (2 * (1 / a**2 + 1 / b**2))
    U = np.asarray(solve_poisson(jnp.asarray(mask, jnp.float32)).U)
    assert _rel(U, spsolve_poisson(mask), mask) < 1e-4
    assert _rms_rel(U, exact, mask) < 0.01
    # A long strip of 41 rows: the 5-point stencil is exact for the quadratic profile,
    # U = (k + 1)(41 − k)/2 for row k, away from the ends.
    strip = np.zeros((60, 400), bool)
    strip[5:46, 10:390] = True
    U = np.asarray(solve_poisson(jnp.asarray(strip, jnp.float32)).U)
    k = np.arange(41)
    np.testing.assert_allclose(U[5:46, 200], (k + 1) * (41 - k) / 2, rtol=2e-4)


def test_edge_cases():
    empty = solve_poisson(jnp.zeros((40, 50), jnp.float32))
    assert bool(empty.empty) and float(jnp.abs(empty.U).max()) == 0.0
    one = np.zeros((40, 50), np.float32)
    one[7, 9] = 1
    sol = solve_poisson(jnp.asarray(one))
    assert float(sol.U[7, 9]) == pytest.approx(0.25, rel=1e-4)
    assert float(jnp.abs(sol.U).sum()) == pytest.approx(0.25, rel=1e-4)
    # Touching the image border: outside the image counts as outside the mask.
    border = np.zeros((64, 80), bool)
    border[0:30, 0:45] = True
    border[40:64, 60:80] = True  # and a second component in the opposite corner
    U = np.asarray(solve_poisson(jnp.asarray(border, jnp.float32)).U)
    assert _rel(U, spsolve_poisson(border), border) < 1e-4
    assert np.all(np.isfinite(U))


def test_windowed_solve_and_stack():
    rng = np.random.default_rng(0)
    masks = np.zeros((2, 3, 120, 160), bool)
    yy, xx = np.mgrid[0:120, 0:160]
    for v in range(2):
        for t in range(3):
            cx, cy = rng.uniform(20, 140), rng.uniform(20, 100)
            masks[v, t] = np.hypot(xx - cx, yy - cy) < rng.uniform(8, 18)
    masks[1, 2] = False  # an empty frame in the stack
    sols = {b: solve_poisson_stack(masks, batch=b) for b in ("map", "vmap")}
    assert sols["map"].U.shape == (2, 3, 120, 160) and sols["map"].steps.shape == (2, 3)
    np.testing.assert_allclose(sols["map"].U, sols["vmap"].U, rtol=1e-5, atol=1e-5)
    assert bool(sols["map"].empty[1, 2]) and not bool(sols["map"].empty[0, 0])
    for v, t in ((0, 0), (1, 1)):
        ref = spsolve_poisson(masks[v, t])
        assert _rel(np.asarray(sols["map"].U[v, t]), ref, masks[v, t]) < 1e-4
    with pytest.raises(InputError, match="batch"):
        solve_poisson_stack(masks, batch="pmap")
    with pytest.raises(InputError, match="rtol"):
        PoissonParams(rtol=2.0)


@pytest.mark.parametrize("field, value", [
    ("rtol", 0.0), ("rtol", -1e-4), ("rtol", 1.0), ("max_steps", 0), ("max_steps", 10.0),
    ("levels", 0), ("levels", 13), ("levels", 4.0), ("smoothing", 0), ("omega", 0.0),
    ("omega", 1.5)])
def test_bad_params_name_the_field(field, value):
    PoissonParams()  # the defaults are valid
    with pytest.raises(InputError, match=f"PoissonParams.{field} must be"):
        PoissonParams(**{field: value})


@pytest.mark.parametrize("threshold", [-1.0, 0.0, math.inf, math.nan])
def test_bad_threshold_is_refused_before_the_solve(threshold):
    with pytest.raises(InputError, match="threshold"):
        skeletal_points_from_masks(np.ones((1, 8, 8), bool), threshold)


def test_gradients_wrt_rhs_and_soft_mask():
    x, y = _grid(48)
    soft = jnp.asarray(np.clip(16.5 - np.hypot(x, y), 0.0, 1.0))  # a disk with a soft rim
    w = jnp.asarray(np.random.default_rng(1).normal(size=soft.shape))
    rhs0 = jnp.ones_like(soft)
    params = PoissonParams(rtol=1e-10, max_steps=500)

    def f_rhs(rhs):
        return jnp.sum(w * solve_poisson(soft, params, rhs=rhs).U)

    def f_mask(m):
        return jnp.sum(w * solve_poisson(m, params).U)

    for f, z in ((f_rhs, rhs0), (f_mask, soft)):
        g = jax.grad(f)(z)
        assert np.all(np.isfinite(g))
        d = jnp.asarray(np.random.default_rng(2).normal(size=z.shape))
        if f is f_mask:
            d = d * (soft > 0)  # perturb the mask where it is defined
        eps = 1e-4
        fd = (f(z + eps * d) - f(z - eps * d)) / (2 * eps)
        assert float(jnp.sum(g * d)) == pytest.approx(float(fd), rel=1e-4)


def test_restriction_is_the_adjoint_of_prolongation():
    from octojax.skeleton.poisson import _prolong, _restrict

    rng = np.random.default_rng(3)
    c = jnp.asarray(rng.normal(size=(6, 10)))
    f = jnp.asarray(rng.normal(size=(12, 20)))
    assert float(jnp.sum(_prolong(c, (12, 20)) * f)) == pytest.approx(
        float(jnp.sum(c * _restrict(f))), rel=1e-12)


def _random_band_rows(rng, nbands, band, level):
    from octojax.skeleton.poisson import _level_rows

    shifts = jnp.asarray(rng.integers(-1, 2, nbands))
    return _level_rows(shifts, band, level)


@pytest.mark.parametrize(("band", "level"), [(8, 1), (8, 2), (8, 3), (4, 1), (2, 1)])
def test_banded_restriction_is_the_adjoint_of_prolongation(band, level):
    from octojax.skeleton.poisson import _prolong, _restrict

    rng = np.random.default_rng(4)
    rows = _random_band_rows(rng, 5, band, level)  # the coarse grid's band shifts
    hc = 5 * (band >> level)
    c = jnp.asarray(rng.normal(size=(hc, 7)))
    f = jnp.asarray(rng.normal(size=(2 * hc, 14)))
    assert float(jnp.sum(_prolong(c, f.shape, rows) * f)) == pytest.approx(
        float(jnp.sum(c * _restrict(f, rows))), rel=1e-12)


def _arm_masks():
    """Diagonal, bent and two-component masks; one lies along the columns (transposed)."""
    yy, xx = np.mgrid[0:150, 0:190]
    diag = np.abs(yy - 0.8 * xx - 10) < 9
    bent = (np.abs(yy - 75 - 0.5 * np.abs(xx - 95)) < 7) & (xx > 20) & (xx < 175)
    two = (np.hypot(xx - 40, yy - 40) < 20) | ((np.abs(xx - 150) < 6) & (yy > 60))
    steep = np.abs(xx - 0.3 * yy - 60) < 8  # touches the top and bottom border
    return np.stack([diag, bent, two, steep, np.zeros_like(diag)])


def test_band_plans_cover_the_mask():
    from octojax.skeleton.poisson import _group_plans

    masks = _arm_masks()
    for band in (4, 8, 16):
        groups = _group_plans(masks, band, 2)
        assert len(groups) <= 2  # both orientations share the groups
        seen = set()
        for nb, width, items in groups:
            for f, flip, plan in items:
                seen.add(f)
                m = masks[f].T if flip else masks[f]
                assert len(plan.offsets) <= nb and plan.width <= width
                assert np.all(plan.offsets % band == 0)
                assert np.all(np.abs(np.diff(plan.offsets)) <= band)
                covered = np.zeros_like(m)
                for k, off in enumerate(plan.offsets):
                    r = plan.row0 + k * band
                    covered[r:r + band, max(off, 0):off + plan.width] = True
                assert np.all(covered[m])
        assert seen == {0, 1, 2, 3}  # the empty frame has no plan


@pytest.mark.parametrize("max_groups", [1, 2])
def test_banded_stack_matches_spsolve(max_groups):
    masks = _arm_masks()
    sol = solve_poisson_stack(masks, max_groups=max_groups)
    single = solve_poisson_stack(masks, batch="vmap", max_groups=max_groups)
    np.testing.assert_allclose(sol.U, single.U, rtol=1e-5, atol=1e-5)
    for f in range(4):
        ref = spsolve_poisson(masks[f])
        U = np.asarray(sol.U[f])
        assert _rel(U, ref, masks[f]) < 1e-4 and np.all(U[~masks[f]] == 0)
        assert int(sol.result[f]) == 0 and not bool(sol.empty[f])
    assert bool(sol.empty[4]) and float(jnp.abs(sol.U[4]).max()) == 0.0


def test_a_nan_in_a_soft_mask_is_not_reported_as_converged():
    # a NaN in a soft mask (or its right-hand side) made U all NaN with result 0, "success"
    mask, _ = _disk(10)
    soft = mask.astype(np.float32)
    soft[10, 10] = np.nan
    sol = solve_poisson(jnp.asarray(soft))
    assert int(sol.result) == RESULT_NOT_FINITE
    assert int(solve_poisson(jnp.asarray(mask, jnp.float32)).result) == 0
