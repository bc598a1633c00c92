"""The Poisson equation on a silhouette (paper §3.2.1; Gorelick et al., PAMI 2006).

Solve ``ΔU = −1`` inside the silhouette, ``U = 0`` outside, with the 5-point Laplacian (h = 1).
The discrete system is ``A U = b`` with

    A(m) = M L M + (I − M²),    b = m,

where L is the 5-point operator ``4u − Σ neighbours`` with zero values beyond the grid, and
``M = diag(m)`` the mask. For a binary mask this is the masked Laplacian inside and the identity
outside (so U = 0 there); for a soft mask m ∈ [0, 1] it stays symmetric positive definite, which
is what makes U differentiable with respect to the mask. The solve is matrix-free conjugate
gradients (our own PCG; :func:`_solve_window` says why not ``lineax.CG``), preconditioned by
one geometric multigrid V-cycle on masked grids — cell-centred coarsening (a coarse cell is
inside when any of its four children is), damped Jacobi smoothing, bilinear prolongation and
its adjoint as restriction, rediscretised coarse operators — which keeps the number of
iterations nearly independent of the silhouette's size. Derivatives come from implicit
differentiation of the linear solve (``jax.lax.custom_linear_solve``).

Work happens on a crop: :func:`solve_poisson` takes the crop shape as a static parameter and
slices the window holding the mask with ``lax.dynamic_slice``, so one recording (all frames
padded to one bucketed crop) compiles once; :func:`solve_poisson_stack` picks the bucket and
vmaps over any leading (V, T) axes.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from octojax.errors import InputError


class PoissonParams(eqx.Module):
    """Parameters of the Poisson solve.

    rtol : CG stops when every pixel's residual is ≤ rtol · max|b| (b = 1 inside).
    max_steps : CG iteration cap.
    levels : multigrid levels (1 = plain Jacobi preconditioning); the crop sides are multiples
        of ``2**(levels − 1)``.
    smoothing : damped Jacobi sweeps before and after each coarse correction.
    omega : Jacobi damping.
    """

    rtol: float = 1e-5
    max_steps: int = eqx.field(static=True, default=200)
    levels: int = eqx.field(static=True, default=5)
    smoothing: int = eqx.field(static=True, default=1)
    omega: float = 0.8

    def __check_init__(self):
        if not 0 < self.rtol < 1:
            raise InputError(f"PoissonParams.rtol must be in (0, 1); got {self.rtol}.")
        if self.levels < 1 or self.smoothing < 1 or self.max_steps < 1:
            raise InputError("PoissonParams.levels, smoothing and max_steps must be ≥ 1.")
        if not 0 < self.omega <= 1:
            raise InputError(f"PoissonParams.omega must be in (0, 1]; got {self.omega}.")


RESULT_SUCCESS = 0
RESULT_MAX_STEPS = 1


class PoissonSolution(eqx.Module):
    """U (H, W) float: the solution, 0 outside the mask; steps: CG iterations; residual:
    CG's final max-norm residual relative to ``max(b)`` (its recurrence; in float32 the residual
    recomputed from U is limited by rounding, ≈ 1e-7 · 4 max U); empty: the mask had no pixel;
    result: ``RESULT_SUCCESS`` (0) or ``RESULT_MAX_STEPS`` (1: CG stopped at ``max_steps``)."""

    U: Float[Array, "H W"]
    steps: Int[Array, ""]
    residual: Float[Array, ""]
    empty: Bool[Array, ""]
    result: Int[Array, ""]


# ------------------------------------------------------------------ operators on a grid
def _neighbour_sum(u):
    p = jnp.pad(u, 1)
    return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:]


def poisson_operator(m, u, scale=1.0):
    """``A(m) u`` with ``A = M L M / scale + I − M²`` (module docstring); m, u (h, w)."""
    mu = m * u
    return m * (4.0 * mu - _neighbour_sum(mu)) / scale + (1.0 - m * m) * u


def _prolong(c, shape):
    """Cell-centred bilinear prolongation (h/2, w/2) → (h, w), zero beyond the grid."""
    p = jnp.pad(c, 1)
    centre = p[1:-1, 1:-1]
    out = []
    for di in (-1, 1):
        row = []
        for dj in (-1, 1):
            vi = p[1 + di:p.shape[0] - 1 + di, 1:-1]
            vj = p[1:-1, 1 + dj:p.shape[1] - 1 + dj]
            vij = p[1 + di:p.shape[0] - 1 + di, 1 + dj:p.shape[1] - 1 + dj]
            row.append((9 * centre + 3 * vi + 3 * vj + vij) / 16)
        out.append(row)
    # Interleave: fine (2i + a, 2j + b) takes the (a, b) child, a/b = 0 ↔ offset −1.
    top = jnp.stack([out[0][0], out[0][1]], axis=-1).reshape(c.shape[0], -1)
    bottom = jnp.stack([out[1][0], out[1][1]], axis=-1).reshape(c.shape[0], -1)
    return jnp.stack([top, bottom], axis=1).reshape(shape)


def _restrict_axis(f, axis):
    """Adjoint of 1-D cell-centred linear prolongation: c_i = (f_{2i−1} + 3 f_{2i} + 3 f_{2i+1}
    + f_{2i+2}) / 4, zero beyond the grid."""
    f = jnp.moveaxis(f, axis, 0)
    n = f.shape[0]
    fp = jnp.pad(f, ((1, 1),) + ((0, 0),) * (f.ndim - 1))
    c = (fp[0:n:2] + 3 * fp[1:n + 1:2] + 3 * fp[2:n + 2:2] + fp[3:n + 3:2]) / 4
    return jnp.moveaxis(c, 0, axis)


def _restrict(f):
    """Pᵀ of :func:`_prolong` (bilinear = tensor product of the 1-D rule), written out: it is
    about 6× faster on a CPU than ``jax.linear_transpose`` of the prolongation."""
    return _restrict_axis(_restrict_axis(f, 0), 1)


def _coarsen_mask(m):
    h, w = m.shape
    return jnp.max(m.reshape(h // 2, 2, w // 2, 2), axis=(1, 3))


def _v_cycle(masks, r, params: PoissonParams, level=0):
    """One V-cycle for A_level e = r (zero initial guess): a symmetric positive operator."""
    m = masks[level]
    scale = 4.0**level  # rediscretised −Δ with spacing 2^level, in units of the fine level
    diag = m * m * 4.0 / scale + (1.0 - m * m)
    if level == len(masks) - 1:
        e = jnp.zeros_like(r)
        for _ in range(4 * params.smoothing):
            e = e + params.omega * (r - poisson_operator(m, e, scale)) / diag
        return e
    e = jnp.zeros_like(r)
    for _ in range(params.smoothing):
        e = e + params.omega * (r - poisson_operator(m, e, scale)) / diag
    res = r - poisson_operator(m, e, scale)
    rc = _restrict(res * m)  # full weighting: the adjoint of bilinear prolongation
    ec = _v_cycle(masks, 0.25 * rc * masks[level + 1], params, level + 1)
    e = e + m * _prolong(ec, r.shape)
    for _ in range(params.smoothing):
        e = e + params.omega * (r - poisson_operator(m, e, scale)) / diag
    return e


# ----------------------------------------------------------------------------- solving
def _pcg(matvec, b, precond, rtol, max_steps):
    """Preconditioned conjugate gradients; stops when max|r| ≤ rtol · max|b| (or max_steps).

    Returns (x, (steps, max|r| / max|b|)).
    """
    def dot(a, c):
        return jnp.sum(a * c)

    scale = jnp.maximum(jnp.max(jnp.abs(b)), jnp.finfo(b.dtype).tiny)
    x = jnp.zeros_like(b)
    r = b
    z = precond(r)
    p = z
    gamma = dot(r, z)

    def cond(state):
        _, r, _, _, step = state
        return (jnp.max(jnp.abs(r)) > rtol * scale) & (step < max_steps)

    def body(state):
        x, r, p, gamma, step = state
        q = matvec(p)
        pq = dot(p, q)
        alpha = gamma / jnp.where(pq > 0, pq, 1.0)
        x = x + alpha * p
        r = r - alpha * q
        z = precond(r)
        gamma_new = dot(r, z)
        beta = gamma_new / jnp.where(gamma > 0, gamma, 1.0)
        return x, r, z + beta * p, gamma_new, step + 1

    x, r, _, _, steps = jax.lax.while_loop(cond, body, (x, r, p, gamma, jnp.asarray(0)))
    return x, (steps, jnp.max(jnp.abs(r)) / scale)


def _solve_window(m, params: PoissonParams, rhs=None):
    """Solve on one (h, w) window, sides multiples of 2**(levels − 1).

    Our own PCG rather than ``lineax.CG``: lineax declares breakdown when
    |pᵀAp| < 100·n·ε·|γ|, which for float32 on a large grid (n·ε ≈ 1e-2) rejects the normal
    first steps of this Poisson operator. ``lax.custom_linear_solve`` gives the implicit
    derivatives (with respect to b and, through the operator, the soft mask).
    """
    support = [(m > 0).astype(m.dtype)]
    for _ in range(params.levels - 1):
        support.append(_coarsen_mask(support[-1]))
    b = m if rhs is None else m * rhs

    def matvec(u):
        return poisson_operator(m, u)

    def solve(mv, rhs):
        # The V-cycle sees the binary support of m: it only needs to approximate A⁻¹.
        return _pcg(mv, rhs, lambda r: _v_cycle(support, r, params), params.rtol,
                    params.max_steps)

    U, (steps, r) = jax.lax.custom_linear_solve(matvec, b, solve, symmetric=True,
                                                has_aux=True)
    result = jnp.where(steps < params.max_steps, RESULT_SUCCESS, RESULT_MAX_STEPS)
    return U, steps, r, result


def largest_bbox(masks: np.ndarray) -> tuple[int, int]:
    """Largest bounding box (rows, cols) of the masks in a stack (B, H, W); (1, 1) if empty."""
    masks = np.asarray(masks) > 0
    extent = [1, 1]
    for k, a in enumerate((masks.any(axis=2), masks.any(axis=1))):
        has = a.any(axis=1)
        if has.any():
            first = np.argmax(a[has], axis=1)
            last = a.shape[1] - 1 - np.argmax(a[has][:, ::-1], axis=1)
            extent[k] = int((last - first + 1).max())
    return extent[0], extent[1]


def window_shape(bbox_shape, levels: int) -> tuple[int, int]:
    """Bucketed crop (h, w) for a bounding box (rows, cols): each side a whole number of
    ``2**(levels−1)`` blocks, the count rounded up to four significant bits (1…16, 18, 20, …,
    32, 36, …: at most 7 % padding), so recordings compile for few sizes."""
    block = 2 ** (levels - 1)
    out = []
    for n in bbox_shape:
        k = max(1, -(-int(n) // block))
        step = 1 << max(0, k.bit_length() - 4)
        out.append(-(-k // step) * step * block)
    return out[0], out[1]


@functools.partial(jax.jit, static_argnames=("window",))
def solve_poisson(
    mask: Float[Array, "H W"],
    params: PoissonParams | None = None,
    window: tuple[int, int] | None = None,
    rhs: Float[Array, "H W"] | None = None,
) -> PoissonSolution:
    """Solve ΔU = −1 in the silhouette, U = 0 outside (module docstring).

    Parameters
    ----------
    mask : (H, W) bool or float in [0, 1]
        The silhouette (a soft mask is allowed: the solution is differentiable in it).
    params : PoissonParams (default: ``PoissonParams()``)
    window : (h, w), static
        Crop holding the whole mask (sides multiples of ``2**(levels−1)``); it is placed around
        the mask's bounding box inside the image. None: the whole image, padded.
    rhs : (H, W), optional
        Right-hand side f of −ΔU = f (default 1); it is multiplied by the mask.

    Returns
    -------
    PoissonSolution with U (H, W). An empty mask gives U = 0 and ``empty = True``.
    """
    params = PoissonParams() if params is None else params
    m = jnp.asarray(mask)
    m = m.astype(jnp.float32) if not jnp.issubdtype(m.dtype, jnp.floating) else m
    H, W = m.shape
    block = 2 ** (params.levels - 1)
    if window is None:
        window = (-(-H // block) * block, -(-W // block) * block)
    h, w = window
    # Pad so that a window anchored anywhere in the image fits, then slice at the bbox.
    ph, pw = max(h - H, 0), max(w - W, 0)
    mp = jnp.pad(m, ((0, ph), (0, pw)))
    rows, cols = jnp.any(m > 0, axis=1), jnp.any(m > 0, axis=0)
    r0, c0 = jnp.argmax(rows), jnp.argmax(cols)
    r0 = jnp.clip(r0, 0, mp.shape[0] - h)
    c0 = jnp.clip(c0, 0, mp.shape[1] - w)
    crop = jax.lax.dynamic_slice(mp, (r0, c0), (h, w))
    f = None
    if rhs is not None:
        f = jax.lax.dynamic_slice(jnp.pad(jnp.asarray(rhs, m.dtype), ((0, ph), (0, pw))),
                                  (r0, c0), (h, w))
    U, steps, res, result = _solve_window(crop, params, f)
    full = jax.lax.dynamic_update_slice(jnp.zeros_like(mp), U, (r0, c0))[:H, :W]
    empty = ~jnp.any(m > 0)
    return PoissonSolution(jnp.where(empty, 0.0, full), steps, jnp.where(empty, 0.0, res),
                           empty, result)


def solve_poisson_stack(masks, params: PoissonParams | None = None,
                        batch: str = "auto") -> PoissonSolution:
    """:func:`solve_poisson` over a stack (..., H, W) of masks (e.g. (V, T, H, W)).

    One window size for the whole stack, from the largest bounding box (bucketed), so the
    stack compiles once. ``batch``: ``"vmap"`` (all frames at once: best on a GPU), ``"map"``
    (``lax.map``, one frame after another inside one compiled program: best on a CPU, where a
    batched while-loop runs every frame for the slowest one's steps and leaves the caches), or
    ``"auto"`` (vmap on GPU/TPU, map on CPU). Fields of the result have the leading axes of
    ``masks``.
    """
    params = PoissonParams() if params is None else params
    masks = np.asarray(masks)
    if masks.ndim < 2:
        raise InputError(f"`masks` must have shape (..., H, W); got {masks.shape}.")
    if batch not in ("auto", "vmap", "map"):
        raise InputError(f"`batch` must be 'auto', 'vmap' or 'map'; got {batch!r}.")
    lead, (H, W) = masks.shape[:-2], masks.shape[-2:]
    flat = masks.reshape((-1, H, W))
    window = window_shape(largest_bbox(flat), params.levels)
    if batch == "auto":
        batch = "map" if jax.default_backend() == "cpu" else "vmap"
    sol = _solve_many(jnp.asarray(flat), params, window, batch)
    return jax.tree.map(lambda x: x.reshape(lead + x.shape[1:]), sol)


@functools.partial(jax.jit, static_argnames=("window", "batch"))
def _solve_many(flat, params, window, batch):
    def one(m):
        return solve_poisson(m, params, window)

    return jax.vmap(one)(flat) if batch == "vmap" else jax.lax.map(one, flat)
