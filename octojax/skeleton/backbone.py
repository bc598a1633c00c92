"""Ordered backbone curves from skeletal points (paper §3.2.2).

One frame of one view: skeletal points (H, W) → strokes (thin, prune) → two adjacent start
points in the middle of the arm → aggregation in both directions (eqs. 6–8) → joined and
ordered base → tip → smoothing spline → trimmed ends → N points equally spaced in arc length.

Aggregation, from the current point c (integer pixel) among the stroke points not yet used:

- candidates: points with ``|p − c| ≤ th_dist`` that turn by at most ``max_turn`` from the
  past direction *(ours: the paper's score alone can pick a leftover point behind c)*;
- expected angle θ̃: the circular mean of the past direction (from the point ``history`` steps
  back to c, *ours*; the paper uses the preceding point) and the 1/d-weighted circular mean of
  the candidates' directions, equal weights (eq. 7);
- score ``s_i = w_d d_i + w_θ |θ_i − θ̃|`` with ``w_d, w_θ = 1 / std`` over the candidates
  (eq. 8; angle deviations wrapped to [−π, π]); the minimum is the next point;
- no candidate: a gap up to ``gap_dist`` is bridged along the past direction (within
  ``gap_turn``) and flagged *(ours)*; otherwise the walk stops (the paper stops here).

The start *(ours, following the paper's use of the polygons)*: every stroke point gets its
distances a, b to the proximal and distal polygons; starts are tried at ``n_starts`` places of
``a / (a + b)`` around ½ (the middle of the arm), each walked both ways, and the longest curve
whose ends reach the two polygons wins. The base is the end nearer the proximal polygon.
Without polygons the starts lie near the points' centroid and the orientation is arbitrary
(or follows the previous frame when tracking).

Ends *(ours)*: the Poisson ridge runs past the centre of a rounded end. Each end is trimmed
back to where the clearance ahead (along the curve's tangent) equals the half-width across:
the centre of the end's largest inscribed disk.

Everything here is a JAX kernel on one frame; :func:`track_backbones` lifts it over a
recording (``vmap``, or ``lax.scan`` with the optional temporal prior).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from octojax.errors import InputError
from octojax.params import is_int, traced_floats
from octojax.skeleton.curve import (
    arc_length,
    evaluate_spline,
    fit_smoothing_spline,
    resample_by_arc_length,
)
from octojax.skeleton.strokes import euler_number, junction_points, prune, thin

#: Per-frame flag bits of :class:`Backbone` (see :func:`describe_flags`).
FLAGS = {
    "empty": 1,  # no stroke points (none, or all pruned): no curve
    "short": 2,  # the curve is shorter than ``min_length``: no curve
    "base_not_reached": 4,  # the base end is farther than ``reach`` from the proximal polygon
    "tip_not_reached": 8,  # the tip end is farther than ``reach`` from the distal polygon
    "gap_bridged": 16,  # the walk jumped a gap longer than ``th_dist``
    "truncated": 32,  # more stroke points than ``max_points``; the rest were ignored
    "jump": 64,  # (tracking) the curve moved more than ``max_jump`` (mean) since the last frame
    "junction": 128,  # the curve passes a stroke junction (a coil, a touching part, clutter)
    "points_left": 256,  # less than ``min_used`` of the stroke points lie on the curve
    # the silhouette's Euler number (parts − holes) is < 1: for one part (the usual case once
    # debris is removed), it encloses a hole — a coil, or parts touching: ambiguous
    "coiled": 512,
    # (set by the pipeline) the Poisson solve stopped at ``max_steps`` before ``rtol``: the
    # skeletal measure, and so the ridge the curve follows, is approximate
    "poisson_max_steps": 1024,
}
INVALID = FLAGS["empty"] | FLAGS["short"]


def describe_flags(flags: int) -> list[str]:
    """The names of the bits set in a :class:`Backbone`'s ``flags``."""
    return [name for name, bit in FLAGS.items() if int(flags) & bit]


