"""2D backbones of all views → one 3D backbone per frame (paper §3.3, Yekutieli et al. 2007).

Per frame: the 2D curves (distorted pixels, as traced in the videos) are undistorted with each
camera's lens model; the reference view's curve (with two views: the one with more valid
points; with more: the one the others match with the most direct, not bridged, points — with
four or more, among the views whose points the others support about as well as the best
one's) is matched to every other view along epipolar lines (:func:`~octojax.geometry.match_curves`);
each reference point is triangulated from every view where it matched (linear N-view DLT;
with three or more views, bridged matches are left out where two direct ones remain,
:func:`~octojax.geometry.triangulate`; a point behind a camera, or whose rays meet at less than
``min_parallax``, is dropped); the 3D points are smoothed by a robust P-spline and
resampled to ``n_points`` equally spaced in arc length, base → tip. Per point, the
reprojection error is the RMS over views of the distance (pixels) from the point's projection
to that view's 2D backbone (over the views that were not outvoted: flag ``view_outvoted``).

Pure JAX, ``vmap`` over frames, differentiable with respect to the cameras.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from octojax.errors import InputError
from octojax.geometry import (
    Rig,
    depth,
    fundamental_from_projections,
    project,
    triangulate,
)
from octojax.geometry.camera import normalize_projection
from octojax.geometry.curve_matching import match_curves
from octojax.params import is_int, traced_floats
from octojax.skeleton.curve import evaluate_spline, fit_smoothing_spline, resample_by_arc_length

#: Per-frame flag bits of :class:`Backbone3D`.
FLAGS = {
    "view_missing": 1,  # some view has no 2D backbone (or one < MIN_EXTENT px): fewer views
    "too_few_views": 2,  # fewer than two views have a 2D backbone: no curve
    "few_matches": 4,  # less than ``min_matched`` of the reference points triangulated: no curve
    "bridged": 8,  # some matches were interpolated (tangent epipolar lines, missed crossings)
    "ends_unmatched": 16,  # an end of the reference curve found no match: the curve is shorter
    "high_error": 32,  # some points reproject farther than ``max_error`` from a 2D backbone
    "narrow_rays": 64,  # some points' rays met at less than ``min_parallax``: not triangulated
    "view_outvoted": 128,  # a view was left out of most points by the others (four or more)
}
INVALID = FLAGS["too_few_views"] | FLAGS["few_matches"]
#: pixels; a view's 2D backbone whose valid points span less (in x and in y) is left out
MIN_EXTENT = 2.0


class ReconstructionParams(eqx.Module):
    """Parameters of the 3D reconstruction (paper §3.3; the smoothing is *ours*).

    n_points : points per 3D curve, equally spaced in arc length.
    min_angle : degrees; epipolar crossings at a shallower angle are bridged (interpolated).
    max_candidates : crossings per epipolar line considered.
    n_basis, smoothing : the P-spline through the triangulated points (see
        :func:`~octojax.skeleton.curve.fit_smoothing_spline`); the penalty is per unit data
        weight. Defaults chosen on synthetic curves (movement seed 5, 0.5 px noise) among
        n_basis 32/48 × smoothing 1/0.3; the tests use other seeds.
    smoothing_2d : the same penalty for a refit of each view's 2D curve before matching (0:
        none); our traced backbones are smooth already, other tools' may not be.
    robust_iterations : re-weighting passes (Cauchy weights) against mismatched points.
    min_matched : the least share of reference points that must triangulate for a valid curve.
    max_error : pixels; points reprojecting farther from a 2D backbone are marked invalid.
    max_view_error : pixels; with three or more views, a point that projects farther than
        this from some view's 2D backbone is triangulated again without each view in turn, and
        the version that lies nearest to the backbones is kept (to every view's; for a version
        still triangulated from three or more views, to those of the views it keeps).
    min_parallax : degrees; a point whose rays (from the views it is triangulated from) meet
        at a smaller angle is not triangulated: its depth is ill-conditioned (nearly coincident
        cameras), while two views still reproject it exactly.
    """

    n_points: int = eqx.field(default=100, static=True)
    min_angle: float = 10.0
    max_candidates: int = eqx.field(default=6, static=True)
    n_basis: int = eqx.field(default=32, static=True)
    smoothing: float = 0.3
    smoothing_2d: float = eqx.field(default=0.3, static=True)  # a Python branch on 0
    robust_iterations: int = eqx.field(default=2, static=True)
    min_matched: float = 0.5
    max_error: float = 5.0
    max_view_error: float = 2.0
    min_parallax: float = 2.0

    def __check_init__(self):
        def check(name, ok, valid):
            if not ok(getattr(self, name)):
                raise InputError(f"ReconstructionParams.{name} must be {valid}; got "
                                 f"{getattr(self, name)!r}.")

        for name, low in (("n_points", 2), ("max_candidates", 1), ("n_basis", 4),
                          ("robust_iterations", 0)):
            check(name, lambda v, low=low: is_int(v) and v >= low, f"an integer ≥ {low}")
        check("min_angle", lambda v: 0 <= v < 90, "in [0, 90) (degrees)")
        check("min_parallax", lambda v: 0 <= v < 90, "in [0, 90) (degrees)")
        check("smoothing", lambda v: 0 < v < math.inf,
              "finite and > 0 (the penalty keeps the spline fit regular where points are missing)")
        check("smoothing_2d", lambda v: 0 <= v < math.inf, "finite and ≥ 0 (0: no refit)")
        check("min_matched", lambda v: 0 <= v <= 1, "in [0, 1]")
        check("max_error", lambda v: v > 0, "> 0 (pixels)")
        check("max_view_error", lambda v: v >= 0, "≥ 0 (pixels)")


class Backbone3D(eqx.Module):
    """3D backbones, base → tip (leading axes: frames).

    points : (..., N, 3) world units (NaN where the frame failed); valid : (..., N);
    reprojection_error : (..., N) pixels (RMS over the views with a 2D backbone, less a view
    outvoted by three or more others: flag ``view_outvoted``);
    flags : (...) bitmask of :data:`FLAGS`; length : (...) arc length; matched : (..., V) the
    share of reference points triangulated with each view (0 for an outvoted view);
    reference : (...) the reference view.
    """

    points: Float[Array, "*batch N 3"]
    valid: Bool[Array, "*batch N"]
    reprojection_error: Float[Array, "*batch N"]
    flags: Int[Array, "*batch"]
    length: Float[Array, "*batch"]
    matched: Float[Array, "*batch V"]
    reference: Int[Array, "*batch"]


def has_backbone(curves: Float[Array, "*batch N 2"], valid: Bool[Array, "*batch N"]
                 ) -> Bool[Array, "*batch"]:
    """Whether each 2D curve (..., N, 2) px counts as a view's backbone: two valid points at
    least :data:`MIN_EXTENT` px apart in x or y (a curve piled onto one point, e.g. from a
    tracker that lost the arm, is none)."""
    lo = jnp.min(jnp.where(valid[..., None], curves, jnp.inf), axis=-2)
    hi = jnp.max(jnp.where(valid[..., None], curves, -jnp.inf), axis=-2)
    counts = jnp.sum(valid, axis=-1)
    extent = jnp.max(jnp.where(counts[..., None] > 0, hi - lo, 0.0), axis=-1)
    return (counts >= 2) & (extent >= MIN_EXTENT)


def describe_flags(flags: int) -> list[str]:
    """The names of the bits set in a :class:`Backbone3D`'s ``flags``."""
    return [name for name, bit in FLAGS.items() if int(flags) & bit]


