"""DLT camera calibration from a calibration object (paper §3.3; Abdel-Aziz & Karara 1971).

Marked image points of known 3D points give a 3×4 projection matrix by the Hartley-normalised
direct linear transform (Hartley & Zisserman 2004, alg. 7.1): both point sets are moved to
centroid 0 and scaled to mean distance √3 (world) and √2 (image), the homogeneous 2N×12 system
is solved by SVD, and the result is de-normalised. :func:`fit_camera` (in ``refine``) then
refines it by Levenberg–Marquardt on the reprojection error.

The 11 "DLT coefficients" L1…L11 used by DLTdv, easyWand and Argus are P scaled so that
``P[2, 3] = 1``: :func:`dlt_coefficients` and :func:`projection_from_dlt_coefficients`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from octojax.errors import InputError
from octojax.geometry._checks import check_finite, check_trailing_shape, is_concrete
from octojax.geometry.camera import normalize_projection


def similarity_normalization(points: Float[Array, "N D"]) -> Float[Array, "D+1 D+1"]:
    """Hartley's conditioning transform T: centroid → 0, mean distance → √D."""
    points = jnp.asarray(points)
    d = points.shape[-1]
    centroid = jnp.mean(points, axis=0)
    mean_dist = jnp.mean(jnp.linalg.norm(points - centroid[None, :], axis=-1))
    s = jnp.sqrt(float(d)) / jnp.where(mean_dist > 0, mean_dist, 1.0)
    T = jnp.eye(d + 1, dtype=points.dtype) * s
    T = T.at[:d, d].set(-s * centroid).at[d, d].set(1.0)
    return T


@jax.jit
def _dlt_kernel(points_world, points_image):
    T3 = similarity_normalization(points_world)
    T2 = similarity_normalization(points_image)
    ones = jnp.ones_like(points_world[:, :1])
    Xn = jnp.concatenate([points_world, ones], axis=1) @ T3.T  # (N, 4)
    xn = jnp.concatenate([points_image, ones], axis=1) @ T2.T  # (N, 3)
    zero = jnp.zeros_like(Xn)
    u, v = xn[:, :1], xn[:, 1:2]
    rows_u = jnp.concatenate([Xn, zero, -u * Xn], axis=1)
    rows_v = jnp.concatenate([zero, Xn, -v * Xn], axis=1)
    A = jnp.concatenate([rows_u, rows_v], axis=0)  # (2N, 12)
    _, s, vh = jnp.linalg.svd(A, full_matrices=False)
    Pn = vh[-1].reshape(3, 4)
    P = jnp.linalg.solve(T2, Pn) @ T3
    return normalize_projection(P), s


def calibrate_dlt(
    points_world: Float[Array, "N 3"], points_image: Float[Array, "N 2"]
) -> Float[Array, "3 4"]:
    """Projection matrix of one camera from N ≥ 6 non-coplanar 3D–2D correspondences.

    Parameters
    ----------
    points_world : (N, 3) array
        Known 3D points of the calibration object (world units, e.g. mm).
    points_image : (N, 2) array
        Their marked image points, pixels ``(x, y)``, origin top-left.

    Returns
    -------
    P : (3, 4) array
        Scaled so that ``det P[:, :3] > 0`` and ``|P[2, :3]| = 1`` (metric depth row).

    Raises
    ------
    InputError
        Wrong shapes, NaN/inf, fewer than 6 points, coplanar or collinear world points, or a
        configuration whose DLT system has no unique solution.
    """
    check_trailing_shape("points_world", points_world, (3,), min_ndim=2)
    check_trailing_shape("points_image", points_image, (2,), min_ndim=2)
    if np.ndim(points_world) != 2 or np.ndim(points_image) != 2:
        raise InputError("`points_world` (N, 3) and `points_image` (N, 2) must be 2-D arrays.")
    n = np.shape(points_world)[0]
    if np.shape(points_image)[0] != n:
        raise InputError(
            f"`points_world` has {n} points but `points_image` has {np.shape(points_image)[0]};"
            " they must correspond one to one."
        )
    if n < 6:
        raise InputError(f"`points_world`: the DLT needs at least 6 points; got {n}.")
    check_finite("points_world", points_world)
    check_finite("points_image", points_image)
    if is_concrete(points_world):
        X = np.asarray(points_world, dtype=float)
        sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
        if sv[0] == 0 or sv[2] / sv[0] < 1e-6:
            kind = "collinear" if sv[0] == 0 or sv[1] / sv[0] < 1e-6 else "coplanar"
            raise InputError(
                f"`points_world` are {kind}; the DLT needs points spanning 3D (e.g. a calibration"
                " frame or two orthogonal boards)."
            )
    P, s = _dlt_kernel(jnp.asarray(points_world), jnp.asarray(points_image))
    if is_concrete(s) and not float(s[-2]) > 1e-9 * float(s[0]):
        raise InputError(
            "`points_world`/`points_image`: the DLT system is degenerate (more than one solution);"
            " use more points spread through the working volume."
        )
    return P


def dlt_coefficients(P: Float[Array, "... 3 4"]) -> Float[Array, "... 11"]:
    """The 11 DLT coefficients L1…L11: P scaled so ``P[2, 3] = 1``, row-major, last dropped."""
    check_trailing_shape("P", P, (3, 4))
    P = jnp.asarray(P)
    if is_concrete(P) and np.any(np.abs(np.asarray(P[..., 2, 3])) < 1e-12 * np.abs(
            np.asarray(P)).max()):
        raise InputError(
            "`P`: the world origin lies on the camera's principal plane (P[2,3] = 0), which the"
            " 11-coefficient DLT form cannot represent; move the world origin."
        )
    L = (P / P[..., 2:3, 3:4]).reshape(P.shape[:-2] + (12,))
    return L[..., :11]


def projection_from_dlt_coefficients(L: Float[Array, "... 11"]) -> Float[Array, "... 3 4"]:
    """Inverse of :func:`dlt_coefficients`: (…, 11) → normalised P (…, 3, 4)."""
    check_trailing_shape("L", L, (11,))
    L = jnp.asarray(L)
    P = jnp.concatenate([L, jnp.ones_like(L[..., :1])], axis=-1).reshape(L.shape[:-1] + (3, 4))
    return normalize_projection(P)
