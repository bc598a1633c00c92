"""Smooth curves through ordered points, and resampling by arc length (paper §3.2.2, *ours*).

The paper fits a smoothing curve to the ordered skeletal points and resamples it; we use a
penalised cubic B-spline (a P-spline: Eilers & Marx 1996, doi:10.1214/ss/1038425655) over
the points' normalised arc length, which is one small linear solve, jit- and vmap-friendly.
Both functions work for curves in any dimension D (2D backbones here, 3D later).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float


def arc_length(curve: Float[Array, "n D"], valid: Bool[Array, " n"] | None = None):
    """Cumulative arc length (n,) along a polyline (n, D); invalid points add no length.
    A repeated point (a zero-length step) has gradient 0, not NaN (double ``where``)."""
    d2 = jnp.sum(jnp.diff(curve, axis=0) ** 2, axis=-1)
    zero = d2 == 0
    seg = jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, d2)))
    if valid is not None:
        seg = jnp.where(valid[1:] & valid[:-1], seg, 0.0)
    return jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])


def _cubic_bspline_basis(u, n_basis: int):
    """Uniform cubic B-spline basis on [0, 1], ``n_basis`` functions, at u (m,) → (m, n_basis)."""
    spans = n_basis - 3
    x = jnp.clip(u, 0.0, 1.0) * spans
    i = jnp.clip(jnp.floor(x), 0, spans - 1).astype(jnp.int32)
    t = x - i
    w = jnp.stack(
        [
            (1 - t) ** 3 / 6,
            (3 * t**3 - 6 * t**2 + 4) / 6,
            (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6,
            t**3 / 6,
        ],
        axis=-1,
    )  # (m, 4): functions i .. i+3
    cols = i[:, None] + jnp.arange(4)[None, :]
    return jnp.sum(w[..., None] * (cols[..., None] == jnp.arange(n_basis)[None, None, :]), axis=1)


def fit_smoothing_spline(
    points: Float[Array, "n D"],
    weights: Float[Array, " n"],
    u: Float[Array, " n"],
    n_basis: int = 48,
    smoothing: float = 1.0,
) -> Float[Array, "n_basis D"]:
    """Coefficients (n_basis, D) of the P-spline c minimising
    ``Σ_j weights_j |B(u_j) c − points_j|² + smoothing · Σ_k |Δ² c_k|²`` for parameters
    u (n,) in [0, 1]. Points with weight 0 are ignored; the penalty keeps the system regular.
    """
    B = _cubic_bspline_basis(u, n_basis)
    D2 = jnp.diff(jnp.eye(n_basis, dtype=B.dtype), n=2, axis=0)
    A = (B * weights[:, None]).T @ B + smoothing * (D2.T @ D2)
    A = A + 1e-9 * jnp.trace(A) / n_basis * jnp.eye(n_basis, dtype=B.dtype)
    return jnp.linalg.solve(A, (B * weights[:, None]).T @ points)


def evaluate_spline(coefficients: Float[Array, "n_basis D"], u: Float[Array, " m"]):
    """The P-spline at parameters u (m,) → (m, D)."""
    return _cubic_bspline_basis(u, coefficients.shape[0]) @ coefficients


def resample_by_arc_length(
    curve: Float[Array, "n D"],
    n_points: int,
    start: Float[Array, ""] | float = 0.0,
    stop: Float[Array, ""] | float | None = None,
) -> Float[Array, "n_points D"]:
    """``n_points`` points equally spaced in arc length along a dense polyline (n, D), from arc
    length ``start`` to ``stop`` (default: the whole curve), by linear interpolation."""
    s = arc_length(curve)
    stop = s[-1] if stop is None else stop
    targets = jnp.linspace(0.0, 1.0, n_points, dtype=curve.dtype) * (stop - start) + start
    # Linear interpolation of all D coordinates with one search (as jnp.interp, per point).
    n = s.shape[0]
    i = jnp.clip(jnp.searchsorted(s, targets, side="right"), 1, n - 1)
    ds = s[i] - s[i - 1]
    flat = ds <= np.spacing(np.finfo(s.dtype).eps)  # a zero-length step: no NaN gradient
    t = jnp.where(flat, 0.0, (targets - s[i - 1]) / jnp.where(flat, 1.0, ds))[:, None]
    out = curve[i - 1] + t * (curve[i] - curve[i - 1])
    out = jnp.where((targets < s[0])[:, None], curve[:1], out)
    return jnp.where((targets > s[-1])[:, None], curve[-1:], out)