def _arc_parameter(points, ok):
    """Arc-length parameter u (n,) in [0, 1] of the valid points (n, D) of a curve, invalid
    points bridged by straight segments between their valid neighbours, and the valid span.
    Also the points with invalid ones zeroed, and their weights (n,)."""
    n = points.shape[0]
    i = jnp.arange(n)
    last = lax.cummax(jnp.where(ok, i, -1))
    zeroed = jnp.where(ok[:, None], points, 0.0)
    filled = zeroed[jnp.where(last >= 0, last, jnp.argmax(ok))]  # the last valid point before
    seg = jnp.sqrt(jnp.sum(jnp.diff(filled, axis=0) ** 2, axis=-1) + 1e-24)
    s = jnp.concatenate([jnp.zeros((1,), points.dtype), jnp.cumsum(seg)])
    s_lo, s_hi = s[jnp.argmax(ok)], jnp.max(jnp.where(ok, s, -jnp.inf))
    span = jnp.maximum(s_hi - s_lo, 1e-9)
    return jnp.clip((s - s_lo) / span, 0.0, 1.0), span, zeroed, ok.astype(points.dtype)


def _penalty(smoothing, w):
    """The spline penalty per unit data weight: ``smoothing`` means the same for any n."""
    return smoothing * jnp.maximum(jnp.sum(w), 1.0) / w.shape[0]


