"""Levenberg–Marquardt refinement of cameras (paper §3.3; Hartley & Zisserman 2004, §7.2, A6).

- :func:`fit_camera`: one camera from a calibration object — DLT, RQ split into K, R, t, then
  LM on the reprojection error, lens distortion optional.
- :func:`refine_calibration`: bundle adjustment of V cameras (and optionally the 3D points)
  from 2D observations, with a robust loss and the gauge fixed.

Both optimise deltas of the camera fields with ``optimistix.least_squares`` and
``LevenbergMarquardt`` (the bundle adjustment as one flat vector, its Jacobian built once per
step by forward mode: :func:`_with_jacobian`). Parameters are scaled inside the residual
(focal lengths and the principal point by the mean focal length, translations by the scene
size) so that one damping parameter suits them all.

Extending the residuals: :func:`refine_calibration` takes ``extra_residuals(cameras, points)``
returning a PyTree of additional residuals (e.g. backbone-curve terms from the reconstruction);
they are optimised jointly with the reprojection terms.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Bool, Float, Int

from octojax.errors import InputError
from octojax.geometry._checks import check_finite, check_trailing_shape, is_concrete
from octojax.geometry.camera import Camera, rotation_matrix
from octojax.geometry.dlt import calibrate_dlt

Distortion = Literal["none", "radial", "radial3", "full"]
Loss = Literal["linear", "huber", "cauchy"]

_DISTORTION_MASKS = {
    "none": (0, 0, 0, 0, 0),
    "radial": (1, 1, 0, 0, 0),
    "radial3": (1, 1, 0, 0, 1),
    "full": (1, 1, 1, 1, 1),
}
_EXTRINSIC = ("rotation", "translation")
_INTRINSIC = ("focal", "principal")


def _distortion_mask(distortion: str):
    if distortion not in _DISTORTION_MASKS:
        raise InputError(
            f"`distortion` must be one of {sorted(_DISTORTION_MASKS)}; got {distortion!r}."
        )
    return jnp.asarray(_DISTORTION_MASKS[distortion])


def robust_weights(sq_norm, loss: Loss, scale: float):
    """Factor ``sqrt(ρ(s)/s)`` applied to a residual of squared norm ``s·scale²``.

    Huber: ρ(s) = s for s ≤ 1, 2√s − 1 beyond; Cauchy: ρ(s) = log(1 + s). NaN-safe at s = 0.
    """
    if loss == "linear":
        return jnp.ones_like(sq_norm)
    s = sq_norm / (scale * scale)
    small = s < 1e-12
    s_safe = jnp.where(small, 1.0, s)
    if loss == "huber":
        rho = jnp.where(s_safe <= 1.0, s_safe, 2.0 * jnp.sqrt(s_safe) - 1.0)
    elif loss == "cauchy":
        rho = jnp.log1p(s_safe)
    else:
        raise InputError(f"`loss` must be 'linear', 'huber' or 'cauchy'; got {loss!r}.")
    return jnp.where(small, 1.0, jnp.sqrt(rho / s_safe))


def _scales(camera: Camera, scene_scale):
    f = jnp.mean(camera.focal)
    return {
        "focal": f,
        "principal": f,
        "skew": f,
        "rotation": 1.0,
        "translation": scene_scale,
        "distortion": 1.0,
    }


def _apply(camera: Camera, delta: dict, scales: dict, dist_mask) -> Camera:
    """camera + scaled deltas, for the fields present in ``delta``."""
    names = tuple(delta)

    def get(c):
        return tuple(getattr(c, n) for n in names)

    new = []
    for n in names:
        d = delta[n] * scales[n]
        if n == "distortion":
            d = d * dist_mask
        new.append(getattr(camera, n) + d)
    return eqx.tree_at(get, camera, tuple(new))


class CameraFit(eqx.Module):
    """Result of :func:`fit_camera`.

    ``camera``: the refined camera; ``rms``: RMS reprojection error (pixels) over the points;
    ``residuals`` (N, 2): projected − observed pixels; ``num_steps``; ``result``: optimistix
    result code (``optimistix.RESULTS.successful`` when converged); ``intrinsics_std`` (4,):
    standard errors of fx, fy, cx, cy (pixels), linearised at the fit from the residuals,
    σ² (JᵀJ)⁻¹ with σ² = Σ r² / (2N − free parameters) (Hartley & Zisserman 2004, §5.2.3).
    A small RMS says the points are fitted, not that K is known: a nearly flat object, or
    one that fills little of the view, leaves K uncertain by tens of percent at an RMS of
    half a pixel, and this is how large that is.
    """

    camera: Camera
    rms: Float[Array, ""]
    residuals: Float[Array, "N 2"]
    num_steps: Int[Array, ""]
    result: optx.RESULTS
    intrinsics_std: Float[Array, " 4"]


def fit_camera(
    points_world: Float[Array, "N 3"],
    points_image: Float[Array, "N 2"],
    *,
    distortion: Distortion = "none",
    fix_skew: bool = True,
    max_steps: int = 200,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    throw: bool = True,
) -> CameraFit:
    """Calibrate one camera from N ≥ 6 non-coplanar 3D–2D correspondences.

    DLT (:func:`calibrate_dlt`), RQ decomposition, then Levenberg–Marquardt on the pixel
    reprojection error over focal lengths, principal point, pose and the chosen distortion
    terms: ``"none"``, ``"radial"`` (k1, k2), ``"radial3"`` (k1, k2, k3) or ``"full"``
    (k1, k2, p1, p2, k3). ``fix_skew`` holds the skew at 0 (OpenCV's model). ``throw``: raise
    :class:`InputError` when LM does not converge; with False inspect ``result``.
    """
    _distortion_mask(distortion)
    P = calibrate_dlt(points_world, points_image)
    X, x = jnp.asarray(points_world), jnp.asarray(points_image)
    cam0 = Camera.from_projection(P)
    if fix_skew:
        cam0 = eqx.tree_at(lambda c: c.skew, cam0, jnp.zeros_like(cam0.skew))
    fit = _fit_camera(cam0, X, x, distortion, fix_skew, max_steps, rtol, atol)
    if throw:
        _check_converged(fit.result, "fit_camera", fit.rms)
    return fit


def _check_converged(result, what: str, rms, hint: str = "") -> None:
    """Raise :class:`InputError` on the host when a (concrete) solver result is a failure."""
    ok = result == optx.RESULTS.successful
    if is_concrete(ok) and not bool(ok):
        raise InputError(
            f"{what}: Levenberg–Marquardt did not converge ({optx.RESULTS[result]}; RMS"
            f" {np.round(np.asarray(rms, float), 3).tolist()} px{hint}). Check that the rows of"
            " `points_image` match the rows of `points_world` (the same point order in every"
            " camera), that the points are neither collinear nor nearly flat, and that the"
            " initial cameras are roughly right."
        )


@eqx.filter_jit
def _fit_camera(cam0, X, x, distortion, fix_skew, max_steps, rtol, atol):
    mask = _distortion_mask(distortion)
    scene = jnp.linalg.norm(cam0.translation) + jnp.std(X)
    scales = _scales(cam0, scene)
    fields = list(_INTRINSIC + _EXTRINSIC) + ([] if fix_skew else ["skew"])
    if distortion != "none":
        fields.append("distortion")
    y0 = {n: jnp.zeros_like(getattr(cam0, n)) for n in fields}

    def residuals(y, _):
        return _apply(cam0, y, scales, mask).project(X) - x

    sol = optx.least_squares(
        residuals, optx.LevenbergMarquardt(rtol=rtol, atol=atol), y0,
        max_steps=max_steps, throw=False,
    )
    cam = _apply(cam0, sol.value, scales, mask)
    r = cam.project(X) - x
    std = _intrinsics_std(lambda y: residuals(y, None), sol.value, scales["focal"])
    return CameraFit(cam, jnp.sqrt(jnp.mean(jnp.sum(r * r, -1))), r, sol.stats["num_steps"],
                     sol.result, std)


def _intrinsics_std(residuals, y, focal_scale):
    """Linearised standard errors of (fx, fy, cx, cy) in pixels at the solution ``y`` (a dict
    of scaled deltas); see :class:`CameraFit`."""
    flat, unravel = ravel_pytree(jax.lax.stop_gradient(y))
    r, J = _value_and_jacobian(lambda f: residuals(unravel(f)).reshape(-1), flat)  # (2N, p)
    # fx, fy, cx, cy in that order: ravel_pytree takes the keys sorted, focal before principal
    intrinsic = np.concatenate([np.full(np.size(y[n]), n in _INTRINSIC) for n in sorted(y)])
    free = jnp.sum(J * J, axis=0) > 0  # masked distortion terms have zero columns
    dof = jnp.maximum(r.size - jnp.sum(free), 1)
    H = J.T @ J + jnp.diag(jnp.where(free, 0.0, 1.0))
    cov = jnp.linalg.inv(H) * (r @ r / dof)
    return jnp.sqrt(jnp.clip(jnp.diag(cov)[intrinsic], 0.0)) * focal_scale


class BundleAdjustment(eqx.Module):
    """Result of :func:`refine_calibration`.

    ``cameras``: refined, batched (V, …); ``points_world`` (M, 3); ``rms`` (V,): RMS
    reprojection error per camera over its visible observations (pixels, no robust weight;
    NaN for a camera with none);
    ``residuals`` (V, M, 2), zero where not visible; ``num_steps``; ``result``.
    """

    cameras: Camera
    points_world: Float[Array, "M 3"]
    rms: Float[Array, " V"]
    residuals: Float[Array, "V M 2"]
    num_steps: Int[Array, ""]
    result: optx.RESULTS


def refine_calibration(
    cameras: Camera,
    points_image: Float[Array, "V M 2"] | None,
    points_world: Float[Array, "M 3"] | None,
    visible: Bool[Array, "V M"] | None = None,
    *,
    refine_points: bool = True,
    refine_intrinsics: bool = True,
    distortion: Distortion = "none",
    loss: Loss = "huber",
    loss_scale: float = 2.0,
    extra_residuals: Callable[[Camera, Array], object] | None = None,
    max_steps: int = 200,
    rtol: float = 1e-9,
    atol: float = 1e-9,
    throw: bool = True,
    jacobian_scaling: bool = False,
    hold_gauge: bool = True,
) -> BundleAdjustment:
    """Bundle adjustment: refine V cameras (and the 3D points) to fit 2D observations.

    Parameters
    ----------
    cameras : Camera, batched (V, …)
        Initial cameras (e.g. ``Rig.cameras``).
    points_image : (V, M, 2) array, or None
        Observed (distorted) pixels of M points in V views; NaN allowed where not visible.
        None (with ``points_world`` None): no points, only ``extra_residuals`` (e.g. the
        backbone residuals of :func:`octojax.refine.refine_rig`); the gauge is then fixed as
        with ``refine_points=True``.
    points_world : (M, 3) array, or None
        Initial 3D points (e.g. from :func:`triangulate`), or the known points of a
        calibration object with ``refine_points=False``.
    visible : (V, M) bool array, optional
        Which observations exist. Default: the finite entries of ``points_image``.
    refine_points : bool
        True: points are free; the gauge is fixed by holding camera 0's pose and the
        distance between cameras 0 and 1 (the scale), unless ``hold_gauge`` is False.
        False: points are known and fix the gauge themselves.
    refine_intrinsics : bool
        Refine focal lengths and principal points (skew stays fixed).
    distortion : "none" | "radial" | "radial3" | "full"
        Which distortion coefficients are free.
    loss, loss_scale : robust loss on each observation's pixel error (scale in pixels).
    extra_residuals : callable, optional
        ``f(cameras, points_world) -> PyTree`` of additional residuals. The fit is jitted
        with ``f`` static: pass an :class:`equinox.Module` holding its data as fields (they are
        traced, and a second call with the same shapes reuses the compiled fit); a closure
        over arrays bakes them in as constants and recompiles on every call.
    throw : bool
        Raise :class:`InputError` when the solver fails; with False inspect ``result``.
    jacobian_scaling : bool
        Rescale every parameter by its column norm of the initial Jacobian (Marquardt's
        scaling, fixed at the start; one more Jacobian in the compiled fit). Much faster
        convergence when free points and cameras meet (``refine_rig(method="curves")``).
    hold_gauge : bool
        With free points, hold camera 0's pose and the 0–1 distance (the gauge). False when
        ``extra_residuals`` fix the gauge themselves (known calibration points inside them,
        as ``refine_rig(method="curves")`` puts them).
    """
    V = np.shape(cameras.focal)[0] if np.ndim(cameras.focal) == 2 else 0
    if (points_image is None) != (points_world is None):
        raise InputError("give both `points_image` and `points_world`, or neither.")
    if points_world is None:
        if extra_residuals is None:
            raise InputError("without points, `extra_residuals` must give the residuals.")
        points_image, points_world, refine_points = np.zeros((max(V, 1), 0, 2)), np.zeros(
            (0, 3)), True
    check_trailing_shape("points_world", points_world, (3,), min_ndim=2)
    check_trailing_shape("points_image", points_image, (2,), min_ndim=3)
    if V < 1 or np.ndim(points_image) != 3 or np.shape(points_image)[0] != V:
        raise InputError(
            f"`points_image` must have shape (V, M, 2) with V = {V} cameras; got"
            f" {np.shape(points_image)}."
        )
    M = np.shape(points_world)[0]
    if np.shape(points_image)[1] != M:
        raise InputError(
            f"`points_image` has {np.shape(points_image)[1]} points per view but `points_world`"
            f" has {M}."
        )
    if refine_points and hold_gauge and V < 2:
        raise InputError("refine_points=True needs at least 2 cameras to fix the gauge.")
    check_finite("points_world", points_world)
    _distortion_mask(distortion)
    robust_weights(jnp.ones(()), loss, loss_scale)  # validates `loss`
    check_fit_options(loss_scale, max_steps)
    x = jnp.asarray(points_image)
    vis = jnp.all(jnp.isfinite(x), axis=-1) if visible is None else jnp.asarray(visible, bool)
    if vis.shape != x.shape[:2]:
        raise InputError(f"`visible` must have shape {x.shape[:2]}; got {vis.shape}.")
    if visible is not None and is_concrete(x) and is_concrete(vis):
        bad = np.argwhere(np.asarray(vis) & ~np.all(np.isfinite(np.asarray(x)), axis=-1))
        if bad.size:
            v, m = bad[0]
            raise InputError(
                f"`points_image` has {len(bad)} NaN/inf observation(s) where `visible` is True"
                f" (first: camera {v}, point {m}); set `visible` False there, or fix the points."
            )
    ba = _bundle_adjust(
        cameras, jnp.where(vis[..., None], x, 0.0), jnp.asarray(points_world), vis,
        refine_points, refine_intrinsics, distortion, loss, loss_scale, extra_residuals,
        max_steps, rtol, atol, jacobian_scaling, hold_gauge,
    )
    if throw:
        _check_converged(ba.result, "refine_calibration", ba.rms,
                         " per camera: the largest points to the camera at fault")
    return ba


def check_fit_options(loss_scale, max_steps) -> None:
    """A loss scale of 0 or NaN makes every residual NaN (the solver stops at once, the cameras
    unchanged); no step refines nothing."""
    if not (np.isfinite(loss_scale) and loss_scale > 0):
        raise InputError(f"`loss_scale` must be a positive number of pixels; got {loss_scale}.")
    if not max_steps >= 1:
        raise InputError(f"`max_steps` must be at least 1; got {max_steps}.")


def _value_and_jacobian(fn, z):
    """fn(z) (R,) and its Jacobian (R, Z) by forward mode: one vmapped jvp."""
    basis = jnp.eye(z.shape[0], dtype=z.dtype)
    return jax.vmap(lambda t: jax.jvp(fn, (z,), (t,)), out_axes=(None, -1))(basis)


def _with_jacobian(fn):
    """``fn(z, args)`` for optimistix from fn(z), whose linearisation is its Jacobian matrix.

    optimistix linearises the residual and applies the linear map many ways per step
    (batched to a matrix for the QR solve, transposed for the gradient, plain for the
    predicted reduction): each is a copy of the residual's derivative in the compiled
    program, costly when the residual is a reconstruction. Here the Jacobian is built once
    per step (forward mode) and every use is a product with it.
    """
    @jax.custom_jvp
    def f(z):
        return fn(z)

    @f.defjvp
    def _jvp(primals, tangents):
        r, J = _value_and_jacobian(fn, primals[0])
        return r, J @ tangents[0]

    return lambda z, _args: f(z)


@eqx.filter_jit
def _bundle_adjust(cams0, x, X0, vis, refine_points, refine_intrinsics, distortion, loss,
                   loss_scale, extra_residuals, max_steps, rtol, atol, jacobian_scaling,
                   hold_gauge):
    mask = _distortion_mask(distortion)
    scene = jnp.mean(jnp.linalg.norm(cams0.translation, axis=-1))
    if X0.shape[0]:
        scene = scene + jnp.std(X0)
    cam_first = jax.tree.map(lambda a: a[0], cams0)
    scales = _scales(cam_first, scene)
    fields = list(_EXTRINSIC) + (list(_INTRINSIC) if refine_intrinsics else [])
    if distortion != "none":
        fields.append("distortion")
    y0 = {"cameras": {n: jnp.zeros_like(getattr(cams0, n)) for n in fields}}
    if refine_points:
        y0["points"] = jnp.zeros_like(X0)
    w = vis.astype(x.dtype)[..., None]

    def build(y):
        cams = jax.vmap(lambda c, d: _apply(c, d, scales, mask))(cams0, y["cameras"])
        if not refine_points:
            return cams, X0
        if not hold_gauge:
            return cams, X0 + y["points"] * scene
        # Gauge: camera 0's pose is held; camera 1 keeps its distance from camera 0.
        keep0 = jnp.arange(cams.rotation.shape[0])[:, None] == 0
        rot = jnp.where(keep0, cams0.rotation, cams.rotation)
        trans = jnp.where(keep0, cams0.translation, cams.translation)
        cams = eqx.tree_at(lambda c: (c.rotation, c.translation), cams, (rot, trans))
        c0, c1 = cams0.center[0], cams.center[1]
        b0 = jnp.linalg.norm(cams0.center[1] - c0)
        d = c1 - c0
        n = jnp.linalg.norm(d)
        c1 = c0 + b0 * d / jnp.where(n > 0, n, 1.0)
        t1 = -rotation_matrix(cams.rotation[1]) @ c1
        cams = eqx.tree_at(lambda c: c.translation, cams, cams.translation.at[1].set(t1))
        return cams, X0 + y["points"] * scene

    def reprojection(cams, X):
        return (jax.vmap(lambda c: c.project(X))(cams) - x) * w  # (V, M, 2)

    def residuals(y, _):
        cams, X = build(y)
        r = reprojection(cams, X)
        r = r * robust_weights(jnp.sum(r * r, -1, keepdims=True), loss, loss_scale)
        if extra_residuals is None:
            return r
        return r, extra_residuals(cams, X)

    flat0, unravel = ravel_pytree(y0)

    def flat_residuals(z):
        return ravel_pytree(residuals(unravel(z), None))[0]

    D = 1.0
    if jacobian_scaling:
        # Marquardt's scaling, fixed at the start: every parameter in the unit that gives its
        # column of the initial Jacobian unit norm. LM damps all directions alike, so without
        # it a long, badly scaled valley (free points against cameras, focal length against
        # distance) takes many steps. Numerically zero columns (held by the gauge) keep theirs.
        col = jnp.linalg.norm(_value_and_jacobian(flat_residuals, flat0)[1], axis=0)
        D = jnp.where(col > 1e-9 * jnp.max(col), 1.0 / jnp.where(col > 0, col, 1.0), 1.0)
    sol = optx.least_squares(
        _with_jacobian(lambda z: flat_residuals(D * z)),
        optx.LevenbergMarquardt(rtol=rtol, atol=atol), jnp.zeros_like(flat0),
        max_steps=max_steps, throw=False)
    value = unravel(D * sol.value)
    cams, X = build(value)
    r = reprojection(cams, X)
    n_vis = jnp.sum(vis, axis=1)
    rms = jnp.where(n_vis > 0, jnp.sqrt(jnp.sum(r * r, axis=(1, 2)) / jnp.maximum(n_vis, 1)),
                    jnp.nan)
    return BundleAdjustment(cams, X, rms, r, sol.stats["num_steps"], sol.result)
