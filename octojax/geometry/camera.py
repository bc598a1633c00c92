"""Camera models (paper §3.3): projection matrices and the intrinsic/extrinsic form.

Two forms describe one pinhole camera:

- a 3×4 projection matrix ``P`` (world → homogeneous image), as the DLT estimates it;
- :class:`Camera`: intrinsics (focal lengths, principal point, skew), extrinsics (a rotation
  vector and translation, world → camera: ``x_cam = R x_world + t``) and OpenCV's lens
  distortion ``(k1, k2, p1, p2, k3)``.

Conversions are exact both ways for a distortion-free camera (``P = K [R | t]`` up to scale);
:func:`decompose_projection` uses an RQ decomposition with positive focal lengths and a proper
rotation. Image coordinates are ``(x, y)`` = (column, row) in pixels, origin top-left.

All functions are pure JAX, NaN-safe under autodiff, and broadcast over leading axes.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from octojax.errors import InputError
from octojax.geometry._checks import check_finite, check_trailing_shape, is_concrete

_TINY = 1e-12
_R2_MAX = 1e4  # see distort


# --------------------------------------------------------------------------- rotations
@jax.jit
def rotation_matrix(rotation_vector: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rodrigues' formula: rotation vector (axis × angle, radians) → rotation matrix.

    NaN-free value and gradient at the zero rotation (Taylor branch, double-``where``).
    """
    r = jnp.asarray(rotation_vector)
    theta2 = jnp.sum(r * r, axis=-1)
    small = theta2 < 1e-8
    theta2_safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / theta2_safe)
    zero = jnp.zeros_like(r[..., 0])
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    hat = jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )
    eye = jnp.broadcast_to(jnp.eye(3, dtype=hat.dtype), hat.shape)
    return eye + a[..., None, None] * hat + b[..., None, None] * (hat @ hat)


