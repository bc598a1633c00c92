"""The curvature skeletal measure of a Poisson solution (paper §3.2.1; Gorelick et al. 2006).

    κ = −div(∇U / |∇U|)      curvature of the level set of U through each pixel
    κ̃ = U κ / |∇U|           scale-invariant: large on the medial ridge, small near the rim

Derivatives are central differences (h = 1); |∇U| is floored at ``grad_floor`` with the
double-``where`` pattern, so values and gradients are NaN-free everywhere (outside the mask,
where U = 0, both measures are 0). Disk check: κ̃ = (R² − r²) / (2 r²).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from octojax.errors import InputError
from octojax.skeleton.poisson import solve_poisson_stack


def _central(f):
    """∂f/∂x, ∂f/∂y by central differences with zero values beyond the grid: (H, W) each."""
    p = jnp.pad(f, 1)
    fx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    fy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return fx, fy


def skeletal_measure(U: Float[Array, "H W"], grad_floor: float = 1e-6):
    """κ and κ̃ of a Poisson solution U (H, W) → (kappa (H, W), kappa_tilde (H, W)).
    ``grad_floor``: finite and > 0 (checked unless traced)."""
    if not isinstance(grad_floor, jax.core.Tracer) and not 0 < grad_floor < math.inf:
        raise InputError("`grad_floor` (the floor of |∇U| in the skeletal measure) must be "
                         f"finite and > 0; got {grad_floor!r}.")
    return _skeletal_measure(U, grad_floor)


@jax.jit
def _skeletal_measure(U, grad_floor):
    # U is 0 beyond the grid (the solve's boundary condition): working on one ring of those
    # zeros gives the normals just outside the border, so a mask touching the border gets the
    # κ it would get inside a larger image.
    U = jnp.pad(jnp.asarray(U), 1)
    ux, uy = _central(U)
    g2 = ux * ux + uy * uy
    small = g2 < grad_floor * grad_floor
    g = jnp.sqrt(jnp.where(small, 1.0, g2))
    g = jnp.where(small, grad_floor, g)
    nx, ny = ux / g, uy / g
    dnx, _ = _central(nx)
    _, dny = _central(ny)
    U, g = U[1:-1, 1:-1], g[1:-1, 1:-1]
    kappa = -(dnx + dny)[1:-1, 1:-1]
    inside = U > 0
    kappa = jnp.where(inside, kappa, 0.0)
    kappa_tilde = jnp.where(inside, U * kappa / g, 0.0)
    return kappa, kappa_tilde


@jax.jit
def ridge_maxima(U: Float[Array, "H W"], kappa_tilde: Float[Array, "H W"]) -> Bool[Array, "H W"]:
    """Pixels where κ̃ is a local maximum across the medial ridge *(ours)*.

    The ridge's normal is the eigenvector of the Hessian of U with the most negative
    eigenvalue; κ̃ at the pixel is compared with κ̃ one pixel either way along it (bilinear).
    On the tapered, thick parts of an arm κ̃ exceeds any fixed threshold in a band several
    pixels wide; this keeps its crest (about one pixel wide).
    """
    U = jnp.asarray(U)
    kt = jnp.asarray(kappa_tilde)
    ux, uy = _central(jnp.pad(U, 1))  # one ring of U's zeros, as in skeletal_measure
    uxx, uxy = _central(ux)
    _, uyy = _central(uy)
    half_trace = 0.5 * (uxx + uyy)
    disc = jnp.sqrt(jnp.maximum(half_trace**2 - (uxx * uyy - uxy * uxy), 0.0))
    lam = half_trace - disc  # most negative eigenvalue
    # From the row of H − λI with the larger entries (λ ≤ min(uxx, uyy), so the first row
    # when uxx ≥ uyy): with uxy = 0 and λ ≈ uxx (across a vertical strip) the first row's
    # (uxy, λ − uxx) is float32 rounding noise.
    first = uxx >= uyy
    vx = jnp.where(first, uxy, lam - uyy)
    vy = jnp.where(first, lam - uxx, uxy)
    n2 = vx * vx + vy * vy
    degenerate = n2 < 1e-24  # isotropic (a double eigenvalue) or flat: use an axis
    n = jnp.sqrt(jnp.where(degenerate, 1.0, n2))
    axis_x = jnp.abs(uxx) >= jnp.abs(uyy)  # the axis of stronger (negative) curvature
    vx = jnp.where(degenerate, jnp.where(axis_x, 1.0, 0.0), vx / n)
    vy = jnp.where(degenerate, jnp.where(axis_x, 0.0, 1.0), vy / n)
    vx, vy = vx[1:-1, 1:-1], vy[1:-1, 1:-1]
    yy, xx = jnp.mgrid[0 : U.shape[0], 0 : U.shape[1]].astype(U.dtype)
    ahead = jax.scipy.ndimage.map_coordinates(kt, [yy + vy, xx + vx], order=1, mode="constant")
    behind = jax.scipy.ndimage.map_coordinates(kt, [yy - vy, xx - vx], order=1,
                                               mode="constant")
    return (kt >= ahead) & (kt >= behind)


def skeletal_points(
    kappa_tilde: Float[Array, "H W"],
    mask: Bool[Array, "H W"],
    threshold: float = 2.0,
    U: Float[Array, "H W"] | None = None,
) -> Bool[Array, "H W"]:
    """Skeletal points: silhouette pixels where κ̃ exceeds ``threshold`` (1–4 are typical).

    With ``U`` (the Poisson solution), only the crest of that region is kept
    (:func:`ridge_maxima`), so the points lie on the medial ridge. Returns (H, W) bool.
    ``threshold`` is checked (:func:`check_threshold`) unless traced.
    """
    if not isinstance(threshold, jax.core.Tracer):
        check_threshold(threshold)
    points = (jnp.asarray(kappa_tilde) > threshold) & (jnp.asarray(mask) > 0)
    if U is not None:
        points = points & ridge_maxima(U, kappa_tilde)
    return points


def check_threshold(threshold) -> None:
    """Raises :class:`~octojax.errors.InputError` unless ``threshold`` is finite and > 0.
    κ̃ has the sign of the level sets' curvature: > 0 from the medial ridge out to the rim
    (where it falls to 0), < 0 only by concave parts of the outline, so a threshold ≤ 0 no
    longer singles out the ridge."""
    try:
        ok = not isinstance(threshold, bool | str) and 0 < float(threshold) < math.inf
    except (TypeError, ValueError):  # a string, None, an array of several values
        ok = False
    if not ok:
        raise InputError("`threshold` (skeletal points: κ̃ above it) must be finite and > 0 "
                         f"(1–4 are typical); got {threshold!r}.")


def skeletal_points_from_masks(masks, threshold: float = 2.0, poisson=None) -> Bool[Array, ...]:
    """Masks (..., H, W) bool → skeletal points (..., H, W) bool on the medial ridge:
    :func:`~octojax.skeleton.solve_poisson_stack` (``poisson``: its ``PoissonParams``), then
    κ̃ (:func:`skeletal_measure`) and :func:`skeletal_points` with U, frame by frame."""
    return skeletal_points_and_solution(masks, threshold, poisson)[0]


def skeletal_points_and_solution(masks, threshold: float = 2.0, poisson=None):
    """:func:`skeletal_points_from_masks` and the Poisson solution it came from (its
    ``result`` per frame says whether CG converged within ``max_steps``)."""
    check_threshold(threshold)
    solution = solve_poisson_stack(masks, poisson)
    U = solution.U
    shape = U.shape
    U = U.reshape((-1,) + shape[-2:])
    flat = jnp.asarray(masks, bool).reshape(U.shape)
    points = jax.vmap(lambda u, m: skeletal_points(skeletal_measure(u)[1], m, threshold, U=u))(
        U, flat)
    return points.reshape(shape), solution