class BackboneParams(eqx.Module):
    """Parameters of :func:`trace_backbone` (lengths in pixels, angles in degrees).

    prune_length : branches and strokes shorter than this are cut (preprocessing step 2).
    th_dist : candidate radius of the aggregation (paper's ``th_dist``).
    max_turn : candidates turning more than this from the past direction are ignored.
    history : steps back for the past direction.
    gap_dist, gap_turn : a gap is bridged up to this distance, within this turn.
    max_points : stroke points kept per frame (static; more are flagged ``truncated``).
    n_starts : start places tried per frame.
    n_points : points of the output curve, equally spaced in arc length.
    n_basis, smoothing : the smoothing spline (cubic B-splines, second-difference penalty).
    trim_ends : trim the ends back to the centre of the end's inscribed disk (rounded ends).
    min_length : a shorter curve is flagged ``short`` and invalid.
    reach : an end this close to its polygon has reached it.
    min_used : a smaller share of stroke points on the curve is flagged ``points_left``.
    max_jump : (tracking) stroke points farther than this from the previous curve are ignored,
        and a curve whose points move farther than this on average is flagged ``jump``.
    """

    prune_length: int = eqx.field(default=8, static=True)
    th_dist: float = eqx.field(default=3.0, static=True)
    max_turn: float = 90.0
    history: int = eqx.field(default=3, static=True)
    gap_dist: float = eqx.field(default=12.0, static=True)
    gap_turn: float = 45.0
    max_points: int = eqx.field(default=2048, static=True)
    n_starts: int = eqx.field(default=3, static=True)
    n_points: int = eqx.field(default=100, static=True)
    n_basis: int = eqx.field(default=48, static=True)
    smoothing: float = 1.0
    trim_ends: bool = eqx.field(default=True, static=True)
    min_length: float = 10.0
    reach: float = 5.0
    min_used: float = 0.8
    max_jump: float = 40.0

    def __check_init__(self):
        def check(name, ok, valid):
            if not ok(getattr(self, name)):
                raise InputError(f"BackboneParams.{name} must be {valid}; got "
                                 f"{getattr(self, name)!r}.")

        for name, low in (("prune_length", 0), ("history", 1), ("max_points", 1),
                          ("n_starts", 1), ("n_points", 2), ("n_basis", 4)):
            check(name, lambda v, low=low: is_int(v) and v >= low, f"an integer ≥ {low}")
        check("n_basis", lambda v: v <= self.max_points,
              f"≤ max_points = {self.max_points} (the spline is fitted to at most that many"
              " stroke points)")
        # a stroke's diagonal neighbours are √2 px away (a smaller radius cannot follow an
        # 8-connected stroke); the radii also set array sizes
        check("th_dist", lambda v: math.sqrt(2) <= v < math.inf,
              "finite and ≥ 1.4142136 (pixels: √2, the distance of a stroke's diagonal"
              " neighbours)")
        check("gap_dist", lambda v: self.th_dist <= v < math.inf,
              f"finite and ≥ th_dist = {self.th_dist} (pixels)")
        for name in ("max_turn", "gap_turn"):
            check(name, lambda v: 0 < v <= 180, "in (0, 180] (degrees)")
        check("smoothing", lambda v: 0 < v < math.inf,
              "finite and > 0 (the penalty keeps the spline fit regular)")
        for name in ("min_length", "reach"):
            check(name, lambda v: v >= 0, "≥ 0 (pixels)")
        check("min_used", lambda v: 0 <= v <= 1, "in [0, 1]")
        check("max_jump", lambda v: v > 0, "> 0 (pixels)")


class Backbone(eqx.Module):
    """One frame's backbone (leading batch axes when vmapped).

    curve (N, 2) pixels (x, y), base → tip, equally spaced in arc length; NaN when invalid.
    valid (N,) bool; flags int32 bits of :data:`FLAGS`; length: arc length, pixels;
    used_fraction: the share of stroke points on the curve (low: clutter or a missed part).
    """

    curve: Float[Array, "*batch N 2"]
    valid: Bool[Array, "*batch N"]
    flags: Int[Array, "*batch"]
    length: Float[Array, "*batch"]
    used_fraction: Float[Array, "*batch"]