def _segment_sq_distance(p, a, b):
    """Squared distance from points p to the segments a → b (broadcast, (..., 2))."""
    ab = b - a
    ab2 = jnp.maximum(jnp.sum(ab * ab, -1), 1e-12)
    ap = p - a
    t = jnp.clip(jnp.sum(ap * ab, -1) / ab2, 0.0, 1.0)
    d = ap - t[..., None] * ab
    return jnp.sum(d * d, -1)


def _polyline_distance(points, curve, ok):
    """Distance (n,) from points (n, 2) to the polyline (m, 2) through its valid points
    (segments between two valid neighbours); a large value when none is valid.

    The nearest segment is chosen without derivatives, and only the distance to it is
    differentiated (as the min's derivative is): a Jacobian then carries (n,) tangents,
    not (n, m)."""
    a, b = curve[:-1], curve[1:]
    seg_ok = ok[:-1] & ok[1:]
    p0, a0, b0 = (lax.stop_gradient(v) for v in (points, a, b))
    d2 = jnp.where(seg_ok[None], _segment_sq_distance(p0[:, None], a0[None], b0[None]), 1e12)
    k = jnp.argmin(d2, axis=1)
    near = jnp.where(seg_ok[k], _segment_sq_distance(points, a[k], b[k]), 1e12)
    return jnp.sqrt(near + 1e-24)


def _curve_distances(P, X, curves, valid):
    """Distance (V, N) in pixels from the projection of each point X (N, 3) in each view to
    that view's 2D backbone (curves (V, M, 2), valid (V, M))."""
    proj = jax.vmap(project, in_axes=(0, None))(P, X)  # (V, N, 2)
    return jax.vmap(_polyline_distance)(proj, curves, valid)


def _triangulate_checked(P, x, keep, min_parallax):
    """:func:`triangulate` points (N, 3) from x (N, V, 2) and keep (V, N); NaN where the
    point lies behind a camera it was triangulated from (an epipolar-consistent match whose
    rays meet behind the cameras reprojects exactly, yet is no point of the arm) or where its
    rays meet at less than ``min_parallax`` degrees (those too: the second result, (N,))."""
    X = triangulate(P, x, jnp.swapaxes(keep, 0, 1))
    z = jax.vmap(depth, in_axes=(0, None))(P, jnp.where(jnp.isfinite(X), X, 0.0))  # (V, N)
    front = jnp.all((z > 0) | ~keep, axis=0)
    # the rays' directions M⁻¹ x (det M > 0: forward), from the pixels, not from X
    Pn = lax.stop_gradient(normalize_projection(P))
    xh = jnp.concatenate([jnp.where(keep.T[..., None], x, 0.0), jnp.ones_like(x[..., :1])], -1)
    rays = jnp.einsum("vij,nvj->vni", jnp.linalg.inv(Pn[:, :, :3]), lax.stop_gradient(xh))
    rays = rays / jnp.maximum(jnp.linalg.norm(rays, axis=-1, keepdims=True), 1e-30)
    cos = jnp.einsum("uni,vni->uvn", rays, rays)
    pair = keep[:, None] & keep[None, :]
    wide = jnp.any(pair & (cos < jnp.cos(jnp.deg2rad(min_parallax))), axis=(0, 1))
    narrow = (jnp.sum(keep, axis=0) >= 2) & ~wide
    return jnp.where((front & wide)[:, None], X, jnp.nan), narrow


