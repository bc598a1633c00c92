"""Kinematics of 3D backbones: arc length, curvature and torsion along the arm, the bend point
of a reach, tip speed and elongation.

Inputs are what a result stores: backbones ``points (T, N, 3)`` (mm), ordered base → tip, NaN
where a frame or point failed, with an optional ``valid (T, N)``, and ``time (T,)`` (s).
Lengths in :class:`KinematicsParams` are fractions of the arm's length L in each frame.

**Smoothing** (ours). Reconstructed points carry ~0.5–1 mm of noise, so derivatives come from
local polynomial regression (Savitzky–Golay with a smooth kernel; Cleveland 1979,
doi:10.1080/01621459.1979.10481038): around each point a cubic is fitted by weighted least
squares in arc length, with tricube weights of half-width ``h = window · L`` (``window`` = 0.1:
20 mm on a 200 mm arm; at least 5 point spacings, for curves of few points). Its value and
derivatives at the point give the smoothed position and r′, r″, r‴. The fit runs twice:
first in the raw points' chord length (which noise inflates), then in the arc length of the
first fit's curve; ``s`` is the arc length of the second, from
the first valid point (the base). Ends: within h of the base or the tip the window is cut
short (a one-sided fit, same kernel); positions and ``s`` are kept there, but curvature and
torsion are NaN within ``end_trim · h`` (default h/2) of either end, where those fits are
several times noisier.

**Curvature and torsion** (Frenet–Serret, parametrisation-free): κ = |r′ × r″| / |r′|³ and
τ = (r′ × r″) · r‴ / |r′ × r″|² (1/mm; a right-handed helix has τ > 0). Features shorter than
~h are blurred: on a helix of radius a and pitch 2πb the cubic's bias in κ is about
−0.05 h² / (a² + b²). Torsion is undefined where the curve is straight: it is NaN where
``κ · h < torsion_min_turning`` (the curve turns less than that many radians over the window,
so its osculating plane is set by noise).

**Bend point** (reaching, Gutfreund et al. 1996, doi:10.1152/jn.1996.76.1.494; 1998): the
junction of the nearly straight proximal part and the curled distal part, defined as the
centre of the curvature's rise — for a rise symmetric about it, the point where the curvature
is half-way from the proximal to the distal level. It is measured on turning angles (angles
between smoothed tangents, far less noisy than curvature), with tangents from local quadratics
over the wider ``h_b = bend_window · L`` (0.2: 40 mm): a zone [c − Z, c + Z]
(``Z = bend_zone · h_b``) holds the rise; the levels κ_p and κ_d are the turning rates over up
to h_b of arm on either side of it; the bend is where a sharp step from κ_p to κ_d would turn
the arm by the angle Θ it turns over the zone, ``c ← (c + Z) − (Θ − 2Z κ_p) / (κ_d − κ_p)``,
exact for any rise symmetric about c. This is iterated from a first guess (the best two-level
step fit of the curvature profile) until the zone is centred on the bend it measures.
``bend_s`` is c (mm from the base), ``bend_point`` the smoothed curve there.
No bend (NaN, flag ``no_bend``) where the distal level is not clearly above the proximal one:
``(κ_d − κ_p) · L < bend_min_turning`` or ``κ_d < bend_min_ratio · κ_p`` (a straight arm, or
one curved evenly). NaN with flag ``bend_at_end`` where a level has less than
``bend_min_part · h_b`` of arm with curvature beside the zone, or the iteration does not
settle: a bend just formed at the base or run out to the tip (with the defaults, bends closer
than about L/4 to an end). These limits come from the noise; tests/test_analysis.py and
experiments/eval_kinematics.py measure the accuracy on noisy and on tracked backbones.

**Speeds** are central differences in time (one-sided at the first and last frame; ``time``
strictly increasing); a NaN value (a failed frame, a frame without a bend) makes its own and
its neighbours' speeds NaN. The tip is each frame's last point, smoothed; a frame whose last
(first) point is invalid counts as NaN for the tip (bend) speed, since another point of the arm
would stand in for its tip (``s`` would start elsewhere).

Pure JAX: jit-compatible (the public functions compile once per input shape), differentiable
(finite gradients, also for straight curves).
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
from octojax.geometry._checks import is_concrete
from octojax.params import is_int

#: Per-frame flag bits of :class:`Kinematics`.
FLAGS = {
    "no_curve": 1,  # fewer than ``degree + 2`` distinct valid points: every output is NaN
    "gaps": 2,  # some points are invalid (NaN there; the fits bridge the gap)
    "no_bend": 4,  # the distal curvature is not clearly above the proximal one: no bend point
    "bend_at_end": 8,  # the bend is too near the base or the tip to be measured: NaN
}

_TINY = 1e-30


def describe_flags(flags: int) -> list[str]:
    """The names of the bits set in a :class:`Kinematics`' ``flags``."""
    return [name for name, bit in FLAGS.items() if int(flags) & bit]


