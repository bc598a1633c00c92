"""Calibration refinement through the reconstruction (beyond the paper; its §3.3 reconstructs).

Given the tracked 2D backbones of many frames and an initial rig, :func:`refine_rig` adjusts
the cameras so that the reconstructed 3D backbones reproject onto the 2D backbones in every
view. The 3D curves are not free parameters: each is the reconstruction of its frame from the
current cameras (:func:`~octojax.reconstruct.reconstruct`: undistortion, epipolar matching,
DLT, robust smoothing), so the derivatives flow through matching and triangulation.

Residuals (pixels), per frame t and view v (:func:`backbone_residuals`):

- *curve*: the distance from each reconstructed point's projection to view v's 2D backbone.
  With three or more views these pin the cameras down (a point matched in two views must land
  on the third view's curve); with two, epipolar matching makes them nearly zero for any
  cameras, and the information is in the ends.
- *ends*: the base and the tip, the two points whose correspondence across views is known
  (the base at the user's proximal polygon, the tip where tracking ended), triangulated from
  every view's own and reprojected: projected minus observed. Weighted by ``end_weight``.

A robust loss (Huber by default) on every residual keeps bad frames (a tip hidden in one view,
a mismatch) from pulling the cameras. Calibration-object points (markers with known world
positions), when given, add their reprojection errors (× ``calibration_weight``, with either
method) and fix the gauge (the world frame and scale). Without them, camera 0's
pose and camera 1's distance from it are held during the fit, and the scale comes afterwards
from ``known_length`` (the median arc length of the valid 3D backbones is set to it by scaling
every camera translation, which leaves the images unchanged). A weak prior on the intrinsics
(``intrinsics_prior``) keeps the directions the data cannot see (with two views, focal lengths
and principal points are not all observable from curves) at their initial values.

``method="curves"`` instead makes the 3D backbones free parameters (K points per frame,
started from the initial rig's reconstruction) and fits them with the cameras, a classical
bundle adjustment whose "observations" are curves: each point's distance to every view's 2D
backbone, the first and last point against every view's base and tip, and even spacing along
the curve (the one direction the curves do not see). No matching runs in the loop, so the
residual is smooth in the cameras.

The optimiser is optimistix' Levenberg–Marquardt through
:func:`~octojax.geometry.refine_calibration`'s ``extra_residuals``.
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from octojax.errors import InputError
from octojax.geometry import Rig, project, refine_calibration, triangulate
from octojax.geometry.refine import Loss, check_fit_options, robust_weights
from octojax.params import traced_floats
from octojax.reconstruct import (
    ReconstructionParams,
    _curve_distances,
    _reconstruct,
    has_backbone,
    reconstruct,
    undistorted_curves,
)
from octojax.skeleton.curve import resample_by_arc_length

Method = Literal["reconstruction", "curves"]


class BackboneResiduals(eqx.Module):
    """Residuals of 3D backbones against the 2D backbones (pixels), zero where undefined.

    curve : (T, V, N) distance from each reconstructed point's projection to view v's curve;
    ends : (V, T, 2, 2) projected minus observed base (index 0) and tip (index 1);
    frame_ok : (T,) frames with a 3D backbone.
    """

    curve: Float[Array, "T V N"]
    ends: Float[Array, "V T 2 2"]
    frame_ok: Bool[Array, " T"]

    def rms(self) -> dict[str, float]:
        """RMS of the curve and end residuals over the frames with a 3D backbone (pixels), and
        how many frames those are (``frames``: a rig that loses frames is measured over
        fewer, so before and after compare only with it)."""
        ok = np.asarray(self.frame_ok)
        curve, ends = np.asarray(self.curve)[ok], np.asarray(self.ends)[:, ok]
        return {"curve_px": float(np.sqrt(np.mean(curve**2))) if curve.size else float("nan"),
                "ends_px": float(np.sqrt(np.mean(np.sum(ends**2, -1)))) if ends.size
                else float("nan"), "frames": int(ok.sum())}


def backbone_residuals(
    rig: Rig,
    curves: Float[Array, "V T N 2"],
    valid: Bool[Array, "V T N"],
    params: ReconstructionParams | None = None,
) -> BackboneResiduals:
    """Reconstruct every frame from ``rig`` and measure it against the 2D backbones.

    ``curves`` (V, T, N, 2): 2D backbones in the distorted images, base → tip, as tracked;
    ``valid`` (V, T, N). Pure and differentiable with respect to the rig (NaN-free: failed
    frames and invalid points contribute zeros).
    """
    params = ReconstructionParams() if params is None else params
    curves, valid = jnp.asarray(curves), jnp.asarray(valid, bool)
    # two programs: the reconstruction is the one :func:`reconstruct` compiles (shared)
    points = _reconstruct(rig, curves, valid, traced_floats(params)).points
    return _residuals_of(rig, points, curves, valid)


@eqx.filter_jit
def _residuals_of(rig, X, curves, valid):
    """:func:`backbone_residuals` of the reconstructed backbones X (T, n, 3), NaN in failed
    frames."""
    frame_ok = jnp.all(jnp.isfinite(X), axis=(-2, -1))
    X = jnp.where(frame_ok[:, None, None], X, 0.0)
    und, valid = undistorted_curves(rig, curves, valid)  # (V, T, N, 2)
    P = rig.P
    d = jax.vmap(lambda Xt, c, ok: _curve_distances(P, Xt, c, ok), in_axes=(0, 1, 1))(
        X, und, valid)  # (T, V, n)
    view_ok = has_backbone(und, valid)  # (V, T), as reconstruct counts views
    d = jnp.where(frame_ok[:, None, None] & view_ok.T[..., None], d, 0.0)

    ends_2d = _ends_2d(und, valid)
    # the base and the tip triangulated from every view's own (not taken from the curve, whose
    # ends come from where epipolar lines cross the other views' curves): a smooth function of
    # the cameras that is zero exactly when the views' ends correspond
    ends_3d = triangulate(P, jnp.moveaxis(ends_2d, 0, 2), jnp.broadcast_to(
        view_ok.T[:, None, :], (view_ok.shape[1], 2, view_ok.shape[0])))  # (T, 2, 3)
    two = jnp.sum(view_ok, axis=0) >= 2  # (T,)
    ends_3d = jnp.where(two[:, None, None], ends_3d, 0.0)
    proj = jax.vmap(lambda p: project(p, ends_3d))(P)  # (V, T, 2, 2)
    ok = two[None, :, None, None] & view_ok[:, :, None, None]
    ends = jnp.where(ok, proj - ends_2d, 0.0)
    return BackboneResiduals(d, ends, frame_ok)


def _ends_2d(und, valid):
    """The first and last valid point (V, T, 2, 2) of every view's 2D backbone (base, tip)."""
    N = valid.shape[-1]
    first = jnp.argmax(valid, axis=-1)  # (V, T)
    last = N - 1 - jnp.argmax(valid[..., ::-1], axis=-1)
    return jnp.stack([jnp.take_along_axis(und, k[..., None, None], axis=2)[:, :, 0]
                      for k in (first, last)], axis=2)