@jax.jit
def rotation_vector(R: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    """Rotation matrix → rotation vector (inverse of :func:`rotation_matrix`).

    Goes through a unit quaternion chosen by Shepperd's rule (the largest of w, x, y, z is
    computed from a square root), so it is accurate for every angle in [0, π].
    """
    R = jnp.asarray(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    a21, a12 = R[..., 2, 1], R[..., 1, 2]
    a02, a20 = R[..., 0, 2], R[..., 2, 0]
    a10, a01 = R[..., 1, 0], R[..., 0, 1]
    d21, d02, d10 = a21 - a12, a02 - a20, a10 - a01
    s21, s02, s10 = a21 + a12, a02 + a20, a10 + a01

    def root(v):  # 2 * sqrt(v), guarded so that unused branches stay finite
        return 2.0 * jnp.sqrt(jnp.maximum(v, 1e-12))

    sw = root(1.0 + tr)
    sx = root(1.0 + r00 - r11 - r22)
    sy = root(1.0 - r00 + r11 - r22)
    sz = root(1.0 - r00 - r11 + r22)
    q_w = jnp.stack([sw / 4, d21 / sw, d02 / sw, d10 / sw], axis=-1)
    q_x = jnp.stack([d21 / sx, sx / 4, s10 / sx, s02 / sx], axis=-1)
    q_y = jnp.stack([d02 / sy, s10 / sy, sy / 4, s21 / sy], axis=-1)
    q_z = jnp.stack([d10 / sz, s02 / sz, s21 / sz, sz / 4], axis=-1)
    which = jnp.argmax(jnp.stack([tr, r00, r11, r22], axis=-1), axis=-1)[..., None]
    q = jnp.where(which == 0, q_w, jnp.where(which == 1, q_x, jnp.where(which == 2, q_y, q_z)))
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)  # w >= 0: angle in [0, π]
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < 1e-12
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    scale = jnp.where(small, 2.0 / jnp.maximum(w, 0.5), 2.0 * jnp.arctan2(n, w) / n)
    return scale[..., None] * v


# ------------------------------------------------------------------------- intrinsics
@jax.jit
def intrinsic_matrix(focal, principal, skew) -> Float[Array, "... 3 3"]:
    """K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]].

    focal (..., 2), principal (..., 2), skew (...) in pixels → K (..., 3, 3).
    """
    focal, principal, skew = jnp.asarray(focal), jnp.asarray(principal), jnp.asarray(skew)
    zero = jnp.zeros_like(focal[..., 0])
    one = jnp.ones_like(zero)
    return jnp.stack(
        [
            jnp.stack([focal[..., 0], skew * one, principal[..., 0]], axis=-1),
            jnp.stack([zero, focal[..., 1], principal[..., 1]], axis=-1),
            jnp.stack([zero, zero, one], axis=-1),
        ],
        axis=-2,
    )


@jax.jit
def distort(points_normalized: Float[Array, "... 2"], distortion: Float[Array, 5]):
    """Apply OpenCV's radial–tangential model to ideal normalized points ``(x/z, y/z)``.

    ``distortion`` = (k1, k2, p1, p2, k3) of one camera. Returns distorted normalized points
    (..., 2).
    """
    distortion = jnp.asarray(distortion)
    k1, k2, p1, p2, k3 = (distortion[i] for i in range(5))
    x, y = points_normalized[..., 0], points_normalized[..., 1]
    r2 = x * x + y * y
    # The radial polynomial is held at its value at r = 100 (89.4° off axis) beyond it: no lens
    # model fitted on an image means anything there, and r⁶ of a point near the principal
    # plane (r ~ 1e12) overflows float32 and turns the gradient to NaN (0 · inf).
    s2 = jnp.minimum(r2, _R2_MAX)
    radial = 1.0 + s2 * (k1 + s2 * (k2 + s2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


@functools.partial(jax.jit, static_argnames="num_iter")
def undistort_normalized(points_distorted: Float[Array, "... 2"], distortion, num_iter: int = 10):
    """Invert :func:`distort` by Newton's method (``num_iter`` fixed steps; differentiable).

    Converges quadratically inside the region where the model is monotone (the image for any
    physically sensible lens). Returns ideal normalized points (..., 2); NaN where Newton did
    not converge (``|distort(p) − q| > tol·(1 + |q|)``, tol = max(1e-6, 100 ε)), e.g. beyond
    the fold of a strongly barrel-distorting model, where a point has no preimage.
    """
    q = jnp.asarray(points_distorted)

    def f(p):
        return distort(p, distortion)

    def step(_, p):
        # Jacobian of the 2-vector map, one 2×2 per point, by forward-mode autodiff.
        jx = jax.jvp(f, (p,), (jnp.broadcast_to(jnp.array([1.0, 0.0], p.dtype), p.shape),))
        jy = jax.jvp(f, (p,), (jnp.broadcast_to(jnp.array([0.0, 1.0], p.dtype), p.shape),))[1]
        r = jx[0] - q
        a, c = jx[1][..., 0], jx[1][..., 1]  # d(f)/dx
        b, d = jy[..., 0], jy[..., 1]  # d(f)/dy
        det = a * d - b * c
        det = jnp.where(jnp.abs(det) < _TINY, _TINY, det)
        dx = (d * r[..., 0] - b * r[..., 1]) / det
        dy = (-c * r[..., 0] + a * r[..., 1]) / det
        return p - jnp.stack([dx, dy], axis=-1)

    p = jax.lax.fori_loop(0, num_iter, step, q)
    # the where is on the output only: converged points keep their gradient, and the flag
    # (a comparison) has none
    tol = max(1e-6, 100 * float(jnp.finfo(p.dtype).eps))
    miss = jnp.linalg.norm(f(p) - q, axis=-1) > tol * (1.0 + jnp.linalg.norm(q, axis=-1))
    return jnp.where(miss[..., None], jnp.nan, p)


# ------------------------------------------------------------------ projection matrices
@jax.jit
def compose_projection(K, R, t) -> Float[Array, "... 3 4"]:
    """P = K [R | t]; K, R (..., 3, 3), t (..., 3)."""
    K, R, t = jnp.asarray(K), jnp.asarray(R), jnp.asarray(t)
    return K @ jnp.concatenate([R, t[..., :, None]], axis=-1)


@jax.jit
def normalize_projection(P: Float[Array, "... 3 4"]) -> Float[Array, "... 3 4"]:
    """Fix the free scale of P: ``det(P[:, :3]) > 0`` and ``|P[2, :3]| = 1``.

    Then ``P[2] · (X, 1)`` is the metric depth of X in front of the camera.
    """
    P = jnp.asarray(P)
    M = P[..., :3]
    sign = jnp.where(jnp.linalg.det(M) < 0, -1.0, 1.0)
    n = jnp.linalg.norm(M[..., 2, :], axis=-1)
    n = jnp.where(n < _TINY, 1.0, n)
    return P * (sign / n)[..., None, None]


@jax.jit
def decompose_projection(P: Float[Array, "3 4"]):
    """Split P into ``(K, R, t)`` with ``P ∝ K [R | t]``.

    RQ decomposition of ``P[:, :3]`` with positive diagonal of K (``K[2, 2] = 1``) and
    ``det R = +1``. Batched over leading axes. Differentiable.
    """
    P = normalize_projection(P)
    flip = jnp.eye(3, dtype=P.dtype)[::-1]
    M = P[..., :3]
    Q, U = jnp.linalg.qr(jnp.swapaxes(flip @ M, -1, -2))
    K = flip @ jnp.swapaxes(U, -1, -2) @ flip
    R = flip @ jnp.swapaxes(Q, -1, -2)
    d = jnp.where(jnp.diagonal(K, axis1=-2, axis2=-1) < 0, -1.0, 1.0)
    K = K * d[..., None, :]
    R = R * d[..., :, None]
    t = jnp.linalg.solve(K, P[..., 3:])[..., 0]
    K = K / K[..., 2:3, 2:3]
    return K, R, t


def project(P: Float[Array, "3 4"], points_world: Float[Array, "... 3"]) -> Float[Array, "... 2"]:
    """Pinhole projection of world points by a projection matrix P (3, 4) → (..., 2) pixels.

    Points on the camera's principal plane (depth 0) give large but finite values; use
    :func:`depth` to tell points in front of the camera.
    """
    check_trailing_shape("P", P, (3, 4))
    check_trailing_shape("points_world", points_world, (3,))
    h = homogeneous(jnp.asarray(points_world)) @ jnp.swapaxes(jnp.asarray(P), -1, -2)
    return _dehomogenize(h)


def depth(P: Float[Array, "3 4"], points_world: Float[Array, "... 3"]) -> Float[Array, ...]:
    """Signed depth of world points along the optical axis (world units; > 0 in front)."""
    Pn = normalize_projection(P)
    return jnp.asarray(points_world) @ Pn[..., 2, :3] + Pn[..., 2, 3]


def homogeneous(x: Float[Array, "... D"]) -> Float[Array, "... D+1"]:
    """Append a 1 to each point."""
    x = jnp.asarray(x)
    return jnp.concatenate([x, jnp.ones_like(x[..., :1])], axis=-1)


def _dehomogenize(h):
    w = h[..., 2:]
    w = jnp.where(jnp.abs(w) < _TINY, jnp.where(w < 0, -_TINY, _TINY), w)
    return h[..., :2] / w


def look_at(centre, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """World→camera ``(R, t)`` of a camera at ``centre`` (3,) looking at ``target`` (3,).

    The image x axis is horizontal (perpendicular to ``up``), image y points down.
    """
    centre, target, up = (jnp.asarray(a, dtype=float) for a in (centre, target, up))
    z = target - centre
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)
    R = jnp.stack([x, y, z])
    return R, -R @ centre


def distortion_folds_inside(camera: Camera, image_size: tuple[int, int],
                            samples: int = 512) -> bool:
    """Whether a (single, concrete) camera's lens model folds inside its image: along the ray
    from the principal point to some corner, the distorted radius stops growing before it
    reaches the corner's — the pixels beyond have no undistorted point (or a wrong one).
    A fit whose marks leave the corners empty can give such a model with a small RMS."""
    W, H = image_size
    corners = camera.pixels_to_normalized(jnp.array(
        [[0.0, 0.0], [W - 1.0, 0.0], [0.0, H - 1.0], [W - 1.0, H - 1.0]]))
    s = jnp.linspace(0.0, 2.0, samples)[:, None, None]
    along = s * corners[None]  # (samples, 4, 2) ideal points on the rays
    reach = jnp.sum(distort(along, camera.distortion) * corners[None], -1)  # (samples, 4)
    need = jnp.sum(corners * corners, -1)[None]
    rising = jnp.cumprod(jnp.diff(reach, axis=0) > 0, axis=0).astype(bool)
    # the farthest the distorted ray gets while it still rises, against the corner's radius
    farthest = jnp.max(jnp.where(rising, reach[1:], 0.0), axis=0, keepdims=True)
    return bool(jnp.any(farthest < need))


def check_projection(name: str, P) -> None:
    """Require shape (..., 3, 4); on concrete input also finite values and rank-3 ``P[:, :3]``."""
    check_trailing_shape(name, P, (3, 4))
    if not is_concrete(P):
        return
    check_finite(name, P)
    rank = np.linalg.matrix_rank(np.asarray(P, float)[..., :3])
    if np.any(rank < 3):
        bad = np.argwhere(np.reshape(rank, -1) < 3)[:, 0].tolist()
        which = "" if np.ndim(rank) == 0 else f" (matrices {bad} of the batch)"
        raise InputError(
            f"`{name}`: P[:, :3] is singular{which}: not a finite pinhole camera (an affine or"
            " degenerate projection); give 3×4 matrices whose left 3×3 block is invertible."
        )


# ----------------------------------------------------------------------------- Camera
class Camera(eqx.Module):
    """A pinhole camera with OpenCV lens distortion, as a PyTree of arrays.

    Fields (each may carry leading batch axes, e.g. ``(V, ...)`` for a rig):

    - ``focal`` (2,): fx, fy in pixels; ``principal`` (2,): cx, cy in pixels; ``skew`` ().
    - ``rotation`` (3,): rotation vector, world → camera; ``translation`` (3,): world units.
    - ``distortion`` (5,): k1, k2, p1, p2, k3 (zeros: no distortion).

    A point maps as ``x_cam = R(rotation) x_world + translation``, then ``(x/z, y/z)``, then
    distortion, then K.
    """

    focal: Float[Array, "... 2"]
    principal: Float[Array, "... 2"]
    skew: Float[Array, ...]
    rotation: Float[Array, "... 3"]
    translation: Float[Array, "... 3"]
    distortion: Float[Array, "... 5"]

    def __init__(self, focal, principal, rotation, translation, skew=0.0, distortion=None):
        focal = jnp.asarray(focal)
        if not jnp.issubdtype(focal.dtype, jnp.floating):
            focal = focal.astype(float)  # integer focal lengths must not truncate the rest
        self.focal = focal
        self.principal = jnp.asarray(principal, dtype=self.focal.dtype)
        self.rotation = jnp.asarray(rotation, dtype=self.focal.dtype)
        self.translation = jnp.asarray(translation, dtype=self.focal.dtype)
        self.skew = jnp.broadcast_to(jnp.asarray(skew, self.focal.dtype), self.focal.shape[:-1])
        if distortion is None:
            distortion = jnp.zeros(self.focal.shape[:-1] + (5,), self.focal.dtype)
        self.distortion = jnp.asarray(distortion, dtype=self.focal.dtype)

    def __check_init__(self):
        for name, n in (("focal", 2), ("principal", 2), ("rotation", 3), ("translation", 3),
                        ("distortion", 5)):
            check_trailing_shape(f"Camera.{name}", getattr(self, name), (n,))

    # -- forms
    @classmethod
    def from_krt(cls, K, R, t, distortion=None) -> Camera:
        """From K (3, 3), R (3, 3) world→camera, t (3,) and optional distortion (5,)."""
        K = jnp.asarray(K)
        K = K / K[..., 2:3, 2:3]
        return cls(
            focal=jnp.stack([K[..., 0, 0], K[..., 1, 1]], axis=-1),
            principal=jnp.stack([K[..., 0, 2], K[..., 1, 2]], axis=-1),
            skew=K[..., 0, 1],
            rotation=rotation_vector(R),
            translation=t,
            distortion=distortion,
        )

    @classmethod
    def from_projection(cls, P) -> Camera:
        """From a projection matrix (3, 4); distortion is zero. Exact: ``cam.P ∝ P``."""
        check_projection("P", P)
        return cls.from_krt(*decompose_projection(jnp.asarray(P)))

    @property
    def K(self) -> Float[Array, "... 3 3"]:
        return intrinsic_matrix(self.focal, self.principal, self.skew)

    @property
    def R(self) -> Float[Array, "... 3 3"]:
        return rotation_matrix(self.rotation)

    @property
    def P(self) -> Float[Array, "... 3 4"]:
        """The pinhole projection matrix K [R | t] (ignores distortion)."""
        return compose_projection(self.K, self.R, self.translation)

    @property
    def center(self) -> Float[Array, "... 3"]:
        """Optical centre in world coordinates, ``-Rᵀ t``."""
        return -(jnp.swapaxes(self.R, -1, -2) @ self.translation[..., None])[..., 0]

    # -- maps
    @eqx.filter_jit
    def to_camera(self, points_world: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """World → camera coordinates. Single (unbatched) camera; points (..., 3)."""
        Rt = jnp.concatenate([self.R, self.translation[:, None]], axis=1)
        return homogeneous(jnp.asarray(points_world)) @ Rt.T

    @eqx.filter_jit
    def project(self, points_world: Float[Array, "... 3"]) -> Float[Array, "... 2"]:
        """World points (..., 3) → distorted pixel coordinates (..., 2). Single camera."""
        check_trailing_shape("points_world", points_world, (3,))
        return self.normalized_to_pixels(distort(_dehomogenize(self.to_camera(points_world)),
                                                 self.distortion))

    def normalized_to_pixels(self, points_normalized):
        """(x, y) normalized → pixels through K."""
        x, y = points_normalized[..., 0], points_normalized[..., 1]
        u = self.focal[0] * x + self.skew * y + self.principal[0]
        v = self.focal[1] * y + self.principal[1]
        return jnp.stack([u, v], axis=-1)

    def pixels_to_normalized(self, points_image):
        """Pixels → (x, y) normalized through K⁻¹."""
        y = (points_image[..., 1] - self.principal[1]) / self.focal[1]
        x = (points_image[..., 0] - self.principal[0] - self.skew * y) / self.focal[0]
        return jnp.stack([x, y], axis=-1)

    @eqx.filter_jit
    def undistort_points(self, points_image: Float[Array, "... 2"], num_iter: int = 10):
        """Distorted pixels (..., 2) → the pixels an ideal pinhole camera (same K) would see.

        The result projects by :attr:`P` exactly; this is what triangulation needs.
        """
        check_trailing_shape("points_image", points_image, (2,))
        normalized = undistort_normalized(
            self.pixels_to_normalized(jnp.asarray(points_image)), self.distortion, num_iter
        )
        return self.normalized_to_pixels(normalized)
