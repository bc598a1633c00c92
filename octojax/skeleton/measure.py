"""The curvature skeletal measure of a Poisson solution (paper §3.2.1; Gorelick et al. 2006).

    κ = −div(∇U / |∇U|)      curvature of the level set of U through each pixel
    κ̃ = U κ / |∇U|           scale-invariant: large on the medial ridge, small near the rim

Derivatives are central differences (h = 1); |∇U| is floored at ``grad_floor`` with the
double-``where`` pattern, so values and gradients are NaN-free everywhere (outside the mask,
where U = 0, both measures are 0). Disk check: κ̃ = (R² − r²) / (2 r²).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def _central(f):
    """∂f/∂x, ∂f/∂y by central differences with zero values beyond the grid: (H, W) each."""
    p = jnp.pad(f, 1)
    fx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    fy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return fx, fy


@jax.jit
def skeletal_measure(U: Float[Array, "H W"], grad_floor: float = 1e-6):
    """κ and κ̃ of a Poisson solution U (H, W) → (kappa (H, W), kappa_tilde (H, W))."""
    U = jnp.asarray(U)
    ux, uy = _central(U)
    g2 = ux * ux + uy * uy
    small = g2 < grad_floor * grad_floor
    g = jnp.sqrt(jnp.where(small, 1.0, g2))
    g = jnp.where(small, grad_floor, g)
    nx, ny = ux / g, uy / g
    dnx, _ = _central(nx)
    _, dny = _central(ny)
    kappa = -(dnx + dny)
    inside = U > 0
    kappa = jnp.where(inside, kappa, 0.0)
    kappa_tilde = jnp.where(inside, U * kappa / g, 0.0)
    return kappa, kappa_tilde


def skeletal_points(
    kappa_tilde: Float[Array, "H W"], mask: Bool[Array, "H W"], threshold: float = 2.0
) -> Bool[Array, "H W"]:
    """Pixels of the silhouette where κ̃ exceeds ``threshold`` (1–4 are typical): (H, W) bool."""
    return (jnp.asarray(kappa_tilde) > threshold) & (jnp.asarray(mask) > 0)