def _shares(ok, v_ref):
    """(V,) the share of the reference's valid points (``v_ref`` (N,)) triangulated with each
    view (``ok`` (V, N))."""
    return jnp.sum(ok & v_ref[None], axis=1) / jnp.maximum(v_ref.sum(), 1)


def _support(P, X, curves, valid, has_view, tolerance):
    """How many views support points X (N, 3): the sum over the views with a backbone of the
    share of the N points (not NaN) projecting within ``tolerance`` pixels of it."""
    e = _curve_distances(P, jnp.where(jnp.isfinite(X), X, 0.0), curves, valid)  # (V, N)
    near = (e <= tolerance) & jnp.all(jnp.isfinite(X), -1)[None] & has_view[:, None]
    return jnp.sum(jnp.mean(near, axis=1))


def _from_reference(P, curves, valid, has_view, ref, match, params):
    """The reference view's points (N) triangulated from their matches in every view (``match``:
    :func:`~octojax.geometry.match_curves` from ``ref``, leading axis V). Returns a dict: the
    matches ``x`` (V, N, 2), where each view matched (``matched``, V × N) and was bridged
    (``indirect``), the points ``X`` (N, 3) (NaN where not triangulated), the views each is
    made from (``ok``, V × N), where rays were too narrow (``narrow``, N) and whether any
    match was bridged (``bridged``)."""
    V = curves.shape[0]
    is_ref = (jnp.arange(V) == ref)[:, None]
    v_ref = valid[ref]
    x = jnp.where(is_ref[..., None], curves[ref][None], match.points)  # (V, N, 2)
    matched = jnp.where(is_ref, v_ref[None], match.valid)
    indirect = match.bridged & ~is_ref
    X, ok, narrow = _triangulate_views(P, x, matched, indirect, curves, valid, has_view, params)
    return dict(x=x, matched=matched, indirect=indirect, X=X, ok=ok, narrow=narrow,
                bridged=jnp.any(indirect & has_view[:, None]))


def _outvote(P, curves, valid, has_view, v_ref, first, params):
    """A view left out of most points (a shifted or mistraced curve outvoted by three or more
    others) is left out of the frame: its points are triangulated again from the others,
    which alone judge the curve (the reprojection error). With fewer than three others, two
    against one is not settled by reprojection, and every view is kept. ``first``:
    :func:`_from_reference`'s. Returns the points (N, 3), their views (V, N), the narrow rays
    (N,) and the views outvoted (V,)."""
    V = curves.shape[0]
    judges = has_view & (_shares(first["ok"], v_ref) >= 0.5)
    judges = jnp.where(jnp.sum(judges) >= 3, judges, has_view)
    outvoted = has_view & ~judges
    kept = (first["X"], first["ok"], first["narrow"])
    if V < 4:  # static: three judges besides an outvoted view need four views
        return *kept, outvoted
    again = _triangulate_views(P, first["x"], first["matched"], first["indirect"], curves,
                               valid, judges, params)
    return *jax.tree.map(lambda a, b: jnp.where(jnp.any(outvoted), a, b), again, kept), outvoted


