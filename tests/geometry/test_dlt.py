import numpy as np
import optimistix as optx
import pytest
from scenes import random_points, random_rig, same_up_to_scale

from octojax.errors import InputError
from octojax.geometry import (
    Camera,
    calibrate_dlt,
    dlt_coefficients,
    normalize_projection,
    projection_from_dlt_coefficients,
)
from octojax.geometry.refine import fit_camera


@pytest.mark.parametrize("V", [2, 4])
def test_dlt_recovers_projection_noise_free(V):
    rng = np.random.default_rng(V)
    rig = random_rig(rng, V=V)
    X = random_points(rng, 30)
    x = np.asarray(rig.project(X))
    for v in range(V):
        P = calibrate_dlt(X, x[:, v])
        assert same_up_to_scale(rig.P[v], P) < 1e-8
        # Returned scale: positive determinant, unit depth row.
        assert np.linalg.det(np.asarray(P)[:, :3]) > 0
        assert np.linalg.norm(np.asarray(P)[2, :3]) == pytest.approx(1.0)


def test_dlt_minimum_six_points():
    rng = np.random.default_rng(0)
    rig = random_rig(rng, V=1)
    X = random_points(rng, 6)
    P = calibrate_dlt(X, rig.project(X)[:, 0])
    assert same_up_to_scale(rig.P[0], P) < 1e-7


def test_dlt_coefficients_round_trip():
    rng = np.random.default_rng(1)
    rig = random_rig(rng, V=3)
    L = dlt_coefficients(rig.P)
    assert L.shape == (3, 11)
    np.testing.assert_allclose(projection_from_dlt_coefficients(L), normalize_projection(rig.P),
                               rtol=1e-12, atol=1e-12)
    # The DLT form: u = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1).
    X = np.array([10.0, -20.0, 30.0])
    L0 = np.asarray(L[0])
    u = (L0[0:3] @ X + L0[3]) / (L0[8:11] @ X + 1)
    assert u == pytest.approx(float(rig.project(X)[0, 0]))


def test_dlt_bad_inputs():
    rng = np.random.default_rng(2)
    rig = random_rig(rng, V=1)
    X = random_points(rng, 12)
    x = np.asarray(rig.project(X))[:, 0]
    with pytest.raises(InputError, match="at least 6"):
        calibrate_dlt(X[:5], x[:5])
    with pytest.raises(InputError, match="coplanar"):
        Xp = X.copy()
        Xp[:, 2] = 0.0
        calibrate_dlt(Xp, x)
    with pytest.raises(InputError, match="collinear"):
        calibrate_dlt(np.outer(np.arange(12.0), [1.0, 2.0, 3.0]), x)
    with pytest.raises(InputError, match="NaN"):
        bad = x.copy()
        bad[3, 1] = np.nan
        calibrate_dlt(X, bad)
    with pytest.raises(InputError, match="12 points but `points_image` has 11"):
        calibrate_dlt(X, x[:11])
    with pytest.raises(InputError, match=r"points_world.*\(\.\.\., 3\)"):
        calibrate_dlt(X[:, :2], x)
    with pytest.raises(InputError, match="principal plane"):
        P = np.asarray(rig.P[0]).copy()
        P[2, 3] = 0.0
        dlt_coefficients(P)


def test_fit_camera_recovers_distorted_camera():
    rng = np.random.default_rng(3)
    rig = random_rig(rng, V=1, distortion=True)
    true = rig[0]
    true = Camera(true.focal, true.principal, true.rotation, true.translation, 0.0,
                  true.distortion.at[4].set(0.0))
    X = random_points(rng, 80)
    x = true.project(X)
    # Noise-free: LM with distortion reaches the true camera.
    fit = fit_camera(X, x, distortion="full")
    assert float(fit.rms) < 1e-6
    np.testing.assert_allclose(fit.camera.focal, true.focal, rtol=1e-6)
    np.testing.assert_allclose(fit.camera.distortion[:4], true.distortion[:4], atol=1e-6)
    # Without the distortion model the fit is visibly worse: the refinement is doing work.
    assert float(fit_camera(X, x).rms) > 100 * float(fit.rms)
    # Noisy: RMS near the noise level (σ√2 for 2-D errors, minus fitted dof).
    xn = x + rng.normal(scale=0.3, size=x.shape)
    noisy = fit_camera(X, xn, distortion="radial")
    assert 0.3 < float(noisy.rms) < 0.45
    with pytest.raises(InputError, match="distortion"):
        fit_camera(X, x, distortion="fisheye")


def test_fit_camera_not_converging_raises_input_error():
    rng = np.random.default_rng(6)
    cam = random_rig(rng, V=1)[0]
    X = random_points(rng, 30)
    x = np.asarray(cam.project(X))[rng.permutation(30)]  # rows no longer match
    with pytest.raises(InputError, match="did not converge.*rows of `points_image`"):
        fit_camera(X, x, max_steps=5)
    assert fit_camera(X, x, max_steps=5, throw=False).result != optx.RESULTS.successful


def test_fit_camera_intrinsics_std_predicts_the_spread_of_refits():
    # The linearised standard errors must match how far K actually scatters over noisy refits
    # of the same object, and grow when the object is nearly flat (a small RMS either way).
    rng = np.random.default_rng(11)
    cam = random_rig(rng, V=1)[0]
    X = random_points(rng, 25)
    x = np.asarray(cam.project(X))
    truth = np.concatenate([np.asarray(cam.focal), np.asarray(cam.principal)])
    errors, stds = [], []
    for _ in range(40):
        fit = fit_camera(X, x + rng.normal(scale=0.5, size=x.shape))
        errors.append(np.concatenate([fit.camera.focal, fit.camera.principal]) - truth)
        stds.append(np.asarray(fit.intrinsics_std))
    spread, predicted = np.std(errors, axis=0), np.mean(stds, axis=0)
    assert np.all(predicted > 0)
    np.testing.assert_allclose(spread / predicted, 1.0, atol=0.45)
    flat = X * np.array([1.0, 1.0, 0.01]) + np.array([0.0, 0.0, 1.0]) * np.mean(X[:, 2])
    xf = np.asarray(cam.project(flat)) + rng.normal(scale=0.5, size=x.shape)
    fit_flat = fit_camera(flat, xf, max_steps=1000)
    assert float(fit_flat.rms) < 1.0  # fitted as well ...
    assert np.min(np.asarray(fit_flat.intrinsics_std)[:2]) > 5 * np.max(predicted[:2])  # ... K not
    # with distortion terms free (and masked ones zero) the errors stay finite and positive
    fit_r = fit_camera(X, x + rng.normal(scale=0.5, size=x.shape), distortion="radial")
    assert np.all(np.isfinite(fit_r.intrinsics_std)) and np.all(fit_r.intrinsics_std > 0)