class KinematicsParams(eqx.Module):
    """Parameters of :func:`kinematics` (module docstring; lengths as fractions of L).

    window : half-width h of the local cubic fits' tricube kernel (0.1: 20 mm of a 200 mm
        arm). Larger: less noise, more blur (on a circle of curvature κ, a bias of about
        −0.05 (hκ)² in κ).
    degree : degree of the local polynomials (3, 4 or 5; torsion needs ≥ 3).
    end_trim : curvature and torsion are NaN within ``end_trim · h`` of the base and the tip.
    torsion_min_turning : radians; torsion is NaN where ``κ · h`` is below this.
    bend_window : half-width h_b of the local quadratic fits whose tangents place the bend.
    bend_zone : half-width Z of the zone holding the curvature's rise, in h_b.
    bend_min_part : arc (in h_b) each curvature level needs beside the zone; a bend nearer an
        end is NaN (``bend_at_end``).
    bend_min_turning : radians; a bend needs ``(κ_d − κ_p) · L`` at least this.
    bend_min_ratio : a bend needs ``κ_d ≥ bend_min_ratio · κ_p``.

    The bend defaults were chosen on synthetic reaches (movement seeds 1–4, 0–0.5 mm noise per
    coordinate; the tests use seed 0) and on the tracked demo: a narrower ``bend_window``
    reaches bends nearer the ends, but misplaced them by up to ~10 % of L on tracked
    backbones, whose distal curl the reconstruction's smoothing blurs.
    """

    window: float = 0.1
    degree: int = eqx.field(default=3, static=True)
    end_trim: float = 0.5
    torsion_min_turning: float = 0.05
    bend_window: float = 0.2
    bend_zone: float = 0.5
    bend_min_part: float = 0.5
    bend_min_turning: float = 0.5
    bend_min_ratio: float = 2.0

    def __check_init__(self):
        for name in ("window", "bend_window", "bend_zone"):
            if not 0.0 < float(getattr(self, name)) <= 1.0:
                raise InputError(
                    f"KinematicsParams.{name} must be in (0, 1]; got {getattr(self, name)}."
                )
        if not (is_int(self.degree) and 3 <= self.degree <= 5):
            raise InputError(f"KinematicsParams.degree must be 3, 4 or 5; got {self.degree!r}.")
        for name in (
            "end_trim",
            "torsion_min_turning",
            "bend_min_part",
            "bend_min_turning",
            "bend_min_ratio",
        ):
            if not 0.0 <= float(getattr(self, name)) < math.inf:
                raise InputError(
                    f"KinematicsParams.{name} must be finite and ≥ 0; got {getattr(self, name)}."
                )