def _triangulate_views(P, x, matched, indirect, curves, valid, use, params):
    """The reference points triangulated from the views in ``use`` (V,): x (V, N, 2) their
    matches, ``matched`` (V, N) where a view matched, ``indirect`` (V, N) where it was bridged.
    Returns points (N, 3) (NaN where not triangulated), the views each is made from (V, N),
    and where its rays were too narrow (N,)."""
    V = x.shape[0]
    views = jnp.arange(V)
    ok = matched & use[:, None]
    # with three or more views, a point bridged in one view (its epipolar line runs along the
    # arm there) is triangulated from the views that matched it directly, if two remain
    direct = ok & ~indirect
    ok = jnp.where((jnp.sum(direct, axis=0) >= 2)[None, :], direct, ok)
    X, narrow = _triangulate_checked(P, jnp.swapaxes(x, 0, 1), ok, params.min_parallax)
    if V > 2:
        # One wrong match (a pair of views whose baseline runs along the arm) must not pull a
        # point: unless it projects onto every view's backbone within max_view_error, try
        # leaving each view out, and keep the version nearest to all backbones (any two views
        # agree with their own match; the others arbitrate).
        # A version without view i that is still triangulated from three or more views is
        # scored over the views it keeps: one bad view (a shifted or mistraced curve) is then
        # outvoted, not allowed to arbitrate against its own removal. From two views, any
        # triangulation reprojects onto both exactly: the views left out stay the arbiters.
        xs = jnp.swapaxes(x, 0, 1)

        def worst(keep, judges):  # keep, judges (V, N) → points (N, 3), worst distance
            Xk, nk = _triangulate_checked(P, xs, keep, params.min_parallax)
            e = _curve_distances(P, jnp.where(jnp.isfinite(Xk), Xk, 0.0), curves, valid)
            e = jnp.where(judges, e, 0.0)
            bad = jnp.where(jnp.all(jnp.isfinite(Xk), -1), jnp.max(e, 0), jnp.inf)
            return Xk, bad, nk

        left_out = views[:, None] != views[None, :]  # (V, V): row i, all views but i
        sets = jnp.concatenate([ok[None], ok[None] & left_out[:, :, None]])
        sets = jnp.where((jnp.sum(sets, axis=1) >= 2)[:, None, :], sets, ok[None])
        kept = jnp.concatenate([jnp.ones((1, V), bool), left_out]) & use[None]
        judges = jnp.where((jnp.sum(sets, axis=1) >= 3)[:, None, :], kept[:, :, None],
                           use[None, :, None])  # (V + 1, V, N)
        Xs, bad, narrows = jax.vmap(worst)(sets, judges)  # (V + 1, N, 3), (V + 1, N) × 2
        pick = jnp.where(bad[0] <= params.max_view_error, 0, jnp.argmin(bad, axis=0))
        X = jnp.take_along_axis(Xs, pick[None, :, None], axis=0)[0]
        ok = jnp.take_along_axis(sets, pick[None, None, :], axis=0)[0]
        narrow = jnp.take_along_axis(narrows, pick[None, :], axis=0)[0]
    return X, ok, narrow


def _smooth_resample(X, ok, params: ReconstructionParams):
    """Robust P-spline through the valid 3D points (n, 3), resampled to ``n_points``."""
    u, span, Xz, w = _arc_parameter(X, ok)
    lam = _penalty(params.smoothing, w)

    def reweighted(_, coef):
        r = jnp.sqrt(jnp.sum((evaluate_spline(coef, u) - Xz) ** 2, -1) + 1e-24)
        # Cauchy scale: 2.5 median residuals, at least 0.2 % of the curve's length (noise-free
        # data must not give all the weight to a few points)
        med = jnp.nanmedian(jnp.where(ok, r, jnp.nan))
        scale = jnp.maximum(2.5 * jnp.where(jnp.isfinite(med), med, 0.0), 2e-3 * span)
        return fit_smoothing_spline(Xz, w / (1.0 + (r / scale) ** 2), u, params.n_basis, lam)

    coef = fit_smoothing_spline(Xz, w, u, params.n_basis, lam)
    coef = lax.fori_loop(0, params.robust_iterations, reweighted, coef)  # one copy compiled
    dense = evaluate_spline(coef, jnp.linspace(0.0, 1.0, 4 * params.n_points, dtype=X.dtype))
    return resample_by_arc_length(dense, params.n_points)


def reconstruct_frame(
    P: Float[Array, "V 3 4"],
    curves: Float[Array, "V N 2"],
    valid: Bool[Array, "V N"],
    params: ReconstructionParams | None = None,
) -> Backbone3D:
    """One frame: undistorted 2D backbones of V views (V, N, 2) with validity (V, N) → a
    :class:`Backbone3D` (no leading axis). ``P``: (V, 3, 4) pinhole projections."""
    params = traced_floats(ReconstructionParams() if params is None else params)
    return _reconstruct_frame(jnp.asarray(P), jnp.asarray(curves), jnp.asarray(valid, bool),
                              params)