def _initial_curves(points, k: int):
    """Each frame's reconstructed backbone (T, n, 3) resampled to k evenly spaced points
    (T, k, 3); frames without a backbone (NaN) become zeros (their residuals are masked)."""
    ok = jnp.all(jnp.isfinite(points), axis=(-2, -1))
    X = jax.vmap(lambda c: resample_by_arc_length(c, k))(
        jnp.where(ok[:, None, None], points, 0.0))
    return jnp.where(ok[:, None, None], X, 0.0)


class RigRefinement(eqx.Module):
    """Result of :func:`refine_rig`.

    rig : the refined cameras; scale : the factor applied for ``known_length`` (1 without;
    NaN when the refined cameras reconstruct no frame, and the rig is left unscaled);
    before, after : :meth:`BackboneResiduals.rms` figures of the initial and refined rigs
    (pixels); calibration_rms : (V,) RMS reprojection error of the calibration points (pixels;
    zeros without points, NaN for a camera that sees none of them); num_steps, result : the
    optimiser's; curves3d : with ``method="curves"``, the fitted 3D backbones (T, K, 3), base →
    tip, in the refined rig's world units (zeros in frames without one); else None.
    """

    rig: Rig
    scale: float
    before: dict
    after: dict
    calibration_rms: Float[Array, " V"]
    num_steps: Int[Array, ""]
    result: optx.RESULTS
    curves3d: Float[Array, "T K 3"] | None = None