class CurveFit(eqx.Module):
    """Local polynomial fits along backbones (leading axes: frames).

    s : (..., N) mm, arc length of the smoothed curve from the first valid point (the base);
    length : (...) mm; position : (..., N, 3) smoothed points; d1, d2, d3 : (..., N, 3)
    first to third derivatives in arc length (d1 ≈ unit tangent); valid : (..., N).
    Everything is NaN where ``valid`` is False.
    """

    s: Float[Array, "*batch N"]
    length: Float[Array, "*batch"]
    position: Float[Array, "*batch N 3"]
    d1: Float[Array, "*batch N 3"]
    d2: Float[Array, "*batch N 3"]
    d3: Float[Array, "*batch N 3"]
    valid: Bool[Array, "*batch N"]


class Kinematics(eqx.Module):
    """Kinematics of T backbones of N points (module docstring for the definitions).

    s : (T, N) mm, arc length from the base (smoothed curve); length : (T,) mm (elongation);
    position : (T, N, 3) mm, smoothed points; curvature, torsion : (T, N) 1/mm;
    bend_s : (T,) mm, the bend point's arc length; bend_point : (T, 3) mm, its position;
    bend_speed : (T,) mm/s, d bend_s / dt; tip_speed : (T,) mm/s; valid : (T, N) the points
    with a curvature; flags : (T,) bits of :data:`FLAGS`. NaN wherever a value is undefined.
    """

    s: Float[Array, "T N"]
    length: Float[Array, " T"]
    position: Float[Array, "T N 3"]
    curvature: Float[Array, "T N"]
    torsion: Float[Array, "T N"]
    bend_s: Float[Array, " T"]
    bend_point: Float[Array, "T 3"]
    bend_speed: Float[Array, " T"]
    tip_speed: Float[Array, " T"]
    valid: Bool[Array, "T N"]
    flags: Int[Array, " T"]


# --- helpers -------------------------------------------------------------------------------


def _check_points(points, valid):
    points = jnp.asarray(points)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise InputError(f"`points` must have shape (..., N, 3); got {points.shape}.")
    if points.shape[-2] < 2:
        raise InputError(f"`points` needs at least 2 points per curve; got {points.shape[-2]}.")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(float)
    ok = jnp.all(jnp.isfinite(points), axis=-1)
    if valid is not None:
        valid = jnp.asarray(valid)
        if valid.shape != points.shape[:-1]:
            raise InputError(
                f"`valid` must have shape {points.shape[:-1]} (points' leading axes); got "
                f"{valid.shape}."
            )
        ok = ok & valid.astype(bool)
    return points, ok


def _check_time(time):
    """``time`` (T,) finite and strictly increasing (unless traced: its values are unknown)."""
    if not is_concrete(time):
        return
    t = np.asarray(time)
    if not np.all(np.isfinite(t)):
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InputError(
            f"`time` must be finite (s); got time[{k}] = {t[k]}. Mark a failed frame with NaN "
            "points (or `valid`), not with its time."
        )
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        k = int(back[0])
        raise InputError(
            f"`time` must be strictly increasing (s); got time[{k}] = {t[k]} and "
            f"time[{k + 1}] = {t[k + 1]} (in {t.dtype}). Sort the frames by time and drop "
            "repeated ones."
        )


def _batched(fn, *arrays, lead):
    """Apply a one-curve ``fn`` over the ``lead`` leading axes of ``arrays`` (vmap)."""
    shape = arrays[0].shape[:lead]
    flat = [a.reshape((-1,) + a.shape[lead:]) for a in arrays]
    out = jax.vmap(fn)(*flat)
    return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), out)


def _bit(cond, name):
    # int32 on both sides: XLA (jax 0.10) crashes compiling `|` of a weak int64 with int32.
    return jnp.where(cond, jnp.int32(FLAGS[name]), jnp.int32(0))


def _safe_norm(x, axis=-1):
    n2 = jnp.sum(x * x, axis=axis)
    return jnp.where(n2 > _TINY, jnp.sqrt(jnp.where(n2 > _TINY, n2, 1.0)), 0.0)