def _disk_offsets(radius: float):
    """Integer offsets (dx, dy) with 0 < |offset| ≤ radius, nearest first: (M, 2) numpy."""
    r = int(math.floor(radius))
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    d = np.hypot(dx, dy)
    keep = (d > 0) & (d <= radius + 1e-9)
    off = np.stack([dx[keep], dy[keep]], -1)
    return off[np.argsort(d[keep], kind="stable")]


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _polygon_distance(points, polygon):
    """Distance (K,) from points (K, 2) to a closed polygon (M, 2); 0 inside (crossing rule)."""
    a = polygon
    b = jnp.roll(polygon, -1, axis=0)
    ab = b - a  # (M, 2)
    ap = points[:, None, :] - a[None]  # (K, M, 2)
    ab2 = jnp.sum(ab * ab, -1)
    t = jnp.clip(jnp.sum(ap * ab[None], -1) / jnp.where(ab2 > 0, ab2, 1.0)[None], 0.0, 1.0)
    d = jnp.min(jnp.linalg.norm(ap - t[..., None] * ab[None], axis=-1), axis=1)
    y = points[:, 1:2]
    straddles = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    dy = jnp.where(straddles, b[None, :, 1] - a[None, :, 1], 1.0)
    x_cross = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / dy
    inside = jnp.sum(straddles & (points[:, 0:1] < x_cross), axis=1) % 2 == 1
    return jnp.where(inside, 0.0, d)


