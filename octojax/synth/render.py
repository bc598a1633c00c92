"""Ray casting of a tapered tube and a body blob through a real camera (pure JAX kernels).

The tube is a union of spheres swept along the backbone (a canal surface), their radii
following the taper and their spacing a quarter of the local radius, so the surface is smooth
to < 1 % of the radius. Each pixel's ray (through the lens model: distorted pixels are
undistorted first) is intersected with every sphere (``cast_tube``; ``cast_tube_tiles`` per
tile of pixels against the spheres that reach it); the front-most hit gives depth, normal and
texture coordinates (arc length s, angle φ around the arm). Anti-aliasing is analytic: a
pixel's coverage is ``clip(0.5 + e, 0, 1)`` where e is the pixel distance from the ray to the
sphere's outline, taken as the maximum over spheres. The body is an ellipsoid, intersected the
same way. Everything is per frame and per view; the scene module loops and composes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from octojax.geometry.camera import Camera


def sphere_parameters(n_spheres: int, taper: float):
    """Fractions u ∈ [0, 1] along the arm where spheres sit, spaced ∝ the local radius.

    Radius r(u) ∝ 1 − (1 − taper) u; equal steps of ∫ du / r(u) put a constant number of
    spheres per radius along the whole arm. Returns (n_spheres,).
    """
    a = 1.0 - taper
    g = jnp.linspace(0.0, 1.0, n_spheres)
    if a < 1e-9:
        return g
    # ∫_0^u du / (1 − a u) = −log(1 − a u)/a; invert equal steps of it.
    total = -jnp.log(1.0 - a) / a
    return (1.0 - jnp.exp(-a * g * total)) / a


@jax.jit
def pixel_rays(camera: Camera, pixels):
    """World unit directions (P, 3) of the rays through distorted pixels (P, 2)."""
    ideal = camera.undistort_points(pixels)
    xn = camera.pixels_to_normalized(ideal)
    d_cam = jnp.concatenate([xn, jnp.ones_like(xn[:, :1])], axis=1)
    d = d_cam @ camera.R  # camera → world: Rᵀ d, written for row vectors
    return d / jnp.linalg.norm(d, axis=1, keepdims=True)


@jax.jit
def cast_tube(origin, rays, centres, radii, focal_px):
    """Intersect rays with a union of spheres.

    origin (3,) camera centre; rays (P, 3) unit; centres (S, 3); radii (S,); focal_px scalar.
    Returns coverage (P,) in [0, 1], depth (P,) along the ray (inf where no hit), the index
    (P,) of the sphere that shades the pixel (front-most hit, else the one with the largest
    coverage), and the surface point (P, 3) used for shading.
    """
    oc = centres - origin[None, :]  # (S, 3)
    tc = rays @ oc.T  # (P, S) ray parameter of closest approach
    d2 = jnp.sum(oc * oc, axis=1)[None, :] - tc * tc  # squared distance ray–centre
    r2 = (radii * radii)[None, :]
    inside = (d2 < r2) & (tc > 0)
    t_hit = jnp.where(inside, tc - jnp.sqrt(jnp.where(inside, r2 - d2, 0.0)), jnp.inf)
    dist = jnp.sqrt(jnp.maximum(d2, 0.0))
    edge_px = (radii[None, :] - dist) * focal_px / jnp.maximum(tc, 1e-6)
    cov = jnp.where(tc > 0, jnp.clip(0.5 + edge_px, 0.0, 1.0), 0.0)
    depth = jnp.min(t_hit, axis=1)
    hit = jnp.isfinite(depth)
    idx = jnp.where(hit, jnp.argmin(t_hit, axis=1), jnp.argmax(cov, axis=1))
    coverage = jnp.max(cov, axis=1)
    # Shading point: the hit, or on the outline nearest the ray for anti-aliased rim pixels.
    t_sel = jnp.take_along_axis(tc, idx[:, None], axis=1)[:, 0]
    c_sel = centres[idx]
    near = origin[None, :] + jnp.where(hit, depth, t_sel)[:, None] * rays
    off = near - c_sel
    off = off / jnp.maximum(jnp.linalg.norm(off, axis=1, keepdims=True), 1e-9)
    surface = c_sel + off * radii[idx][:, None]
    return coverage, depth, idx, surface


@jax.jit
def cast_tube_tiles(origin, rays, centres, radii, focal_px):
    """:func:`cast_tube` per tile of pixels, each against its own spheres.

    rays (N, Q, 3): N tiles of Q rays; centres (N, M, 3), radii (N, M): the spheres that can
    reach each tile (padded with spheres behind the camera, which cover nothing). Returns
    coverage, depth (N, Q), the sphere's index (N, Q) into the tile's M, and surface (N, Q, 3).
    """
    return jax.vmap(cast_tube, in_axes=(None, 0, 0, 0, None))(origin, rays, centres, radii,
                                                               focal_px)


@jax.jit
def cast_ellipsoid(origin, rays, centre, axes_matrix, focal_px):
    """Intersect rays with an ellipsoid {x : |A (x − centre)| ≤ 1}; A (3, 3).

    Returns coverage (P,), depth (P,) (inf where no hit) and the outward unit normal (P, 3).
    """
    o = (origin - centre) @ axes_matrix.T  # in the unit-sphere frame
    d = rays @ axes_matrix.T
    dd = jnp.sum(d * d, axis=1)
    tc = -(d @ o) / dd
    closest = o[None, :] + tc[:, None] * d
    q2 = jnp.sum(closest * closest, axis=1)  # squared distance to the centre, unit frame
    inside = (q2 < 1.0) & (tc > 0)
    t_hit = jnp.where(inside, tc - jnp.sqrt(jnp.where(inside, (1.0 - q2) / dd, 0.0)), jnp.inf)
    # Outline distance in pixels, from the unit-frame miss distance scaled back to world.
    scale = jnp.sqrt(dd)  # world length → unit-frame length along the ray
    edge_px = (1.0 - jnp.sqrt(q2)) / scale * focal_px / jnp.maximum(tc, 1e-6)
    coverage = jnp.where(tc > 0, jnp.clip(0.5 + edge_px, 0.0, 1.0), 0.0)
    p = origin[None, :] + jnp.where(jnp.isfinite(t_hit), t_hit, tc)[:, None] * rays
    n = (p - centre[None, :]) @ (axes_matrix.T @ axes_matrix)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    return coverage, t_hit, n