def _smooth_2d(curve, ok, params: ReconstructionParams):
    """A P-spline refit of one view's 2D curve (N, 2) over its arc length, resampled to its
    own N points: removes pixel noise that would multiply epipolar crossings."""
    if params.smoothing_2d <= 0:
        return curve
    u, _, zeroed, w = _arc_parameter(curve, ok)
    coef = fit_smoothing_spline(zeroed, w, u, params.n_basis, _penalty(params.smoothing_2d, w))
    # evaluate at each point's own parameter: the validity pattern is kept
    return jnp.where(ok[:, None], evaluate_spline(coef, u), curve)


def _reconstruct_frame(P, curves, valid, params: ReconstructionParams):
    V, N = curves.shape[:2]
    if params.n_basis > N:  # static: checked once, when traced
        raise InputError(f"ReconstructionParams.n_basis = {params.n_basis} exceeds the {N} "
                         "points of each 2D curve that the splines are fitted to (the fit "
                         "costs n_basis³ per frame); use n_basis ≤ the curves' points.")
    curves = jax.vmap(lambda c, ok: _smooth_2d(c, ok, params))(curves, valid)
    counts = jnp.sum(valid, axis=1)
    has_view = has_backbone(curves, valid)
    views = jnp.arange(V)

    def matches_from(ref):
        # F(ref, ref) is degenerate (and its gradient NaN): another view stands in for the
        # reference itself, and that result is replaced below
        other = jnp.where(views == ref, (ref + 1) % V, views)
        F = jax.vmap(lambda Pb: fundamental_from_projections(P[ref], Pb))(P[other])
        return jax.vmap(lambda f, c, ok: match_curves(
            f, curves[ref], c, valid[ref], ok, min_angle=params.min_angle,
            max_candidates=params.max_candidates))(F, curves, valid)

    if V == 2:  # the view with more valid points is the reference
        ref = jnp.argmax(counts)
        first = _from_reference(P, curves, valid, has_view, ref, matches_from(ref), params)
    else:
        # the reference is the view whose curve the others match best (most direct matches):
        # a view paired only with cameras whose baseline runs along the arm is a poor one
        every = jax.vmap(matches_from)(views)  # leading axis: the reference
        direct = jnp.sum((every.valid & ~every.bridged & has_view[None, :, None])
                         & (views[:, None, None] != views[None, :, None]), axis=(1, 2))
        score = jnp.where(has_view, direct + 1e-3 * counts, -1.0)
        if V > 3:  # static
            # ... among the references whose points the views support about as well as the
            # best one's (within a quarter of one view's points projecting within
            # max_view_error of its backbone): a shifted reference's epipolar lines match
            # wrong points in every other view, whose points then agree with few backbones.
            # (With three views, two against one is not settled by reprojection: on rendered
            # recordings this choice made the 95th percentile worse.)
            tried = jax.vmap(lambda r, m: _from_reference(P, curves, valid, has_view, r, m,
                                                          params))(views, every)
            support = jax.vmap(lambda X: _support(P, X, curves, valid, has_view,
                                                  params.max_view_error))(tried["X"])
            best = jnp.max(jnp.where(has_view, support, 0.0))
            ref = jnp.argmax(jnp.where(support >= best - 0.25, score, -1.0))
            first = jax.tree.map(lambda a: a[ref], tried)
        else:
            ref = jnp.argmax(score)
            first = _from_reference(P, curves, valid, has_view, ref,
                                    jax.tree.map(lambda a: a[ref], every), params)
    X, ok, narrow, outvoted = _outvote(P, curves, valid, has_view, valid[ref], first, params)
    bridged = first["bridged"]
    v_ref = valid[ref]
    X_ok = jnp.all(jnp.isfinite(X), axis=-1)

    n_views = jnp.sum(has_view)
    judges = has_view & ~outvoted
    enough = X_ok.sum() >= params.min_matched * jnp.maximum(v_ref.sum(), 1)
    frame_ok = (n_views >= 2) & enough & (X_ok.sum() >= 4)
    points = _smooth_resample(X, X_ok, params)

    dist = _curve_distances(P, points, curves, valid)  # (V, n_points)
    w = judges.astype(points.dtype)[:, None]
    err = jnp.sqrt(jnp.sum(w * dist**2, axis=0) / jnp.maximum(jnp.sum(w, axis=0), 1.0))
    point_ok = frame_ok & (err <= params.max_error)

    first_ref, last_ref = jnp.argmax(v_ref), N - 1 - jnp.argmax(v_ref[::-1])
    ends_missing = (~X_ok[first_ref]) | (~X_ok[last_ref])
    flags = (
        jnp.where(n_views < V, FLAGS["view_missing"], 0)
        | jnp.where(n_views < 2, FLAGS["too_few_views"], 0)
        | jnp.where((n_views >= 2) & ~(enough & (X_ok.sum() >= 4)), FLAGS["few_matches"], 0)
        | jnp.where(bridged, FLAGS["bridged"], 0)
        | jnp.where(frame_ok & ends_missing, FLAGS["ends_unmatched"], 0)
        | jnp.where(frame_ok & jnp.any(err > params.max_error), FLAGS["high_error"], 0)
        | jnp.where(jnp.any(narrow & v_ref), FLAGS["narrow_rays"], 0)
        | jnp.where(frame_ok & jnp.any(outvoted), FLAGS["view_outvoted"], 0)
    ).astype(jnp.int32)
    seg = jnp.sqrt(jnp.sum(jnp.diff(points, axis=0) ** 2, axis=-1) + 1e-24)
    return Backbone3D(
        points=jnp.where(frame_ok, points, jnp.nan),
        valid=point_ok,
        reprojection_error=jnp.where(frame_ok, err, jnp.nan),
        flags=flags,
        length=jnp.where(frame_ok, jnp.sum(seg), jnp.nan),
        matched=_shares(ok, v_ref),
        reference=ref.astype(jnp.int32),
    )


