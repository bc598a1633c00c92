"""N-view linear (DLT) triangulation (paper §3.3; Hartley & Zisserman 2004, §12.2).

Each valid view contributes two rows ``x p3ᵀ − p1ᵀ`` and ``y p3ᵀ − p2ᵀ`` to A; the point is
the unit vector minimising ``|A X|``, i.e. the eigenvector of the 4×4 matrix ``AᵀA`` with the
smallest eigenvalue. We get it without an eigensolver: the adjugate ``adj(AᵀA)`` is dominated
by that eigenvector (its other terms are smaller by λ_min/λ_2), and two further multiplications
by the adjugate — inverse iteration without a division — converge it to working precision.
Everything is a few dozen fused multiply-adds per point, so it vectorises over millions of
points and differentiates cleanly.

Conditioning *(ours)*: with ``normalize=True`` (default) the system is built in conditioned
coordinates — pixels shifted by each camera's principal point and scaled by the rig's mean focal
length, the world shifted to the cameras' centroid and scaled by their spread — as Hartley's
normalised DLT does. This keeps float32 accurate to ~1e-6 relative. With ``normalize=False``
the rows are built from the given P and pixels as they are, which is exactly the system
``cv2.triangulatePoints`` solves (use it in float64 only: unconditioned, float32 loses the point).
Both give the same point for noise-free data; with noise they differ slightly because the
algebraic error differs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float

from octojax.errors import InputError
from octojax.geometry._checks import check_trailing_shape
from octojax.geometry.camera import _dehomogenize, normalize_projection
from octojax.geometry.epipolar import camera_centre_homogeneous

_TINY = 1e-30


def _adjugate_sym4(m):
    """Adjugate of symmetric 4×4 matrices given as nested lists of (...) arrays ``m[i][j]``.

    Uses 2×2 sub-determinants of the top and bottom row pairs (Laplace expansion).
    """
    s0 = m[0][0] * m[1][1] - m[1][0] * m[0][1]
    s1 = m[0][0] * m[1][2] - m[1][0] * m[0][2]
    s2 = m[0][0] * m[1][3] - m[1][0] * m[0][3]
    s3 = m[0][1] * m[1][2] - m[1][1] * m[0][2]
    s4 = m[0][1] * m[1][3] - m[1][1] * m[0][3]
    s5 = m[0][2] * m[1][3] - m[1][2] * m[0][3]
    c5 = m[2][2] * m[3][3] - m[3][2] * m[2][3]
    c4 = m[2][1] * m[3][3] - m[3][1] * m[2][3]
    c3 = m[2][1] * m[3][2] - m[3][1] * m[2][2]
    c2 = m[2][0] * m[3][3] - m[3][0] * m[2][3]
    c1 = m[2][0] * m[3][2] - m[3][0] * m[2][2]
    c0 = m[2][0] * m[3][1] - m[3][0] * m[2][1]
    return [
        [m[1][1] * c5 - m[1][2] * c4 + m[1][3] * c3,
         -m[0][1] * c5 + m[0][2] * c4 - m[0][3] * c3,
         m[3][1] * s5 - m[3][2] * s4 + m[3][3] * s3,
         -m[2][1] * s5 + m[2][2] * s4 - m[2][3] * s3],
        [-m[1][0] * c5 + m[1][2] * c2 - m[1][3] * c1,
         m[0][0] * c5 - m[0][2] * c2 + m[0][3] * c1,
         -m[3][0] * s5 + m[3][2] * s2 - m[3][3] * s1,
         m[2][0] * s5 - m[2][2] * s2 + m[2][3] * s1],
        [m[1][0] * c4 - m[1][1] * c2 + m[1][3] * c0,
         -m[0][0] * c4 + m[0][1] * c2 - m[0][3] * c0,
         m[3][0] * s4 - m[3][1] * s2 + m[3][3] * s0,
         -m[2][0] * s4 + m[2][1] * s2 - m[2][3] * s0],
        [-m[1][0] * c3 + m[1][1] * c1 - m[1][2] * c0,
         m[0][0] * c3 - m[0][1] * c1 + m[0][2] * c0,
         -m[3][0] * s3 + m[3][1] * s1 - m[3][2] * s0,
         m[2][0] * s3 - m[2][1] * s1 + m[2][2] * s0],
    ]


def _smallest_eigenvector_psd4(m, num_iter: int = 2):
    """Unit eigenvector (..., 4) of the smallest eigenvalue of symmetric PSD matrices (..., 4, 4).

    The adjugate's column with the largest diagonal entry starts ``num_iter`` multiplications
    by the adjugate. The optimisation barriers keep XLA from fusing the adjugate into one
    elementwise expression with what builds ``m``: fused, every shared term is recomputed
    per use, and a jvp through triangulation ran ~800× slower than the values (0.27 s for
    60 points; the calibration refinement differentiates through it).
    """
    m = lax.optimization_barrier(m)
    adj = _adjugate_sym4([[m[..., i, j] for j in range(4)] for i in range(4)])
    adj = lax.optimization_barrier(jnp.stack([jnp.stack(row, -1) for row in adj], -2))
    best = jnp.argmax(jnp.diagonal(adj, axis1=-2, axis2=-1), axis=-1)
    v = _unit(jnp.take_along_axis(adj, best[..., None, None], axis=-1)[..., 0])
    for _ in range(num_iter):
        v = _unit(jnp.einsum("...ij,...j->...i", adj, lax.optimization_barrier(v)))
    return v


def _unit(v):
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    return v * lax.rsqrt(jnp.where(n2 < _TINY, 1.0, n2))


def _conditioners(P):
    """Image transforms T (V, 3, 3) and one world transform S (4, 4) that condition the system.

    T maps pixels to (x − cx, y − cy) / f̄ with each camera's principal point and the rig's mean
    focal length f̄: a shift and a scale shared by all views leave the minimiser unchanged and
    only tame the numbers. S maps conditioned world coordinates (centred on the cameras, in
    units of their spread) to world ones; it is the part that keeps float32 accurate.
    """
    P = normalize_projection(P)
    M = P[..., :3]
    r3 = M[..., 2, :]
    cx = jnp.sum(M[..., 0, :] * r3, axis=-1)
    cy = jnp.sum(M[..., 1, :] * r3, axis=-1)
    fy2 = jnp.sum(M[..., 1, :] ** 2, axis=-1) - cy * cy
    f = jnp.sqrt(jnp.mean(jnp.where(fy2 > _TINY, fy2, 1.0)))
    zero, one = jnp.zeros_like(cx), jnp.ones_like(cx)
    T = jnp.stack(
        [jnp.stack([one / f, zero, -cx / f], -1),
         jnp.stack([zero, one / f, -cy / f], -1),
         jnp.stack([zero, zero, one], -1)], -2)
    C = camera_centre_homogeneous(P)
    C = C[..., :3] / jnp.where(jnp.abs(C[..., 3:]) < _TINY, _TINY, C[..., 3:])
    centroid = jnp.mean(C, axis=0)
    spread = jnp.mean(jnp.linalg.norm(C - centroid[None, :], axis=-1))
    spread = jnp.where(spread > _TINY, spread, 1.0)
    S = jnp.eye(4, dtype=P.dtype) * spread
    S = S.at[:3, 3].set(centroid).at[3, 3].set(1.0)
    return P, T, S


def _check_triangulation_inputs(P, points_image, valid):
    check_trailing_shape("P", P, (3, 4), min_ndim=3)
    if np.ndim(P) != 3:
        raise InputError(f"`P` must have shape (V, 3, 4); got {np.shape(P)}.")
    V = np.shape(P)[0]
    check_trailing_shape("points_image", points_image, (V, 2))
    if valid is not None and tuple(np.shape(valid)) != tuple(np.shape(points_image)[:-1]):
        raise InputError(
            f"`valid` must have shape {tuple(np.shape(points_image)[:-1])} (points_image without"
            f" its last axis); got {tuple(np.shape(valid))}."
        )


def triangulate(
    P: Float[Array, "V 3 4"],
    points_image: Float[Array, "... V 2"],
    valid: Bool[Array, "... V"] | None = None,
    *,
    normalize: bool = True,
) -> Float[Array, "... 3"]:
    """Linear N-view triangulation of image points, batched over any leading axes.

    Parameters
    ----------
    P : (V, 3, 4) array
        Projection matrices of the V cameras.
    points_image : (..., V, 2) array
        Pixel coordinates of each point in each view (undistorted: see
        :meth:`Camera.undistort_points`).
    valid : (..., V) bool array, optional
        False marks a view where the point is missing; it contributes nothing (its
        coordinates may be NaN). Default: all views valid.
    normalize : bool
        Build the system in conditioned coordinates (default; see the module docstring).
        False: the plain algebraic DLT on the given P, as ``cv2.triangulatePoints``.

    Returns
    -------
    points_world : (..., 3) array
        NaN where fewer than two views are valid. Gradients with respect to P and the image
        points are finite everywhere (NaN-free where the result is finite).
    """
    _check_triangulation_inputs(P, points_image, valid)
    return _triangulate(jnp.asarray(P), jnp.asarray(points_image),
                        None if valid is None else jnp.asarray(valid), normalize)


@functools.partial(jax.jit, static_argnames="normalize")
def _triangulate(P, x, valid, normalize):
    if valid is None:
        valid = jnp.ones(x.shape[:-1], dtype=bool)
    x = jnp.where(valid[..., None], x, 0.0)
    if normalize:
        P, T, S = _conditioners(P)
        P = T @ P @ S
        P = P / jnp.sqrt(jnp.sum(P * P))  # a global scale: same minimiser, O(1) entries
    w = valid.astype(x.dtype)
    V = P.shape[0]
    # M = Σ_v w_v (a_v a_vᵀ + b_v b_vᵀ), a_v = x_v p3 − p1, b_v = y_v p3 − p2; one (...) array
    # per entry so that XLA fuses everything into one elementwise loop over the points.
    m = [[None] * 4 for _ in range(4)]
    for v in range(V):
        xv, yv, wv = x[..., v, 0], x[..., v, 1], w[..., v]
        if normalize:
            xv, yv = T[v, 0, 0] * xv + T[v, 0, 2], T[v, 1, 1] * yv + T[v, 1, 2]
        a = [xv * P[v, 2, k] - P[v, 0, k] for k in range(4)]
        b = [yv * P[v, 2, k] - P[v, 1, k] for k in range(4)]
        for i in range(4):
            for j in range(i, 4):
                term = wv * (a[i] * a[j] + b[i] * b[j])
                m[i][j] = term if m[i][j] is None else m[i][j] + term
    for i in range(4):
        for j in range(i):
            m[i][j] = m[j][i]
    Xh = _smallest_eigenvector_psd4(jnp.stack([jnp.stack(row, -1) for row in m], -2))
    if normalize:
        Xh = jnp.einsum("ij,...j->...i", S, Xh)
    h = Xh[..., 3:]
    X = Xh[..., :3] / jnp.where(jnp.abs(h) < _TINY, _TINY, h)
    enough = jnp.sum(valid, axis=-1) >= 2
    return jnp.where(enough[..., None], X, jnp.nan)


def reprojection_error(
    P: Float[Array, "V 3 4"],
    points_world: Float[Array, "... 3"],
    points_image: Float[Array, "... V 2"],
    valid: Bool[Array, "... V"] | None = None,
) -> Float[Array, "... V"]:
    """Pixel distance between each view's point and the projection of ``points_world``.

    NaN for views where ``valid`` is False or the 3D point is NaN.
    """
    _check_triangulation_inputs(P, points_image, valid)
    check_trailing_shape("points_world", points_world, (3,))
    P = jnp.asarray(P)
    X = jnp.asarray(points_world)
    X = jnp.concatenate([X, jnp.ones_like(X[..., :1])], axis=-1)
    h = jnp.einsum("vij,...j->...vi", P, X)
    d = _dehomogenize(h) - jnp.asarray(points_image)
    d2 = jnp.sum(d * d, axis=-1)
    err = jnp.sqrt(jnp.where(d2 > 0, d2, 1.0)) * (d2 > 0)
    if valid is not None:
        err = jnp.where(jnp.asarray(valid), err, jnp.nan)
    return err
