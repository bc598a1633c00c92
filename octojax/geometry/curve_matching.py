"""Matching two ordered 2D curves along epipolar lines (paper §3.3; Yekutieli et al. 2007).

For each point of curve 1 its epipolar line is intersected with every segment of curve 2's
polyline. When the line crosses curve 2 several times, the crossing is chosen by a small
dynamic programme over the whole curve *(ours; the paper asks for the crossing "consistent with
the order along the arm")*: the chosen positions along curve 2 must not go backwards (both curves
run base → tip) and each step should be close to the mean step (the ratio of the curves'
sampled lengths: both are sampled evenly in arc length); the sum of squared deviations is
minimised. Crossings at a shallow angle (the line nearly tangent to curve 2: the position along
the line is ill-conditioned) and points whose line misses curve 2 are then *bridged*: their
position along curve 2 is interpolated linearly from the nearest reliable neighbours. An end
of curve 1 without a reliable crossing is matched to the same end of curve 2 when that lies
on its epipolar line (both curves run base → tip), else the end stretch is extrapolated with
the slope next to it. Bridged positions off the
(slightly extended) ends of curve 2 are left unmatched.

Everything is a pure JAX kernel for one pair of curves, differentiable with respect to F (the
crossing positions are smooth functions of the lines) and ``vmap``-able over frames.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from octojax.geometry.epipolar import epipolar_lines

_BIG = 1e12
_BACK = 100.0  # weight of a step backwards along curve 2 (per squared segment)


class CurveMatch(eqx.Module):
    """Where each point of curve 1 (N,) falls on curve 2.

    points : (N, 2) the matched points on curve 2 (NaN where ``valid`` is False).
    position : (N,) their position along curve 2 in segment units (k + t: between vertices k
        and k + 1); NaN where not valid.
    valid : (N,) a match exists (direct or bridged).
    bridged : (N,) the match was interpolated from neighbours (tangent line or no crossing).
    angle : (N,) degrees between the epipolar line and curve 2 at the chosen crossing (0 where
        there is none); small angles are what get bridged.
    """

    points: Float[Array, "N 2"]
    position: Float[Array, " N"]
    valid: Bool[Array, " N"]
    bridged: Bool[Array, " N"]
    angle: Float[Array, " N"]


def _crossings(lines, curve2, valid2, max_candidates: int, end_extension: float, rate):
    """Up to ``max_candidates`` crossings of each line (N, 3) with the polyline (M, 2), its
    end segments extended by ``end_extension`` pixels, the nearest first to the position that
    even sampling predicts (``rate`` segments per point): positions u (N, K) in segment
    units, ok (N, K), sine of the crossing angle (N, K)."""
    d = lines[:, :2] @ curve2.T + lines[:, 2:3]  # (N, M) signed distances, pixels
    d0, d1 = d[:, :-1], d[:, 1:]
    seg_ok = valid2[:-1] & valid2[1:]
    denom = d0 - d1
    safe = jnp.where(denom == 0, 1.0, denom)
    t = d0 / safe
    seg = curve2[1:] - curve2[:-1]
    seg_len = jnp.sqrt(jnp.sum(seg * seg, axis=-1) + 1e-24)
    j = jnp.arange(d0.shape[1])
    first = jnp.argmax(seg_ok)
    last = d0.shape[1] - 1 - jnp.argmax(seg_ok[::-1])
    ext = end_extension / seg_len
    # a line through a vertex crosses both segments there: a little slack, so that rounding
    # does not make it miss both
    lo = jnp.where(j == first, -ext, 0.0)[None, :] - 1e-6
    hi = jnp.where(j == last, 1.0 + ext, 1.0)[None, :] + 1e-6
    cross = seg_ok[None, :] & (denom != 0) & (t >= lo) & (t <= hi)
    sine = jnp.abs(denom) / seg_len[None, :]  # |component of the segment along the normal|
    jf = j.astype(d.dtype)[None, :]
    # crossings first, nearest to where the even-sampling prior expects them
    prior = (rate * jnp.arange(d.shape[0], dtype=d.dtype) + first)[:, None]
    key = jnp.where(cross, jnp.abs(jf + lax.stop_gradient(t) - prior), jnp.inf)
    _, idx = lax.top_k(-key, max_candidates)
    take = lambda a: jnp.take_along_axis(jnp.broadcast_to(a, d0.shape), idx, axis=1)  # noqa: E731
    return take(jf + t), take(cross), jnp.clip(take(sine), 0.0, 1.0)


def _monotone_path(u, ok, rate, u0, backtrack_tol: float, prior_weight: float,
                   skip_cost: float, max_skip: int):
    """Dynamic programme over the points: each point takes one of its candidates u (N, K) or
    is skipped (``skip_cost`` each, at most ``max_skip`` in a row). Costs: the squared
    deviation of each step along curve 2 from ``rate`` per point (both curves are sampled
    evenly in arc length, so true steps vary about their mean ratio of lengths); 100 per
    squared segment a step goes backwards beyond ``backtrack_tol``; ``prior_weight`` times the
    squared distance from the even-sampling prior ``u0 + rate·i`` (keeps a path from starting
    on a wrong crossing far along curve 2). Skipping is what a point does whose line is
    tangent to curve 2 or missed its true crossing. Returns the chosen slot (N,) and whether
    the point took part (N,)."""
    N, K = u.shape
    G = max_skip + 1
    gaps = jnp.arange(1, G + 1, dtype=u.dtype)  # row i - g, g = 1 … G

    def forward(carry, inp):
        cost_h, u_h, start_cost = carry  # (G, K) costs / positions of rows i-1 … i-G
        u_i, ok_i, i = inp
        step = u_i[None, None, :] - u_h[:, :, None]  # (G, K_prev, K)
        dev = step - rate * gaps[:, None, None]
        back = jnp.maximum(-step - backtrack_tol, 0.0)
        total = (cost_h[:, :, None] + dev * dev + _BACK * back * back
                 + skip_cost * (gaps - 1)[:, None, None])
        flat = total.reshape(G * K, K)
        best = jnp.argmin(flat, axis=0)
        via = jnp.min(flat, axis=0)
        fresh = start_cost  # start the path here: every earlier point skipped
        off = u_i - rate * i - u0
        new = jnp.minimum(via, fresh) + prior_weight * off * off
        new = jnp.where(ok_i, new, _BIG)
        pointer = jnp.where(via <= fresh, best, -1)  # -1: the path starts here
        carry = (jnp.concatenate([new[None], cost_h[:-1]]),
                 jnp.concatenate([u_i[None], u_h[:-1]]), start_cost + skip_cost)
        return carry, pointer

    init = (jnp.full((G, K), _BIG, u.dtype), jnp.zeros((G, K), u.dtype),
            jnp.zeros((), u.dtype))
    (cost_h, _, _), pointers = lax.scan(forward, init, (u, ok, jnp.arange(N, dtype=u.dtype)))
    # the path ends in one of the last G rows; the rows after it are skipped
    end_cost = cost_h + skip_cost * jnp.arange(G, dtype=u.dtype)[:, None]
    e = jnp.argmin(end_cost.reshape(-1))
    end_row, end_slot = N - 1 - e // K, e % K
    any_path = jnp.min(end_cost) < _BIG / 2

    def backward(carry, inp):
        row, slot = carry
        i, pointer = inp
        here = i == row
        p = pointer[slot]
        prev_row = jnp.where(p >= 0, i - 1 - p // K, -1)
        carry = (jnp.where(here, prev_row, row), jnp.where(here, jnp.maximum(p, 0) % K, slot))
        return carry, (jnp.where(here, slot, 0), here)

    _, (slots, used) = lax.scan(backward, (end_row, end_slot), (jnp.arange(N), pointers),
                                reverse=True)
    return slots, used & any_path


def _bridge(values, reliable, lo, hi, reach: int = 5):
    """Fill unreliable entries of values (N,): linear interpolation between the nearest
    reliable ones on both sides; before the first (after the last) reliable entry, linear
    extrapolation with the slope over the ``reach`` entries next to it. Returns (values,
    defined): undefined where the result leaves [lo, hi] or fewer than two entries are
    reliable (nothing to extrapolate from)."""
    N = values.shape[0]
    i = jnp.arange(N)
    prev = lax.cummax(jnp.where(reliable, i, -1))
    nxt = lax.cummin(jnp.where(reliable, i, N), reverse=True)
    inner = (prev >= 0) & (nxt < N)
    p, n = jnp.clip(prev, 0, N - 1), jnp.clip(nxt, 0, N - 1)
    span = jnp.where(n > p, n - p, 1)
    w = (i - p) / span
    out = values[p] * (1 - w) + values[n] * w
    first, last = jnp.argmax(reliable), N - 1 - jnp.argmax(reliable[::-1])
    a = jnp.where(nxt[jnp.minimum(first + reach, N - 1)] < N,
                  nxt[jnp.minimum(first + reach, N - 1)], last)  # second anchor after first
    b = jnp.where(prev[jnp.maximum(last - reach, 0)] >= 0,
                  prev[jnp.maximum(last - reach, 0)], first)  # second anchor before last
    slope_a = (values[a] - values[first]) / jnp.maximum(a - first, 1)
    slope_b = (values[last] - values[b]) / jnp.maximum(last - b, 1)
    out = jnp.where(prev < 0, values[first] + slope_a * (i - first), out)
    out = jnp.where(nxt >= N, values[last] + slope_b * (i - last), out)
    out = jnp.where(reliable, values, out)
    two = jnp.sum(reliable) >= 2
    defined = reliable | ((inner | two) & (out >= lo) & (out <= hi))
    return out, defined


def _outliers(u, reliable, rate, window: int):
    """Entries of u (N,) farther than ``3 + 3·rate`` from the median of the reliable entries
    in a window of ``window`` points centred on them, each shifted by its expected offset."""
    N = u.shape[0]
    h = window // 2
    offsets = jnp.arange(-h, h + 1)
    idx = jnp.arange(N)[:, None] + offsets[None, :]
    inside = (idx >= 0) & (idx < N)
    idx = jnp.clip(idx, 0, N - 1)
    neighbours = jnp.where(inside & reliable[idx], u[idx] - rate * offsets[None, :], jnp.nan)
    med = jnp.nanmedian(neighbours, axis=1)
    return reliable & jnp.isfinite(med) & (jnp.abs(u - med) > 3.0 + 3.0 * rate)


def _point_at(curve, position, valid):
    """Points (N, 2) at positions (N,) in segment units along the polyline (M, 2) through its
    valid points (M,): a gap is bridged by a straight segment, and positions beyond the valid
    ends extrapolate along the end segments (never towards an invalid point's placeholder)."""
    M = curve.shape[0]
    curve = jnp.stack([_bridge(curve[:, d], valid, -jnp.inf, jnp.inf, reach=1)[0]
                       for d in range(curve.shape[1])], axis=-1)
    k = jnp.clip(jnp.floor(position), 0, M - 2).astype(jnp.int32)
    t = (position - k)[:, None]
    return curve[k] * (1 - t) + curve[k + 1] * t


def match_curves(
    F: Float[Array, "3 3"],
    curve1: Float[Array, "N 2"],
    curve2: Float[Array, "M 2"],
    valid1: Bool[Array, " N"] | None = None,
    valid2: Bool[Array, " M"] | None = None,
    *,
    min_angle: float = 10.0,
    max_candidates: int = 6,
    backtrack_tol: float = 0.5,
    end_extension: float = 3.0,
    window: int = 7,
    prior_weight: float = 0.0,
    skip_cost: float = 4.0,
    max_skip: int = 40,
) -> CurveMatch:
    """Match each point of curve 1 to curve 2 along its epipolar line ``F x1`` (paper §3.3).

    Parameters
    ----------
    F : (3, 3) fundamental matrix, ``x2ᵀ F x1 = 0`` (:func:`fundamental_from_projections`).
    curve1 : (N, 2), curve2 : (M, 2) undistorted pixels, both ordered base → tip.
    valid1, valid2 : (N,), (M,) bool; invalid points take no part (default: all valid).
    min_angle : degrees; crossings at a shallower angle between line and curve are bridged.
    max_candidates : crossings per line considered (the nearest to the even-sampling prior).
    backtrack_tol : how far (segment units) the position along curve 2 may go backwards
        freely (noise); farther steps back cost 100 per squared segment.
    end_extension : pixels; curve 2's end segments are extended straight by this much, so
        that the end points of curve 1 still match when curve 2 stops slightly short.
    window : points; a crossing farther than ``3 + 3·rate`` segments from the median of the
        reliable crossings within ``window`` points (rate: the mean step) is an outlier and is
        bridged instead (a line that missed its true crossing and took another).
    prior_weight : weight of the even-sampling prior in the crossing choice, per squared
        segment (0.01: 10 segments off the prior cost as much as 1 segment off the mean step).
    skip_cost, max_skip : the price of leaving a point out of the crossing choice (it is then
        bridged), in squared segments, and the most points left out in a row.

    Returns a :class:`CurveMatch`.
    """
    curve1, curve2 = jnp.asarray(curve1), jnp.asarray(curve2)
    N, M = curve1.shape[0], curve2.shape[0]
    valid1 = jnp.ones((N,), bool) if valid1 is None else jnp.asarray(valid1, bool)
    valid2 = jnp.ones((M,), bool) if valid2 is None else jnp.asarray(valid2, bool)
    c1 = jnp.where(valid1[:, None], curve1, 0.0)
    c2 = jnp.where(valid2[:, None], curve2, 0.0)
    lines = epipolar_lines(F, c1)
    # the expected step along curve 2 per point of curve 1: the ratio of their valid spans
    rate = (jnp.maximum(jnp.sum(valid2) - 1, 1) / jnp.maximum(jnp.sum(valid1) - 1, 1)).astype(
        c1.dtype)
    u, ok, sine = _crossings(lines, c2, valid2, min(max_candidates, M - 1), end_extension, rate)
    ok = ok & valid1[:, None]
    first2 = jnp.argmax(valid2).astype(c1.dtype)
    # the choice is discrete: no gradient flows through it (only through the chosen crossings)
    slot, used = _monotone_path(lax.stop_gradient(u), ok, rate, first2, backtrack_tol,
                                prior_weight, skip_cost, max_skip)
    chosen = slot[:, None] == jnp.arange(u.shape[1])[None]  # one-hot (N, C): a select, no gather
    pick = lambda a: jnp.sum(jnp.where(chosen, a, 0), axis=1).astype(a.dtype)  # noqa: E731
    u_i, ok_i, sin_i = pick(u), pick(ok) & used, pick(sine)
    reliable = ok_i & (sin_i >= jnp.sin(jnp.deg2rad(min_angle)))
    crossed = reliable & ~_outliers(lax.stop_gradient(u_i), reliable, rate, window)
    # Ends: both curves run from the base to the tip, so when an end of curve 1 has no
    # reliable crossing (its stretch runs along the epipolar lines) but the matching end of
    # curve 2 lies within ``end_extension`` of its epipolar line, the two ends correspond.
    first2, last2 = jnp.argmax(valid2), M - 1 - jnp.argmax(valid2[::-1])
    first1, last1 = jnp.argmax(valid1), N - 1 - jnp.argmax(valid1[::-1])
    near = lambda i, k: jnp.abs(lines[i, :2] @ c2[k] + lines[i, 2]) <= end_extension  # noqa
    anchor_first = ~crossed[first1] & near(first1, first2)
    anchor_last = ~crossed[last1] & near(last1, last2)
    idx = jnp.arange(N)
    anchored = ((idx == first1) & anchor_first) | ((idx == last1) & anchor_last)
    u_i = jnp.where((idx == first1) & anchor_first, first2.astype(u_i.dtype), u_i)
    u_i = jnp.where((idx == last1) & anchor_last, last2.astype(u_i.dtype), u_i)
    reliable = crossed | anchored
    # positions off the (extended) ends of curve 2 cannot be matched
    seg_len = jnp.sqrt(jnp.sum(jnp.diff(c2, axis=0) ** 2, axis=-1) + 1e-24)
    lo = first2 - end_extension / seg_len[jnp.minimum(first2, M - 2)]
    hi = last2 + end_extension / seg_len[jnp.maximum(last2 - 1, 0)]
    position, defined = _bridge(jnp.where(reliable, u_i, 0.0), reliable, lo, hi)
    valid = defined & valid1 & jnp.any(reliable)
    position = jnp.where(valid, position, jnp.nan)
    points = jnp.where(valid[:, None],
                       _point_at(c2, jnp.where(valid, position, 0.0), valid2), jnp.nan)
    angle = jnp.where(ok_i, jnp.rad2deg(jnp.arcsin(jnp.minimum(sin_i, 1 - 1e-7))), 0.0)
    return CurveMatch(points, position, valid, valid & ~crossed, angle)