class _Fit(eqx.Module):
    """What both fits of :func:`refine_rig` hold: the 2D backbones, the calibration markers,
    the initial intrinsics (for the prior), the rig's static layout and the loss. A Module,
    so that the 2D backbones are traced arguments of the jitted fit (a closure would bake them
    into the program as constants and recompile it on every call).

    Calibration markers: ``calib_world`` (M, 3) known points, ``calib_image`` (V, M, 2) their
    pixels (0 where ``calib_seen`` (V, M) is False); M = 0 without. Their reprojection errors
    (pixels, robust, × ``calib_weight``) fix the gauge.
    """

    curves: Float[Array, "V T N 2"]
    valid: Bool[Array, "V T N"]
    calib_world: Float[Array, "M 3"]
    calib_image: Float[Array, "V M 2"]
    calib_seen: Bool[Array, "V M"]
    focal0: Float[Array, "V 2"]
    principal0: Float[Array, "V 2"]
    names: tuple = eqx.field(static=True)
    image_sizes: tuple = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    loss_scale: float = eqx.field(static=True)
    end_weight: float = eqx.field(static=True)
    calib_weight: float = eqx.field(static=True)
    prior: tuple[float, float] | None = eqx.field(static=True)

    def calibration(self, cams):
        """(V, M, 2) the markers' reprojection errors (pixels; 0 where not seen)."""
        r = jax.vmap(lambda c: c.project(self.calib_world))(cams) - self.calib_image
        return jnp.where(self.calib_seen[..., None], r, 0.0)

    def weighted(self, cams, curve, ends, **more) -> dict:
        """Curve and end residuals under the robust loss (ends × ``end_weight``), any
        ``more`` terms, the markers' (× ``calib_weight``), and the Gaussian prior on the
        intrinsics (none when ``prior`` is None)."""
        w = robust_weights(curve**2, self.loss, self.loss_scale)
        we = robust_weights(jnp.sum(ends**2, -1, keepdims=True), self.loss, self.loss_scale)
        out = {"curve": curve * w, "ends": self.end_weight * ends * we, **more}
        if self.calib_world.shape[0]:
            r = self.calibration(cams)
            out["calibration"] = self.calib_weight * r * robust_weights(
                jnp.sum(r * r, -1, keepdims=True), self.loss, self.loss_scale)
        if self.prior is not None:
            sf, sp = self.prior
            out["prior"] = ((cams.focal - self.focal0) / (sf * self.focal0),
                            (cams.principal - self.principal0) / sp)
        return out


class _BackboneFit(_Fit):
    """The backbone residuals of :func:`refine_rig` as ``extra_residuals(cams, points)``:
    the reconstruction's residuals (epipolar matching and triangulation inside)."""

    params: ReconstructionParams

    def __call__(self, cams, _points):
        rig = Rig(cams, self.names, self.image_sizes)
        r = backbone_residuals(rig, self.curves, self.valid, self.params)
        return self.weighted(cams, r.curve, r.ends)


