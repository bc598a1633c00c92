"""Two-view epipolar geometry (paper §3.3): F from two projections, epipolar lines, Sampson.

Convention throughout: ``x2ᵀ F x1 = 0`` for homogeneous pixel points x1 in view 1 and x2 in
view 2; the epipolar line of x1 in view 2 is ``l2 = F x1``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from octojax.geometry._checks import check_trailing_shape
from octojax.geometry.camera import homogeneous

_TINY = 1e-30


def _unit_frobenius(P):
    # guarded before the sqrt, so that P = 0 (e.g. F of identical cameras) has a finite gradient
    n2 = jnp.sum(P * P, axis=(-2, -1), keepdims=True)
    return P / jnp.sqrt(jnp.where(n2 < _TINY, 1.0, n2))


@jax.jit
def camera_centre_homogeneous(P: Float[Array, "... 3 4"]) -> Float[Array, "... 4"]:
    """The null vector C of P (``P C = 0``), by cofactors: the camera centre, homogeneous."""
    P = jnp.asarray(P)
    cols = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    minors = jnp.moveaxis(P[..., :, cols], -2, -3)  # (..., 4, 3, 3): one batched det
    det = jnp.linalg.det(minors)
    return jnp.array([1.0, -1.0, 1.0, -1.0], P.dtype).reshape((1,) * (det.ndim - 1) + (4,)) * det


def fundamental_from_projections(
    P1: Float[Array, "... 3 4"], P2: Float[Array, "... 3 4"]
) -> Float[Array, "... 3 3"]:
    """Fundamental matrix F with ``x2ᵀ F x1 = 0`` from two projection matrices.

    Computed as ``F[j, i] = (−1)^(i+j) det[P1 without row i; P2 without row j]``
    (Hartley & Zisserman 2004, eq. 17.3), which equals ``[e2]× P2 P1⁺`` up to scale without a
    pseudo-inverse. Scaled to unit Frobenius norm. Differentiable in both P.
    """
    check_trailing_shape("P1", P1, (3, 4))
    check_trailing_shape("P2", P2, (3, 4))
    P1, P2 = _unit_frobenius(jnp.asarray(P1)), _unit_frobenius(jnp.asarray(P2))
    keep = np.array([[1, 2], [0, 2], [0, 1]])
    # m[..., j, i] = [P1 without row i; P2 without row j] (4, 4): one batched det of nine
    lead = jnp.broadcast_shapes(P1.shape[:-2], P2.shape[:-2])
    a = jnp.broadcast_to(jnp.expand_dims(P1[..., keep, :], -4), (*lead, 3, 3, 2, 4))
    b = jnp.broadcast_to(jnp.expand_dims(P2[..., keep, :], -3), (*lead, 3, 3, 2, 4))
    sign = jnp.asarray((-1.0) ** np.add.outer(np.arange(3), np.arange(3)), P1.dtype)
    det = jnp.linalg.det(jnp.concatenate([a, b], axis=-2))
    F = sign.reshape((1,) * len(lead) + (3, 3)) * det
    return _unit_frobenius(F)


def epipolar_lines(F: Float[Array, "3 3"], points1: Float[Array, "... 2"]) -> Float[Array, "... 3"]:
    """Epipolar lines in view 2 of points in view 1: ``(a, b, c)`` with ``a² + b² = 1``.

    A point (x, y) of view 2 lies at signed distance ``a x + b y + c`` pixels from its line.
    """
    check_trailing_shape("F", F, (3, 3))
    check_trailing_shape("points1", points1, (2,))
    lines = homogeneous(points1) @ jnp.swapaxes(jnp.asarray(F), -1, -2)
    n2 = jnp.sum(lines[..., :2] ** 2, axis=-1, keepdims=True)
    return lines / jnp.sqrt(jnp.where(n2 < _TINY, 1.0, n2))


def sampson_distance(
    F: Float[Array, "3 3"], points1: Float[Array, "... 2"], points2: Float[Array, "... 2"]
) -> Float[Array, ...]:
    """First-order geometric distance (pixels) of correspondences to the epipolar constraint.

    The square root of the Sampson error ``(x2ᵀFx1)² / (|(Fx1)₁,₂|² + |(Fᵀx2)₁,₂|²)``.
    """
    check_trailing_shape("F", F, (3, 3))
    F = jnp.asarray(F)
    x1, x2 = homogeneous(points1), homogeneous(points2)
    Fx1 = x1 @ jnp.swapaxes(F, -1, -2)
    Ftx2 = x2 @ F
    num = jnp.sum(x2 * Fx1, axis=-1)
    den = jnp.sum(Fx1[..., :2] ** 2, axis=-1) + jnp.sum(Ftx2[..., :2] ** 2, axis=-1)
    den = jnp.where(den < _TINY, 1.0, den)
    sq = num * num / den
    return jnp.sqrt(jnp.where(sq > 0, sq, 1.0)) * (sq > 0)


@jax.jit
def optimal_two_view_correction(
    F: Float[Array, "3 3"], points1: Float[Array, "... 2"], points2: Float[Array, "... 2"]
):
    """Lindstrom's (2010) niter2: move a noisy correspondence onto ``x2ᵀ F x1 = 0``.

    Minimises (to within the method's near-optimality) the total squared image displacement;
    triangulating the corrected points makes the two rays intersect. Two closed-form steps, no
    loop, differentiable. Returns the corrected ``(points1, points2)``, each (..., 2).

    Lindstrom, P. (2010). Triangulation made easy. CVPR, doi:10.1109/CVPR.2010.5539785.
    """
    check_trailing_shape("F", F, (3, 3))
    F = jnp.asarray(F)
    x1, x2 = homogeneous(points1), homogeneous(points2)
    Ft = F[:2, :2]  # S F Sᵀ
    n2 = (x1 @ F.T)[..., :2]  # gradient of x2ᵀFx1 w.r.t. x2
    n1 = (x2 @ F)[..., :2]  # gradient w.r.t. x1
    c = jnp.sum(x2 * (x1 @ F.T), axis=-1)
    a = jnp.sum(n2 * (n1 @ Ft.T), axis=-1)
    b = 0.5 * (jnp.sum(n1 * n1, axis=-1) + jnp.sum(n2 * n2, axis=-1))
    disc = b * b - a * c
    d = jnp.sqrt(jnp.where(disc > 0, disc, 0.0))
    den = jnp.where(jnp.abs(b + d) < _TINY, 1.0, b + d)
    lam = c / den
    d1, d2 = lam[..., None] * n1, lam[..., None] * n2
    n2 = n2 - d1 @ Ft.T
    n1 = n1 - d2 @ Ft
    nn = jnp.sum(n1 * n1, axis=-1) + jnp.sum(n2 * n2, axis=-1)
    lam = lam * 2.0 * d / jnp.where(nn < _TINY, 1.0, nn)
    return (x1[..., :2] - lam[..., None] * n1, x2[..., :2] - lam[..., None] * n2)