def pad_polygon(polygon, size: int | None = None) -> np.ndarray:
    """A polygon (M, 2) padded to ``size`` vertices (default: M rounded up to a multiple of 32)
    by repeating its last vertex; the zero-length edges change neither inside nor distance.
    Padding to a few sizes keeps one compiled kernel for many polygons."""
    polygon = np.asarray(polygon, np.float32)
    if polygon.ndim != 2 or polygon.shape[1] != 2 or len(polygon) < 3:
        raise InputError("a polygon must have shape (M ≥ 3, 2) pixels (x, y); got"
                         f" {polygon.shape}.")
    if not np.isfinite(polygon).all():
        raise InputError("a polygon's vertices must be finite pixels (x, y); got NaN or inf at"
                         f" vertex {np.flatnonzero(~np.isfinite(polygon).all(1)).tolist()}.")
    size = -(-len(polygon) // 32) * 32 if size is None else size
    if size < len(polygon):
        raise InputError(f"cannot pad a polygon of {len(polygon)} vertices to {size}.")
    return np.concatenate([polygon, np.repeat(polygon[-1:], size - len(polygon), 0)])


def _masked_std(x, ok):
    n = jnp.maximum(jnp.sum(ok), 1)
    mean = jnp.sum(jnp.where(ok, x, 0.0)) / n
    return jnp.sqrt(jnp.sum(jnp.where(ok, (x - mean) ** 2, 0.0)) / n)


def _walk(first, second, used, pts, index, inside, params: BackboneParams):
    """Aggregate from ``second`` onwards, away from ``first`` (eqs. 6–8).

    pts (K, 2) int32 stroke points; index (H + 2R, W + 2R) int32 point index per pixel (−1
    where none) and inside (H + 2R, W + 2R) bool silhouette, both padded by R =
    ceil(gap_dist); used (K,) bool. A gap is bridged only along a straight line inside the
    silhouette (never to debris beside it). Returns (path (K,) int32 point indices starting
    [first, second, …], count, used, gap_bridged).
    """
    K = pts.shape[0]
    R = math.ceil(params.gap_dist)
    near = _disk_offsets(params.th_dist)
    far = _disk_offsets(params.gap_dist)
    near_d = jnp.asarray(np.hypot(near[:, 0], near[:, 1]), jnp.float32)
    near_t = jnp.asarray(np.arctan2(near[:, 1], near[:, 0]), jnp.float32)
    far_d = jnp.asarray(np.hypot(far[:, 0], far[:, 1]), jnp.float32)
    far_t = jnp.asarray(np.arctan2(far[:, 1], far[:, 0]), jnp.float32)
    far_x, far_y = (jnp.asarray(far[:, k], jnp.float32) for k in (0, 1))
    along = np.linspace(0.0, 1.0, 2 + math.ceil(params.gap_dist))[1:-1]  # ≤ 1 px apart
    line = np.round(far[:, None, :] * along[None, :, None]).astype(np.int32)  # (M, S, 2)
    max_turn = jnp.deg2rad(params.max_turn)
    rank = jnp.arange(len(near), dtype=jnp.float32) / len(near)
    gap_turn = jnp.deg2rad(params.gap_turn)

    def body(state):
        path, count, used, _, gap = state
        c = pts[path[count - 1]]
        h = pts[path[jnp.maximum(count - 1 - params.history, 0)]]
        past = (c - h).astype(jnp.float32)
        theta_past = jnp.arctan2(past[1], past[0])

        idx, ok = _candidates(index, used, c, near, R)
        ok = ok & (jnp.abs(_wrap(near_t - theta_past)) <= max_turn)
        inv_d = jnp.where(ok, 1.0 / near_d, 0.0)
        theta_mean = jnp.arctan2(jnp.sum(inv_d * jnp.sin(near_t)), jnp.sum(inv_d * jnp.cos(near_t)))
        theta_exp = jnp.arctan2(jnp.sin(theta_past) + jnp.sin(theta_mean),
                                jnp.cos(theta_past) + jnp.cos(theta_mean))
        dev = jnp.abs(_wrap(near_t - theta_exp))
        w_d = 1.0 / jnp.maximum(_masked_std(near_d, ok), 1e-3)
        w_t = 1.0 / jnp.maximum(_masked_std(dev, ok), 1e-3)
        # + a tiny rank term: exact ties resolve the same way under any rounding (jit, eager)
        score = jnp.where(ok, w_d * near_d + w_t * dev + 1e-4 * rank, jnp.inf)
        any_near = jnp.any(ok)

        def bridge_from(b, theta, min_reach):
            """The best unused point up to gap_dist from b, within gap_turn of theta, seen
            from b along a straight line inside the silhouette, more than ``min_reach`` px
            ahead of b along theta."""
            idx_far, ok_far = _candidates(index, used, b, far, R)
            turn_far = jnp.abs(_wrap(far_t - theta))
            seen = jnp.all(inside[b[1] + R + line[..., 1], b[0] + R + line[..., 0]], axis=1)
            ahead = far_x * jnp.cos(theta) + far_y * jnp.sin(theta)
            ok_far = ok_far & (turn_far <= gap_turn) & seen & (ahead > min_reach)
            score_far = jnp.where(ok_far, far_d / params.gap_dist + turn_far / gap_turn,
                                  jnp.inf)
            return idx_far[jnp.argmin(score_far)], jnp.any(ok_far)

        def bridge(_):
            # At a dead end (a stub left beside the stroke), step back and bridge from there,
            # dropping the stub's last points from the path *(ours)*, but only to a point
            # farther ahead than the dead end: at the arm's true end, a point skipped beside
            # the path or a spur is no continuation. Both searches run as one (vmap): one copy
            # in the compiled program.
            back = jnp.minimum(params.history, count - 2)
            b = pts[path[count - 1 - back]]
            hb = pts[path[jnp.maximum(count - 1 - back - params.history, 0)]]
            past_b = (b - hb).astype(jnp.float32)
            theta_b = jnp.arctan2(past_b[1], past_b[0])
            dead_end = (c - b).astype(jnp.float32)
            reach_c = dead_end[0] * jnp.cos(theta_b) + dead_end[1] * jnp.sin(theta_b)
            picks, founds = jax.vmap(bridge_from)(
                jnp.stack([c, b]), jnp.stack([theta_past, theta_b]),
                jnp.stack([jnp.float32(-jnp.inf), reach_c]))
            (pick, pick_b), (found, found_b) = picks, founds
            use_b = ~found & found_b & (back > 0)
            return (jnp.where(use_b, pick_b, pick), found | use_b,
                    jnp.where(use_b, back, 0).astype(jnp.int32))

        far_pick, far_found, drop = lax.cond(
            any_near, lambda _: (jnp.int32(-1), jnp.array(False), jnp.int32(0)), bridge, None)
        pick = jnp.where(any_near, idx[jnp.argmin(score)], far_pick)
        found = any_near | far_found
        count = count - drop
        path = path.at[count].set(jnp.where(found, pick, -1))
        used = used.at[pick].set(used[pick] | found)
        return path, count + found.astype(jnp.int32), used, ~found, gap | (found & ~any_near)

    path = jnp.full((K,), -1, jnp.int32).at[0].set(first).at[1].set(second)
    used = used.at[first].set(True).at[second].set(True)
    state = (path, jnp.int32(2), used, jnp.array(False), jnp.array(False))
    path, count, used, _, gap = lax.while_loop(lambda s: ~s[3] & (s[1] < K), body, state)
    return path, count, used, gap


def _candidates(index, used, c, offsets, R):
    """Point indices at integer offsets (M, 2) from c, and which are unused points."""
    idx = index[c[1] + R + offsets[:, 1], c[0] + R + offsets[:, 0]]
    return idx, (idx >= 0) & ~used[jnp.maximum(idx, 0)]


def _walk_both_ways(start, pts, valid, index, inside, params: BackboneParams):
    """Walk from a start point both ways; the joined path (K,) int32 and its length."""
    K = pts.shape[0]
    used = ~valid
    idx, ok = _candidates(index, used.at[start].set(True), pts[start],
                          _disk_offsets(params.th_dist), math.ceil(params.gap_dist))
    second = idx[jnp.argmax(ok)]  # the nearest neighbour (offsets are sorted by distance)
    isolated = ~jnp.any(ok)
    second = jnp.where(isolated, start, second)

    def walk(used, ends):  # a scan of two: one copy of the walk in the compiled program
        path, count, used, gap = _walk(ends[0], ends[1], used, pts, index, inside, params)
        return used, (path, count, gap)

    _, (paths, counts, gaps) = lax.scan(walk, used, jnp.array([[start, second],
                                                               [second, start]]))
    (a_path, b_path), (a_count, b_count), (a_gap, b_gap) = paths, counts, gaps
    j = jnp.arange(K)
    from_b = b_path[jnp.clip(b_count - 1 - j, 0, K - 1)]
    from_a = a_path[jnp.clip(j - b_count + 2, 0, K - 1)]
    count = a_count + b_count - 2
    path = jnp.where(j < b_count, from_b, jnp.where(j < count, from_a, -1))
    count = jnp.where(isolated, 1, count)
    path = jnp.where(isolated, jnp.where(j == 0, start, -1), path)
    return path, count, a_gap | b_gap


def _clearance(mask, p, direction, max_len: float = 64.0, step: float = 0.5):
    """Distance (m,) from points p (m, 2) along unit directions (m, 2) to the first pixel
    outside the mask (or the image)."""
    H, W = mask.shape
    t = jnp.arange(step, max_len + step, step, dtype=p.dtype)
    q = p[:, None, :] + t[None, :, None] * direction[:, None, :]
    ix = jnp.round(q[..., 0]).astype(jnp.int32)
    iy = jnp.round(q[..., 1]).astype(jnp.int32)
    inb = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    inside = inb & mask[jnp.clip(iy, 0, H - 1), jnp.clip(ix, 0, W - 1)]
    first_out = jnp.argmax(~inside, axis=1)
    return jnp.where(jnp.any(~inside, axis=1), t[first_out], max_len)


def _trimmed_interval(dense, mask, window: float, chord: float = 4.0):
    """Arc-length interval [lo, hi] of a dense curve (m, 2) with both ends trimmed to where
    the clearance ahead equals the half-width (searched within ``window`` px of each end)."""
    s = arc_length(dense)
    # Chord directions over ±chord px of arc: robust to a hook in the last pixels.
    def at(t):
        return jnp.stack([jnp.interp(t, s, dense[:, 0]), jnp.interp(t, s, dense[:, 1])], -1)
    ahead, behind = at(jnp.stack([s + chord, s - chord]))
    tangent = ahead - behind
    norm = jnp.linalg.norm(tangent, axis=-1, keepdims=True)
    tangent = tangent / jnp.where(norm > 0, norm, 1.0)
    normal = jnp.stack([-tangent[:, 1], tangent[:, 0]], -1)
    # One clearance search for the four directions (one copy in the compiled program).
    left, right, ahead_base, ahead_tip = jax.vmap(lambda d: _clearance(mask, dense, d))(
        jnp.stack([normal, -normal, -tangent, tangent]))
    half_width = 0.5 * (left + right)
    near_base = s <= window
    near_tip = s >= s[-1] - window
    ok_base = near_base & (ahead_base >= half_width)
    ok_tip = near_tip & (ahead_tip >= half_width)
    lo = jnp.where(jnp.any(ok_base), jnp.min(jnp.where(ok_base, s, jnp.inf)), 0.0)
    hi = jnp.where(jnp.any(ok_tip), jnp.max(jnp.where(ok_tip, s, -jnp.inf)), s[-1])
    bad = hi <= lo
    return jnp.where(bad, 0.0, lo), jnp.where(bad, s[-1], hi)


def trace_backbone(
    points: Bool[Array, "H W"],
    mask: Bool[Array, "H W"],
    proximal: Float[Array, "P 2"] | None = None,
    distal: Float[Array, "Q 2"] | None = None,
    params: BackboneParams | None = None,
    previous: Float[Array, "N 2"] | None = None,
    previous_valid: Bool[Array, ""] | None = None,
) -> Backbone:
    """The ordered backbone of one frame (paper §3.2.2).

    points : (H, W) bool skeletal points (e.g. :func:`~octojax.skeleton.skeletal_points`).
    mask : (H, W) bool silhouette (points outside it are ignored; used to trim the ends).
    proximal, distal : (P, 2), (Q, 2) pixel polygons (x, y) around where the base and the
        tip move (the user's second action); both or neither.
    previous, previous_valid : the previous frame's curve (N, 2) and whether it is valid
        (the temporal prior, see :func:`track_backbones`).
    Returns a :class:`Backbone`.
    """
    params = traced_floats(BackboneParams() if params is None else params)
    prox, dist = _polygons("trace_backbone", proximal, distal)
    points, mask = jnp.asarray(points, bool), jnp.asarray(mask, bool)
    if mask.ndim != 2 or points.shape != mask.shape or 0 in mask.shape:
        raise InputError("trace_backbone needs points and mask of one shape (H, W), one frame "
                         f"(track_backbones takes (T, H, W)); got {points.shape} and "
                         f"{mask.shape}.")
    if previous is not None:
        previous = jnp.asarray(previous, jnp.float32)
        if previous.shape != (params.n_points, 2):
            raise InputError(f"trace_backbone's previous curve must have shape (n_points, 2) ="
                             f" {(params.n_points, 2)}; got {previous.shape}.")
    return _trace(points, mask, prox, dist, params, previous,
                  None if previous is None else jnp.asarray(
                      True if previous_valid is None else previous_valid, bool))


def _polygons(caller, proximal, distal):
    """Both polygons or neither; host polygons are padded to a bucketed size (one compiled
    kernel for many), traced ones (inside vmap) pass as they are."""
    if (proximal is None) != (distal is None):
        raise InputError(f"{caller} needs both polygons (proximal and distal) or neither.")
    if proximal is None:
        return None, None

    def one(polygon):
        return polygon if isinstance(polygon, jax.core.Tracer) else jnp.asarray(
            pad_polygon(polygon))

    return one(proximal), one(distal)


@eqx.filter_jit
def _trace(points, mask, proximal, distal, params, previous, previous_valid):
    H, W = mask.shape
    K = params.max_points
    R = math.ceil(params.gap_dist)
    strokes = prune(thin(points & mask), params.prune_length)
    junctions = junction_points(strokes)
    n_total = jnp.sum(strokes)
    ys, xs = jnp.nonzero(strokes, size=K, fill_value=0)
    pts = jnp.stack([xs, ys], -1).astype(jnp.int32)  # (K, 2) (x, y)
    valid = jnp.arange(K) < n_total
    ptsf = pts.astype(jnp.float32)
    if previous is not None:
        d_prev = jnp.min(jnp.linalg.norm(ptsf[:, None] - previous[None], axis=-1), axis=1)
        near_prev = (d_prev <= params.max_jump) | ~previous_valid
        # No point near the prior (the body moved farther, or the prior was debris): trace
        # this frame afresh (flagged ``jump``) rather than lose every frame from here on.
        valid = valid & (near_prev | ~jnp.any(valid & near_prev))
    row = jnp.where(valid, ys + R, H + 2 * R)  # invalid points scatter out of bounds
    index = jnp.full((H + 2 * R, W + 2 * R), -1, jnp.int32)
    index = index.at[row, xs + R].set(jnp.arange(K, dtype=jnp.int32), mode="drop")

    # Start places.
    polygons = proximal is not None
    if polygons:
        a = _polygon_distance(ptsf, proximal)
        b = _polygon_distance(ptsf, distal)
        t = a / jnp.maximum(a + b, 1e-6)
        outside = (a > 0) & (b > 0)
        places = jnp.linspace(0.35, 0.65, params.n_starts) if params.n_starts > 1 else \
            jnp.array([0.5])
        cost = jnp.abs(t[None] - places[:, None]) + jnp.where(outside, 0.0, 1.0)[None]
    else:
        n = jnp.maximum(jnp.sum(valid), 1)
        centroid = jnp.sum(jnp.where(valid[:, None], ptsf, 0.0), 0) / n
        spread = jnp.sqrt(jnp.sum(jnp.where(valid[:, None], (ptsf - centroid[None]) ** 2, 0.0)) / n)
        shifts = jnp.linspace(-0.3, 0.3, params.n_starts) if params.n_starts > 1 else \
            jnp.zeros(1)
        targets = centroid[None] + shifts[:, None] * spread * jnp.array([[1.0, 0.0]])
        cost = jnp.linalg.norm(ptsf[None] - targets[:, None], axis=-1)
    if previous is not None:
        to_middle = jnp.linalg.norm(ptsf - previous[None, previous.shape[0] // 2], axis=-1)
        cost = cost.at[0].set(jnp.where(previous_valid, to_middle, cost[0]))
    starts = jnp.argmin(jnp.where(valid[None], cost, jnp.inf), axis=1).astype(jnp.int32)

    inside = jnp.pad(mask, R)
    # lax.map, not vmap: each walk's rare gap search then stays a real branch (lax.cond).
    paths, counts, gaps = lax.map(
        lambda s: _walk_both_ways(s, pts, valid, index, inside, params), starts)

    def ends_of(path, count):
        return ptsf[path[0]], ptsf[path[jnp.maximum(count - 1, 0)]]

    e0, e1 = jax.vmap(ends_of)(paths, counts)  # (S, 2) each
    if polygons:
        a0, a1 = _polygon_distance(e0, proximal), _polygon_distance(e1, proximal)
        b0, b1 = _polygon_distance(e0, distal), _polygon_distance(e1, distal)
        reach = params.reach
        both = ((a0 <= reach) & (b1 <= reach)) | ((a1 <= reach) & (b0 <= reach))
        flip = (a1 - b1) < (a0 - b0)  # end 1 is the base
    else:
        both = jnp.zeros(counts.shape, bool)
        flip = jnp.zeros(counts.shape, bool)
    best = jnp.argmax(counts + K * both.astype(jnp.int32))
    path, count, gap, flip = paths[best], counts[best], gaps[best], flip[best]

    # Ordered coordinates, base first.
    j = jnp.arange(K)
    order = jnp.where(flip, jnp.clip(count - 1 - j, 0, K - 1), j)
    xy = ptsf[jnp.maximum(path[order], 0)]
    on = j < count
    xy = jnp.where(on[:, None], xy, xy[None, jnp.maximum(count - 1, 0)])
    s = arc_length(xy, on)
    total = s[count - 1]
    u = s / jnp.maximum(total, 1e-6)
    coef = fit_smoothing_spline(xy, on.astype(jnp.float32), u, params.n_basis,
                                params.smoothing)
    # ≥ 800 dense points (≤ 1 px apart on a 800 px arm) whatever n_points: the ends are
    # trimmed and resampled on this polyline
    n_dense = max(8 * params.n_points, 800)
    dense = evaluate_spline(coef, jnp.linspace(0.0, 1.0, n_dense, dtype=jnp.float32))
    if params.trim_ends:
        lo, hi = _trimmed_interval(dense, mask, window=4 * params.gap_dist)
    else:
        lo, hi = jnp.float32(0.0), arc_length(dense)[-1]
    curve = resample_by_arc_length(dense, params.n_points, lo, hi)
    length = hi - lo

    if previous is not None and not polygons:
        same = jnp.mean(jnp.linalg.norm(curve - previous, axis=-1))
        swapped = jnp.mean(jnp.linalg.norm(curve[::-1] - previous, axis=-1))
        curve = jnp.where(previous_valid & (swapped < same), curve[::-1], curve)

    bit = {k: jnp.int32(v) for k, v in FLAGS.items()}
    flags = jnp.where(n_total == 0, bit["empty"], 0)
    flags |= jnp.where((n_total > 0) & ((length < params.min_length) | (count < 2)),
                       bit["short"], 0)
    flags |= jnp.where(gap, bit["gap_bridged"], 0)
    flags |= jnp.where(n_total > K, bit["truncated"], 0)
    if polygons:
        flags |= jnp.where(_polygon_distance(curve[:1], proximal)[0] > params.reach,
                           bit["base_not_reached"], 0)
        flags |= jnp.where(_polygon_distance(curve[-1:], distal)[0] > params.reach,
                           bit["tip_not_reached"], 0)
    on_path = pts[jnp.maximum(path, 0)]
    on_junction = jnp.any(on & junctions[on_path[:, 1], on_path[:, 0]])
    flags |= jnp.where(on_junction, bit["junction"], 0)
    flags |= jnp.where(euler_number(mask) < 1, bit["coiled"], 0)
    flags = jnp.where(n_total == 0, bit["empty"], flags)
    used_fraction = count / jnp.maximum(n_total, 1)
    flags |= jnp.where((n_total > 0) & (used_fraction < params.min_used), bit["points_left"], 0)
    if previous is not None:
        moved = jnp.mean(jnp.linalg.norm(curve - previous, axis=-1))
        has_curve = (flags & INVALID) == 0  # no jump test on an empty or short frame
        flags |= jnp.where(has_curve & previous_valid & (moved > params.max_jump), bit["jump"],
                           0)
    ok = (flags & INVALID) == 0
    curve = jnp.where(ok, curve, jnp.nan)
    return Backbone(curve, jnp.broadcast_to(ok, (params.n_points,)), flags,
                    jnp.where(ok, length, 0.0), jnp.where(ok, used_fraction, 0.0))


def track_backbones(
    points: Bool[Array, "T H W"],
    masks: Bool[Array, "T H W"],
    proximal: Float[Array, "P 2"] | None = None,
    distal: Float[Array, "Q 2"] | None = None,
    params: BackboneParams | None = None,
    temporal: bool = False,
) -> Backbone:
    """Backbones of one view's recording: (T, H, W) skeletal points and silhouettes →
    :class:`Backbone` with a leading T axis.

    ``temporal=False`` (the paper): every frame alone, ``vmap`` over T. ``temporal=True``
    *(ours)*: ``lax.scan`` over T with the last valid curve as a prior — stroke points farther
    than ``params.max_jump`` from it are ignored (unless that leaves none: then none is),
    the first start is the point nearest its middle, the orientation follows it
    when there are no polygons, and a curve moving farther than ``max_jump`` is flagged
    ``jump``.
    """
    params = traced_floats(BackboneParams() if params is None else params)
    prox, dist = _polygons("track_backbones", proximal, distal)
    points = jnp.asarray(points, bool)
    masks = jnp.asarray(masks, bool)
    if points.ndim != 3 or points.shape != masks.shape:
        raise InputError("track_backbones needs points and masks of one shape (T, H, W); got "
                         f"{points.shape} and {masks.shape}.")
    if 0 in masks.shape:
        raise InputError("track_backbones needs at least one frame of at least one pixel; got"
                         f" masks of shape {masks.shape}.")
    return _track(points, masks, prox, dist, params, temporal)


@eqx.filter_jit
def _track(points, masks, prox, dist, params, temporal):
    if not temporal:
        return jax.vmap(lambda p, m: _trace(p, m, prox, dist, params, None, None))(points, masks)

    def step(carry, frame):
        prev, prev_ok = carry
        result = _trace(frame[0], frame[1], prox, dist, params, prev, prev_ok)
        ok = result.valid[0]
        return (jnp.where(ok, result.curve, prev), prev_ok | ok), result

    init = (jnp.zeros((params.n_points, 2), jnp.float32), jnp.array(False))
    return lax.scan(step, init, (points, masks))[1]