def _filled_arc(points, ok):
    """Cumulative chord length (N,) of a curve's valid points from the first one, invalid
    points standing in for the last valid point before them (gaps bridged by a chord)."""
    i = jnp.arange(points.shape[0])
    first = jnp.argmax(ok)
    last = lax.cummax(jnp.where(ok, i, -1))
    filled = points[jnp.where(last >= 0, last, first)]
    seg = jnp.sqrt(jnp.sum(jnp.diff(filled, axis=0) ** 2, axis=-1) + 1e-24)
    s = jnp.concatenate([jnp.zeros((1,), points.dtype), jnp.cumsum(seg)])
    s = s - s[first]
    length = jnp.max(jnp.where(ok, s, 0.0))
    return s, length


def _local_fit(points, ok, p, h, degree):
    """Weighted local polynomial fits of ``points`` (N, 3) in the parameter ``p`` (N,) with
    tricube weights of half-width ``h``, evaluated at every p_i. Returns the derivatives
    (degree + 1, N, 3) (0th … degree-th, in p), the slope (N, 3) of local *quadratics* with
    the same weights (a third of a cubic's slope noise), and whether each fit was well posed
    (N,)."""
    u = (p[None, :] - p[:, None]) / h  # (eval i, data j)
    a = jnp.minimum(jnp.abs(u), 1.0)
    w = (1.0 - a**3) ** 3 * ok[None, :].astype(points.dtype)
    X = jnp.stack([u**k for k in range(degree + 1)], axis=-1)  # (N, N, degree + 1)
    A = jnp.einsum("ij,ijk,ijl->ikl", w, X, X)
    B = jnp.einsum("ij,ijk,jc->ikc", w, X, points)
    well = jnp.sum(w > 0, axis=1) >= degree + 2
    A = jnp.where(well[:, None, None], A, jnp.eye(degree + 1, dtype=points.dtype)[None])
    # Scaled to a unit diagonal: the one-sided fits at the ends are less well conditioned.
    d = jnp.sqrt(jnp.diagonal(A, axis1=1, axis2=2))  # (N, degree + 1), > 0 where well posed
    A, B = A / (d[:, :, None] * d[:, None, :]), B / d[:, :, None]
    C = jnp.linalg.solve(A, B) / d[:, :, None]  # (N, degree + 1, 3): Taylor coefficients
    scale = jnp.stack([math.factorial(k) / h**k for k in range(degree + 1)])
    slope = jnp.linalg.solve(A[:, :3, :3], B[:, :3])[:, 1] / (d[:, 1, None] * h)
    return jnp.moveaxis(C, 1, 0) * scale[:, None, None], slope, well


def _half_width(factor, length, n_ok, degree):
    """A fit's kernel half-width: ``factor · length``, but at least ``degree + 2`` point
    spacings (a one-sided fit at an end needs that many points; short curves of few points)."""
    return jnp.maximum(factor * length, (degree + 2) * length / jnp.maximum(n_ok - 1, 1))