def reconstruct(
    rig: Rig,
    curves: Float[Array, "V T N 2"],
    valid: Bool[Array, "V T N"],
    params: ReconstructionParams | None = None,
) -> Backbone3D:
    """3D backbones of a recording from the 2D backbones of every view (paper §3.3).

    Parameters
    ----------
    rig : the V calibrated cameras (lens distortion included).
    curves : (V, T, N, 2) 2D backbones in the *distorted* images (as traced), base → tip.
    valid : (V, T, N) bool; a view whose curve is invalid in a frame is left out there.
    params : :class:`ReconstructionParams`.

    Returns a :class:`Backbone3D` with a leading T axis. Differentiable with respect to the
    rig's parameters (use it inside a loss to refine the calibration).
    """
    params = ReconstructionParams() if params is None else params
    curves = jnp.asarray(curves)
    valid = jnp.asarray(valid, bool)
    if curves.ndim != 4 or curves.shape[-1] != 2:
        raise InputError(f"`curves` must have shape (V, T, N, 2); got {curves.shape}.")
    if valid.shape != curves.shape[:-1]:
        raise InputError(f"`valid` must have shape {curves.shape[:-1]}; got {valid.shape}.")
    if curves.shape[0] != len(rig):
        raise InputError(f"`curves` has {curves.shape[0]} views but the rig has {len(rig)}"
                         " cameras; give one 2D backbone series per camera, in rig order.")
    if curves.shape[0] < 2:
        raise InputError("3D reconstruction needs at least two views; got one.")
    return _reconstruct(rig, curves, valid, traced_floats(params))


def undistorted_curves(rig: Rig, curves, valid):
    """2D backbones (V, T, N, 2) in distorted pixels → undistorted pixels (0 where not valid),
    and their validity (V, T, N): ``valid`` less the points the lens model cannot undistort
    (beyond a fold of the distortion: NaN from ``Camera.undistort_points``)."""
    x = jnp.where(valid[..., None], curves, 0.0)
    x = jnp.moveaxis(rig.undistort_points(jnp.moveaxis(x, 0, -2)), -2, 0)
    valid = valid & jnp.all(jnp.isfinite(x), axis=-1)
    return jnp.where(valid[..., None], x, 0.0), valid


@eqx.filter_jit
def _reconstruct(rig, curves, valid, params):
    x, valid = undistorted_curves(rig, curves, valid)  # (V, T, N, 2)
    P = rig.P
    return jax.vmap(lambda c, ok: _reconstruct_frame(P, c, ok, params),
                    in_axes=(1, 1))(x, valid)