class _CurveFit(_Fit):
    """The residuals of ``method="curves"`` as ``extra_residuals(cams, points)``: the 3D
    backbones are free parameters, ``points`` (T·K, 3) = K points per frame, base → tip.

    Per frame with a backbone and view v: each point's projected distance to view v's 2D
    backbone (pixels); the first and last point projected minus view v's base and tip (pixels,
    × ``end_weight``); and, as points may slide along the curves unseen, the differences of
    consecutive segment lengths relative to their mean (× ``spacing_weight``), which keeps them
    evenly spaced without penalising bending. Smooth in the cameras and points: no matching.
    """

    frame_ok: Bool[Array, " T"]
    spacing_weight: float = eqx.field(static=True)

    def __call__(self, cams, points):
        rig = Rig(cams, self.names, self.image_sizes)
        T = self.frame_ok.shape[0]
        X = points.reshape(T, -1, 3)
        und, valid = undistorted_curves(rig, self.curves, self.valid)
        P = rig.P
        view_ok = has_backbone(und, valid)  # (V, T), as reconstruct counts views
        use = self.frame_ok[None] & view_ok  # (V, T)
        d = jax.vmap(lambda Xt, c, ok: _curve_distances(P, Xt, c, ok), in_axes=(0, 1, 1))(
            X, und, valid)  # (T, V, K)
        d = jnp.where(use.T[..., None], d, 0.0)
        proj = jax.vmap(lambda p: project(p, X[:, jnp.array([0, -1])]))(P)  # (V, T, 2, 2)
        ends = jnp.where(use[..., None, None], proj - _ends_2d(und, valid), 0.0)
        seg = jnp.sqrt(jnp.sum(jnp.diff(X, axis=1) ** 2, -1) + 1e-24)  # (T, K − 1)
        spacing = jnp.diff(seg, axis=1) / jnp.mean(seg, axis=1, keepdims=True)
        spacing = jnp.where(self.frame_ok[:, None], spacing, 0.0)
        return self.weighted(cams, d, ends, spacing=self.spacing_weight * spacing)


def _length_scale(rig, curves, valid, params, known_length) -> float:
    """The factor that makes the median arc length of the backbones ``rig`` reconstructs
    ``known_length``; NaN when it reconstructs no frame."""
    lengths = np.asarray(reconstruct(rig, curves, valid, params).length)
    lengths = lengths[np.isfinite(lengths)]
    return float(known_length) / float(np.median(lengths)) if lengths.size else math.nan