def _fit_one(points, ok, window, degree, bend_window):
    """One curve's :class:`CurveFit` and the bend window's tangents (N, 3)."""
    zeroed = jnp.where(ok[:, None], points, 0.0)
    n_ok = jnp.sum(ok)
    # valid points that differ from the valid point before them: a failed frame written as
    # zeros (all points at one place) has one, and no curve
    i = jnp.arange(points.shape[0])
    filled = zeroed[jnp.maximum(lax.cummax(jnp.where(ok, i, -1)), 0)]
    n_distinct = jnp.sum(ok[1:] & jnp.any(jnp.diff(filled, axis=0) != 0, axis=-1)) + 1

    # Pass 1 in the raw chord length, pass 2 in the arc length of pass 1's smooth curve, pass
    # 3 the same with the bend window (one scan: the fit is compiled once).
    def step(p, factor_update):
        factor, update = factor_update
        length = jnp.max(jnp.where(ok, p, 0.0))
        h = jnp.where(length > 0, _half_width(factor, length, n_ok, degree), 1.0)
        derivs, slope, well = _local_fit(zeroed, ok, p, h, degree)
        p_new = _filled_arc(jnp.where(ok[:, None], derivs[0], 0.0), ok)[0]
        return jnp.where(update, p_new, p), (derivs, slope, well)

    factors = jnp.stack([jnp.asarray(window), jnp.asarray(window), jnp.asarray(bend_window)])
    p0 = _filled_arc(zeroed, ok)[0]
    _, (derivs, slope, well) = lax.scan(
        step, p0, (factors.astype(points.dtype), jnp.array([True, False, False]))
    )
    derivs, slope, well = derivs[1], slope[2], well[1]
    good = ok & well & (n_ok >= degree + 2) & (n_distinct >= degree + 2)
    s, length = _filled_arc(jnp.where(good[:, None], derivs[0], 0.0), good)
    nan = jnp.asarray(jnp.nan, points.dtype)
    derivs = jnp.where(good[None, :, None], derivs, nan)
    fit = CurveFit(
        s=jnp.where(good, s, nan),
        length=jnp.where(jnp.any(good), length, nan),
        position=derivs[0],
        d1=derivs[1],
        d2=derivs[2],
        d3=derivs[3],
        valid=good,
    )
    return fit, jnp.where(good[:, None], slope, nan)


def _fits(points, ok, params):
    """(CurveFit, bend-window tangents (..., N, 3)) of checked points (..., N, 3)."""
    return _batched(
        lambda p, o: _fit_one(p, o, params.window, params.degree, params.bend_window),
        points,
        ok,
        lead=points.ndim - 2,
    )


def _frenet(d1, d2, d3, h, min_turning):
    """κ and τ (N,) from derivatives (N, 3) in any parameter; τ NaN where κ·h < min_turning."""
    c = jnp.cross(d1, d2)
    c2 = jnp.sum(c * c, axis=-1)
    speed = _safe_norm(d1)
    safe_speed = jnp.where(speed > 0, speed, 1.0)
    kappa = jnp.where(speed > 0, _safe_norm(c) / safe_speed**3, jnp.nan)
    curved = (kappa * h >= min_turning) & (c2 > _TINY)
    tau = jnp.where(curved, jnp.sum(c * d3, axis=-1) / jnp.where(curved, c2, 1.0), jnp.nan)
    return kappa, tau


def _shape(fit, params):
    """κ, τ (..., N) of a :class:`CurveFit`, NaN near the ends, and where κ is given."""
    n_ok = jnp.sum(fit.valid, axis=-1, keepdims=True)
    h = _half_width(params.window, fit.length[..., None], n_ok, params.degree)
    kappa, tau = _frenet(fit.d1, fit.d2, fit.d3, h, params.torsion_min_turning)
    trim = params.end_trim * h
    inner = fit.valid & (fit.s >= trim) & (fit.s <= fit.length[..., None] - trim)
    return jnp.where(inner, kappa, jnp.nan), jnp.where(inner, tau, jnp.nan), inner


def _interp(x, xp, fp):
    """Linear interpolation at x (scalar) of fp (N, ...) given at nondecreasing xp (N,)."""
    j = jnp.clip(jnp.searchsorted(xp, x) - 1, 0, xp.shape[0] - 2)
    frac = jnp.clip((x - xp[j]) / jnp.maximum(xp[j + 1] - xp[j], 1e-12), 0.0, 1.0)
    return fp[j] + frac * (fp[j + 1] - fp[j])


