import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from scenes import random_points, random_rig

from octojax.errors import InputError
from octojax.geometry import triangulate
from octojax.geometry.refine import refine_calibration, robust_weights


def _perturbed(rig, rng, rot=0.01, trans=5.0, focal=0.02):
    c = rig.cameras
    V = c.focal.shape[0]
    return eqx.tree_at(
        lambda c: (c.rotation, c.translation, c.focal),
        c,
        (c.rotation + jnp.asarray(rng.normal(scale=rot, size=(V, 3))),
         c.translation + jnp.asarray(rng.normal(scale=trans, size=(V, 3))),
         c.focal * (1 + jnp.asarray(rng.normal(scale=focal, size=(V, 1))))),
    )


def test_known_points_recover_cameras():
    rng = np.random.default_rng(0)
    rig = random_rig(rng, V=3)
    X = random_points(rng, 60)
    obs = jnp.swapaxes(rig.project(X), 0, 1)  # (V, M, 2)
    init = _perturbed(rig, rng)
    ba = refine_calibration(init, obs, X, refine_points=False)
    np.testing.assert_allclose(ba.cameras.focal, rig.cameras.focal, rtol=1e-7)
    np.testing.assert_allclose(ba.cameras.translation, rig.cameras.translation, atol=1e-5)
    assert float(ba.rms.max()) < 1e-6


def test_bundle_adjustment_with_free_points_and_gauge():
    rng = np.random.default_rng(1)
    rig = random_rig(rng, V=3)
    X = random_points(rng, 80)
    obs = jnp.swapaxes(rig.project(X), 0, 1) + rng.normal(scale=0.3, size=(3, 80, 2))
    init = _perturbed(rig, rng, focal=0.0)
    X0 = triangulate(eqx.tree_at(lambda r: r.cameras, rig, init).P, jnp.swapaxes(obs, 0, 1))
    ba = refine_calibration(init, obs, X0, refine_intrinsics=False)
    # Gauge: camera 0's pose held; distance camera 0 – camera 1 held.
    np.testing.assert_allclose(ba.cameras.rotation[0], init.rotation[0])
    np.testing.assert_allclose(ba.cameras.translation[0], init.translation[0])
    b_init = np.linalg.norm(np.asarray(init.center[1] - init.center[0]))
    b_ba = np.linalg.norm(np.asarray(ba.cameras.center[1] - ba.cameras.center[0]))
    assert b_ba == pytest.approx(b_init, rel=1e-9)
    # Reprojection error drops to the noise level (σ√2 ≈ 0.42 px, less the fitted dof).
    before = np.sqrt(np.mean(np.sum((np.asarray(
        eqx.filter_vmap(lambda c: c.project(X0))(init)) - np.asarray(obs)) ** 2, -1)))
    assert before > 2.0
    assert float(ba.rms.max()) < 0.45


def test_robust_loss_resists_outliers():
    rng = np.random.default_rng(2)
    rig = random_rig(rng, V=2)
    X = random_points(rng, 60)
    obs = np.asarray(jnp.swapaxes(rig.project(X), 0, 1)).copy()
    obs[0, :6] += 40.0  # 10 % gross outliers in view 0
    init = _perturbed(rig, rng, focal=0.0)
    err = {}
    for loss in ("linear", "cauchy"):
        ba = refine_calibration(init, obs, X, refine_points=False, refine_intrinsics=False,
                                loss=loss, loss_scale=1.0)
        err[loss] = float(np.linalg.norm(np.asarray(ba.cameras.center - rig.cameras.center)))
    assert err["cauchy"] < 0.2 * err["linear"]


def test_visibility_mask_and_robust_weights():
    rng = np.random.default_rng(3)
    rig = random_rig(rng, V=2)
    X = random_points(rng, 30)
    obs = np.asarray(jnp.swapaxes(rig.project(X), 0, 1)).copy()
    obs[1, :10] = np.nan  # not seen by camera 1
    ba = refine_calibration(rig.cameras, obs, X, refine_points=False, refine_intrinsics=False)
    assert np.all(np.isfinite(np.asarray(ba.cameras.translation)))
    assert float(ba.rms.max()) < 1e-6
    w = np.asarray(robust_weights(jnp.array([0.0, 0.5, 4.0, 100.0]), "huber", 1.0))
    np.testing.assert_allclose(w[:2], 1.0)
    assert 0 < w[3] < w[2] < 1


def test_bad_inputs():
    rng = np.random.default_rng(4)
    rig = random_rig(rng, V=2)
    X = random_points(rng, 10)
    obs = jnp.swapaxes(rig.project(X), 0, 1)
    with pytest.raises(InputError, match="V = 2"):
        refine_calibration(rig.cameras, obs[:1], X)
    with pytest.raises(InputError, match="points_world"):
        refine_calibration(rig.cameras, obs, X[:5])
    with pytest.raises(InputError, match="loss"):
        refine_calibration(rig.cameras, obs, X, loss="tukey")

    bad = np.array(obs).copy()
    bad[1, 3] = np.nan
    with pytest.raises(InputError, match="camera 1, point 3"):
        refine_calibration(rig.cameras, bad, X, visible=np.ones((2, 10), bool))
    shuffled = np.array(obs)[:, rng.permutation(10)]
    with pytest.raises(InputError, match="refine_calibration: Levenberg.*did not converge"):
        refine_calibration(rig.cameras, shuffled, X, refine_points=False, max_steps=3)


def test_camera_without_observations_has_nan_rms():
    rng = np.random.default_rng(7)
    rig = random_rig(rng, V=3)
    X = random_points(rng, 20)
    obs = np.array(jnp.swapaxes(rig.project(X), 0, 1))
    obs[2] = np.nan
    rms = np.asarray(refine_calibration(rig.cameras, obs, X, refine_points=False).rms)
    assert rms[0] < 1e-6 and rms[1] < 1e-6 and np.isnan(rms[2])


@pytest.mark.parametrize("options", [{"loss_scale": 0.0}, {"loss_scale": float("nan")},
                                     {"max_steps": 0}])
def test_refine_calibration_refuses_parameters_that_cannot_refine(options):
    rng = np.random.default_rng(4)
    rig = random_rig(rng, V=2)
    X = random_points(rng, 10)
    obs = jnp.swapaxes(rig.project(X), 0, 1)
    with pytest.raises(InputError, match=next(iter(options))):
        refine_calibration(rig.cameras, obs, X, refine_points=False, throw=False, **options)