def refine_rig(
    rig: Rig,
    curves: Float[Array, "V T N 2"],
    valid: Bool[Array, "V T N"],
    *,
    points_world: Float[Array, "M 3"] | None = None,
    points_image: Float[Array, "V M 2"] | None = None,
    known_length: float | None = None,
    refine_intrinsics: bool = True,
    end_weight: float = 3.0,
    calibration_weight: float = 10.0,
    intrinsics_prior: tuple[float, float] | None = (0.02, 2.0),
    loss: Loss = "huber",
    loss_scale: float = 2.0,
    params: ReconstructionParams | None = None,
    method: Method = "reconstruction",
    n_curve_points: int = 24,
    spacing_weight: float = 1.0,
    max_steps: int = 50,
    throw: bool = False,
) -> RigRefinement:
    """Refine a rig from tracked 2D backbones (see the module docstring).

    Parameters
    ----------
    rig : the initial V cameras (lens distortion is kept as it is).
    curves, valid : (V, T, N, 2) 2D backbones in the distorted images and their validity
        (V, T, N), e.g. ``Result.points2d`` and ``Result.valid2d`` of ``octojax track``.
    points_world, points_image : a calibration object's known points (M, 3) and their
        observed pixels (V, M, 2) (NaN where not seen), optional; they fix the scale.
    known_length : without calibration points, the arm's length in world units (e.g. mm):
        sets the scale. Without either, the scale of the initial rig's baseline is kept. With
        the rig's ``units`` known, a length ×3 or more off the initial rig's backbones is
        refused (a length in another unit would leave the rig labelled with the old one).
    refine_intrinsics : refine focal lengths and principal points too (poses always).
    end_weight : weight of the base and tip residuals relative to one curve point's.
    calibration_weight : weight of each calibration point's residual relative to one curve
        point's: about the ratio of a backbone point's pixel error to a marker's. Tracked
        backbones disagree by pixels at their ends, so markers measured to half a pixel weigh
        more: on the synthetic 3-view scene (seed 0, 12 frames, 6 markers, ``method="curves"``)
        weight 1 left the markers 4 px off and ×2.3 the true rig's 3D error; 10 and 30 both
        gave ×1.11 (README). Exact curves with 0.3 px markers want about 1 (the tests).
    intrinsics_prior : (relative std of the focal lengths, std of the principal point in
        pixels) of a Gaussian prior around the initial values; None: no prior. The default
        (2 %, 2 px) is a typical checkerboard calibration's uncertainty; make it match yours.
        On a synthetic 3-view scene (seed 3, 12 frames) (5 %, 20 px) left twice the 3D error
        (0.56 vs 0.30 mm): curves constrain focal length and distance to the arm only jointly.
    loss, loss_scale : robust loss on every residual (scale in pixels).
    params : the reconstruction's :class:`~octojax.reconstruct.ReconstructionParams`.
    method : ``"reconstruction"``: each frame's 3D backbone is reconstructed from the current
        cameras inside every residual (:func:`backbone_residuals`; derivatives through
        matching and the DLT). ``"curves"``: the 3D backbones are free parameters, started
        from the initial rig's reconstruction (``n_curve_points`` per frame, evenly spaced),
        and fitted with the cameras (:class:`_CurveFit`): no discrete choices in the loop.
    n_curve_points, spacing_weight : the free curves' points per frame, and the weight that
        keeps them evenly spaced (``method="curves"``).
    """
    params = ReconstructionParams() if params is None else params
    curves = jnp.asarray(curves)
    valid = jnp.asarray(valid, bool)
    if curves.ndim != 4 or curves.shape[0] != len(rig) or valid.shape != curves.shape[:-1]:
        raise InputError(f"`curves` must have shape (V={len(rig)}, T, N, 2) and `valid` (V, T,"
                         f" N); got {curves.shape} and {valid.shape}.")
    with_points = points_world is not None
    if with_points and known_length is not None:
        raise InputError("give `known_length` or calibration points, not both: the points fix"
                         " the scale.")
    if known_length is not None and not float(known_length) > 0:
        raise InputError(f"`known_length` must be positive; got {known_length}.")
    if method not in ("reconstruction", "curves"):
        raise InputError(f"`method` must be 'reconstruction' or 'curves'; got {method!r}.")
    if with_points and (np.ndim(points_world) != 2 or np.shape(points_world)[1] != 3
                        or np.shape(points_image) != (len(rig), np.shape(points_world)[0], 2)
                        or not np.all(np.isfinite(points_world))):
        raise InputError(f"calibration points: `points_world` must be (M, 3), finite, and "
                         f"`points_image` (V={len(rig)}, M, 2), NaN where not seen; got "
                         f"{np.shape(points_world)} and {np.shape(points_image)}.")
    if with_points and not np.any(np.all(np.isfinite(points_image), axis=-1)):
        # unseen markers fix nothing, and the gauge is then held by nothing either
        raise InputError("calibration points: none is seen by any camera (`points_image` is "
                         "NaN everywhere); give the pixels where each camera sees them.")
    if not (np.isfinite(calibration_weight) and calibration_weight > 0):
        raise InputError(f"`calibration_weight` must be a positive number; got "
                         f"{calibration_weight}.")
    if n_curve_points < 3:
        raise InputError(f"`n_curve_points` must be at least 3; got {n_curve_points}.")
    check_fit_options(loss_scale, max_steps)
    if not (np.isfinite(end_weight) and end_weight >= 0):
        raise InputError(f"`end_weight` must be a number ≥ 0; got {end_weight}.")
    if intrinsics_prior is not None and not (
            np.shape(intrinsics_prior) == (2,) and np.all(np.isfinite(intrinsics_prior))
            and np.all(np.asarray(intrinsics_prior, float) > 0)):
        raise InputError(f"`intrinsics_prior` must be None or (relative std of the focal "
                         f"lengths, std of the principal point in pixels), both positive; got "
                         f"{intrinsics_prior}.")
    before = backbone_residuals(rig, curves, valid, params)
    if not np.any(np.asarray(before.frame_ok)):
        raise InputError("no frame has a 3D backbone with the initial rig: check the 2D "
                         "backbones and that the rig's cameras are in the right order.")
    if known_length is not None and rig.units is not None:
        median = float(known_length) / _length_scale(rig, curves, valid, params, known_length)
        # the initial rig's scale is its units' to within percent: a factor of 3 or more is
        # a length in another unit, which would leave the refined rig rescaled but still
        # labelled with the old unit
        if not 1 / 3 < float(known_length) / median < 3:
            raise InputError(
                f"`known_length` {known_length} is ×{float(known_length) / median:.3g} the "
                f"backbones' median length with the initial rig ({median:.4g} {rig.units}): "
                f"give it in the rig's units ({rig.units}), or use a rig without units to "
                f"rescale it into another.")
    cams0 = rig.cameras
    prior = intrinsics_prior if refine_intrinsics else None
    dtype = curves.dtype
    world, image = ((np.zeros((0, 3)), np.zeros((len(rig), 0, 2))) if not with_points else
                    (np.asarray(points_world, float), np.asarray(points_image, float)))
    seen = np.all(np.isfinite(image), axis=-1)
    common = dict(curves=curves, valid=valid, calib_world=jnp.asarray(world, dtype),
                  calib_image=jnp.asarray(np.where(seen[..., None], image, 0.0), dtype),
                  calib_seen=jnp.asarray(seen), focal0=cams0.focal, principal0=cams0.principal,
                  names=rig.names, image_sizes=rig.image_sizes, loss=loss,
                  loss_scale=loss_scale, end_weight=end_weight,
                  calib_weight=float(calibration_weight), prior=prior)
    # the markers are terms of `extra` (fixed points, not refine_calibration's own), so that
    # both methods weigh them alike; with them the gauge is free
    points_world = points_image = None
    if method == "curves":
        X0 = _initial_curves(reconstruct(rig, curves, valid, params).points, n_curve_points)
        extra = _CurveFit(**common, frame_ok=before.frame_ok, spacing_weight=spacing_weight)
        points_world = X0.reshape(-1, 3)
        points_image = jnp.full((len(rig), points_world.shape[0], 2), jnp.nan)
    else:
        extra = _BackboneFit(**common, params=traced_floats(params))
    ba = refine_calibration(
        cams0, points_image, points_world, refine_intrinsics=refine_intrinsics, loss=loss,
        loss_scale=loss_scale, extra_residuals=extra, max_steps=max_steps, throw=throw,
        jacobian_scaling=method == "curves", hold_gauge=not with_points)
    refined = rig.replace(ba.cameras)
    scale = 1.0
    if known_length is not None:
        scale = _length_scale(refined, curves, valid, params, known_length)
        if np.isfinite(scale):
            cams = eqx.tree_at(lambda c: c.translation, ba.cameras,
                               ba.cameras.translation * scale)
            refined = rig.replace(cams)
    after = backbone_residuals(refined, curves, valid, params)
    curves3d = None
    if method == "curves":  # scaling the translations scales the world about its origin
        curves3d = (ba.points_world.reshape(curves.shape[1], n_curve_points, 3)
                    * (scale if np.isfinite(scale) else 1.0))
    r = extra.calibration(ba.cameras)
    calibration_rms = jnp.sqrt(jnp.sum(r * r, axis=(1, 2)) / jnp.maximum(seen.sum(1), 1))
    if with_points:  # a camera that sees none of the markers has no error to report, not 0
        calibration_rms = jnp.where(jnp.asarray(seen.sum(1) > 0), calibration_rms, jnp.nan)
    return RigRefinement(refined, scale, before.rms(), after.rms(), calibration_rms, ba.num_steps,
                         ba.result, curves3d=curves3d)