def _bend_one(s, kappa, tangent, position, ok, ok_k, length, h_b, params):
    """The bend point of one curve (module docstring): (bend_s, point (3,), flags).

    s (N,), tangent (N, 3) (the bend window's), position (N, 3): valid where ``ok``;
    kappa (N,): valid where ``ok_k`` (the ends trimmed)."""
    nan = jnp.asarray(jnp.nan, kappa.dtype)
    i = jnp.arange(s.shape[0])
    last = lax.cummax(jnp.where(ok, i, -1))
    fill = jnp.where(last >= 0, last, jnp.argmax(ok))  # invalid points: the last valid one
    sf = lax.cummax(jnp.where(ok, s, 0.0))  # nondecreasing, flat over gaps
    t = jnp.where(ok[:, None], tangent, 1.0)[fill]
    s_lo = sf[jnp.argmax(ok_k)]
    s_hi = jnp.max(jnp.where(ok_k, sf, -jnp.inf))

    def turning(x0, x1, pieces):
        # ∫ κ ds over [x0, x1] as angles between tangents ~h_b/2 apart, longer than their
        # noise's correlation (summing the angle of every sample step would add up noise).
        x = x0 + (x1 - x0) * jnp.linspace(0.0, 1.0, pieces + 1)
        tx = jax.vmap(lambda xi: _interp(xi, sf, t))(x)
        cos = jnp.sum(tx[:-1] * tx[1:], axis=-1)
        return jnp.sum(jnp.arctan2(_safe_norm(jnp.cross(tx[:-1], tx[1:])), cos))

    # 1. First guess: the best two-level step of the curvature profile (least squares, each
    # point weighted by the arc it stands for), split between points k and k + 1.
    k = jnp.where(ok_k, kappa, 0.0)
    ext = jnp.concatenate([sf[:1], sf, sf[-1:]])
    w = jnp.where(ok_k, 0.5 * (ext[2:] - ext[:-2]), 0.0)
    W, S = jnp.cumsum(w), jnp.cumsum(w * k)
    Wl, Sl = W[:-1], S[:-1]
    Wr, Sr = W[-1] - Wl, S[-1] - Sl
    split = (Wl > 0) & (Wr > 0)
    Wl_, Wr_ = jnp.where(split, Wl, 1.0), jnp.where(split, Wr, 1.0)
    best = jnp.argmax(jnp.where(split, Sl**2 / Wl_ + Sr**2 / Wr_, -jnp.inf))
    c = 0.5 * (sf[best] + sf[best + 1])
    # the whole arm must show a rise too: a curve bent evenly (a circle) has none, wherever
    # rounding puts its best split (near an end, the local levels below can look distinct)
    k_lo, k_hi = Sl[best] / Wl_[best], Sr[best] / Wr_[best]
    rises = ((k_hi - k_lo) * length >= params.bend_min_turning) & (
        k_hi >= params.bend_min_ratio * k_lo
    )

    # 2. The centre of the rise, by turning angles (module docstring).
    zone, need = params.bend_zone * h_b, params.bend_min_part * h_b

    def refine(c):
        a, b = c - zone, c + zone
        a0, b1 = jnp.maximum(a - h_b, s_lo), jnp.minimum(b + h_b, s_hi)
        enough = (a - a0 >= need) & (b1 - b >= need)
        lo = turning(a0, a, 1) / jnp.maximum(a - a0, 1e-12)
        hi = turning(b, b1, 1) / jnp.maximum(b1 - b, 1e-12)
        distinct = ((hi - lo) * length >= params.bend_min_turning) & (
            hi >= params.bend_min_ratio * lo
        )
        rise = jnp.where(distinct, hi - lo, 1.0)
        c_new = b - (turning(a, b, 4) - lo * (b - a)) / rise
        c_new = jnp.where(distinct, jnp.clip(c_new, s_lo, s_hi), c)  # no rise: stay
        return c_new.astype(c.dtype), enough, distinct

    c = lax.fori_loop(0, 3, lambda _, c: refine(c)[0], c)
    c_new, enough, distinct = refine(c)
    # A fixed point: the zone is centred on the bend it measures (near an end it is not).
    enough = enough & (jnp.abs(c_new - c) <= 0.1 * zone)
    c = c_new
    distinct = distinct & rises
    keep = distinct & enough
    point = _interp(c, sf, jnp.where(ok[:, None], position, 0.0)[fill])
    flags = _bit(~distinct, "no_bend") | _bit(distinct & ~enough, "bend_at_end")
    return jnp.where(keep, c, nan), jnp.where(keep, point, nan), flags


def _bend(fit, tangent, kappa, ok_k, params):
    return _batched(
        lambda *a: _bend_one(*a, params=params),
        fit.s,
        kappa,
        tangent,
        fit.position,
        fit.valid,
        ok_k,
        fit.length,
        _half_width(params.bend_window, fit.length, jnp.sum(fit.valid, axis=-1), 2),
        lead=fit.s.ndim - 1,
    )


@jax.jit
def _polyline_arc(points, ok):
    def one(p, o):
        s, length = _filled_arc(jnp.where(o[:, None], p, 0.0), o)
        return jnp.where(o, s, jnp.nan), jnp.where(jnp.any(o), length, jnp.nan)

    return _batched(one, points, ok, lead=points.ndim - 2)


@jax.jit
def _analyse(points, ok, params):
    """Everything per curve, compiled once per shape (the public functions share it)."""
    fit, tangent = _fits(points, ok, params)
    kappa, tau, inner = _shape(fit, params)
    return fit, kappa, tau, inner, _bend(fit, tangent, kappa, inner, params)


@jax.jit
def _over_time(fit, bend_s, bend_flags, time):
    # the tip is the last point, and s starts at the first: where either is invalid, another
    # point of the arm stands in for it, and the speeds there would compare different points
    tip = jnp.where(fit.valid[:, -1:], fit.position[:, -1], jnp.nan)
    tip_velocity = time_derivative(tip, time)
    moving = jnp.all(jnp.isfinite(tip_velocity), -1)
    tip_speed = jnp.where(
        moving, _safe_norm(jnp.where(moving[:, None], tip_velocity, 0.0)), jnp.nan
    )
    no_curve = ~jnp.any(fit.valid, axis=1)
    gaps = jnp.any(~fit.valid, axis=1) & ~no_curve
    flags = (
        _bit(no_curve, "no_curve")
        | _bit(gaps, "gaps")
        | jnp.where(no_curve, jnp.int32(0), bend_flags)
    )
    return time_derivative(jnp.where(fit.valid[:, 0], bend_s, jnp.nan), time), tip_speed, flags


# --- public kernels ------------------------------------------------------------------------


def arc_length(points, valid=None) -> tuple[Array, Array]:
    """Polyline arc length of backbones, from the first valid point (the base).

    points : (..., N, 3) mm, base → tip (NaN: missing); valid : (..., N) bool, optional.
    Returns ``s`` (..., N) mm (NaN at invalid points; gaps bridged by a chord) and the length
    (...) mm (NaN without valid points). Exact for smooth, densely sampled curves (such as the
    pipeline's); noise inflates it (white noise σ per coordinate at spacing δ: by ~σ²/δ per
    segment) — :func:`fit_curve`'s ``s`` is the arc length of the smoothed curve.
    """
    return _polyline_arc(*_check_points(points, valid))


def fit_curve(points, valid=None, params: KinematicsParams | None = None) -> CurveFit:
    """Local polynomial fits along backbones (module docstring, *Smoothing*).

    points : (..., N, 3) mm, base → tip (NaN: missing); valid : (..., N) bool, optional.
    Returns a :class:`CurveFit` (positions, arc length and derivatives in arc length).
    """
    params = KinematicsParams() if params is None else params
    return _analyse(*_check_points(points, valid), params)[0]


def curvature_torsion(
    points, valid=None, params: KinematicsParams | None = None
) -> tuple[Array, Array]:
    """Curvature κ and torsion τ (..., N) in 1/mm along backbones (..., N, 3) mm.

    Frenet–Serret formulas on the local cubic fits (module docstring); NaN at invalid points
    and within ``end_trim · h`` of the ends; τ also NaN where the curve is nearly straight
    (``κ · h < torsion_min_turning``).
    """
    params = KinematicsParams() if params is None else params
    _, kappa, tau, _, _ = _analyse(*_check_points(points, valid), params)
    return kappa, tau


def bend_point(
    points, valid=None, params: KinematicsParams | None = None
) -> tuple[Array, Array, Array]:
    """The bend point of reaching backbones (module docstring, *Bend point*).

    points : (..., N, 3) mm, base → tip (NaN: missing); valid : (..., N) bool, optional.
    Returns ``bend_s`` (...) mm (arc length from the base), the bend's position (..., 3) mm
    and flags (...) (bits ``no_bend``, ``bend_at_end`` of :data:`FLAGS`); NaN without a bend.
    """
    params = KinematicsParams() if params is None else params
    return _analyse(*_check_points(points, valid), params)[4]


def time_derivative(x, time) -> Array:
    """d x / dt along the first axis: x (T, ...) and time (T,) s.

    Central differences ``(x[t+1] − x[t−1]) / (time[t+1] − time[t−1])``, one-sided at the
    first and last frame; NaN where x[t] or a value the difference uses is NaN (and for T = 1).
    ``time`` must be finite and strictly increasing (checked unless traced).
    """
    x, time = jnp.asarray(x), jnp.asarray(time)
    if time.ndim != 1 or x.ndim < 1 or x.shape[0] != time.shape[0]:
        raise InputError(
            f"`time` must have shape (T,) matching x's first axis; got {time.shape} and {x.shape}."
        )
    _check_time(time)
    nxt = jnp.concatenate([x[1:], x[-1:]])
    prv = jnp.concatenate([x[:1], x[:-1]])
    tn = jnp.concatenate([time[1:], time[-1:]])
    tp = jnp.concatenate([time[:1], time[:-1]])
    dt = (tn - tp).reshape((-1,) + (1,) * (x.ndim - 1))
    # a safe divisor (T = 1: dt = 0): a NaN one would make the gradients NaN too
    dx = (nxt - prv) / jnp.where(dt != 0, dt, 1.0)
    return jnp.where(jnp.isnan(x) | (dt == 0), jnp.nan, dx)


def kinematics(points, time, valid=None, params: KinematicsParams | None = None) -> Kinematics:
    """Kinematics of backbones over time (module docstring for every definition).

    points : (T, N, 3) mm, base → tip, NaN where a frame or point failed; time : (T,) s,
    increasing; valid : (T, N) bool, optional. Returns :class:`Kinematics`.
    """
    params = KinematicsParams() if params is None else params
    points, ok = _check_points(points, valid)
    if points.ndim != 3:
        raise InputError(f"`points` must have shape (T, N, 3); got {points.shape}.")
    time = jnp.asarray(time)
    if time.shape != points.shape[:1]:
        raise InputError(f"`time` must have shape ({points.shape[0]},); got {time.shape}.")
    time = time.astype(points.dtype)
    _check_time(time)  # as cast: float32 can merge time stamps (seconds since 1970 do)
    fit, kappa, tau, inner, (bend_s, bend_xyz, bend_flags) = _analyse(points, ok, params)
    bend_speed, tip_speed, flags = _over_time(fit, bend_s, bend_flags, time)
    return Kinematics(
        s=fit.s,
        length=fit.length,
        position=fit.position,
        curvature=kappa,
        torsion=tau,
        bend_s=bend_s,
        bend_point=bend_xyz,
        bend_speed=bend_speed,
        tip_speed=tip_speed,
        valid=inner,
        flags=flags,
    )
