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

Work happens on a crop. :func:`solve_poisson` takes the crop shape as a static parameter and
slices the window holding the mask with ``lax.dynamic_slice``. :func:`solve_poisson_stack`
does better for arms, which are long, thin, diagonal or bent (their bounding box is ~14× their
area): on the host it cuts each frame into bands of ``2**(levels−1)`` rows, each band only as
wide as the mask needs and shifted by at most one band width from the previous one
(:class:`BandPlan`), so a frame needs ~3× its area in cells. Every stencil, restriction and
prolongation then sees a grid whose rows are shifted by a per-row amount in {−s, 0, s}
(:class:`_Rows`); a plain rectangle is the case with no shifts. Frames are grouped into a few
bucketed layout shapes, and one compiled program solves them all and writes U straight into
the full frames.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from octojax.errors import InputError
from octojax.params import is_int


class PoissonParams(eqx.Module):
    """Parameters of the Poisson solve.

    rtol : CG stops when every pixel's residual is ≤ rtol · max|b| (b = 1 inside). For a binary
        mask this bounds the error: A⁻¹ ≥ 0 entrywise and A⁻¹·1 = U, so
        ``max|U − U*| ≤ max U* · max|r| ≤ rtol · max U*`` (before float32 rounding; measured
        errors are ~50× below the bound).
    max_steps : CG iteration cap.
    levels : multigrid levels (1 = plain Jacobi preconditioning); the crop sides and the bands
        of :func:`solve_poisson_stack` are multiples of ``2**(levels − 1)``. The coarsest level
        gets 4 sweeps per 8 cells of its shorter side, so large blobs keep a good coarse solve.
    smoothing : damped Jacobi sweeps before and after each coarse correction.
    omega : Jacobi damping.
    """

    rtol: float = 1e-4
    max_steps: int = eqx.field(static=True, default=200)
    levels: int = eqx.field(static=True, default=4)
    smoothing: int = eqx.field(static=True, default=1)
    omega: float = 0.8

    def __check_init__(self):
        for name in ("max_steps", "levels", "smoothing"):
            v = getattr(self, name)
            if not is_int(v) or v < 1:
                raise InputError(f"PoissonParams.{name} must be an integer ≥ 1; got {v!r}.")
        if self.levels > 12:
            raise InputError("PoissonParams.levels must be ≤ 12 (a frame's layout is at least "
                             "2**(levels − 1) cells on a side: 12 levels make it 2048 × 2048); "
                             f"got {self.levels}.")
        if not 0 < self.rtol < 1:
            raise InputError(f"PoissonParams.rtol must be in (0, 1); got {self.rtol!r}.")
        if not 0 < self.omega <= 1:
            raise InputError(f"PoissonParams.omega must be in (0, 1]; got {self.omega!r}.")


RESULT_SUCCESS = 0
RESULT_MAX_STEPS = 1
RESULT_NOT_FINITE = 2


class PoissonSolution(eqx.Module):
    """U (H, W) float: the solution, 0 outside the mask; steps: CG iterations; residual:
    CG's final max-norm residual relative to ``max(b)`` (its recurrence; in float32 the residual
    recomputed from U is limited by rounding, ≈ 1e-7 · 4 max U); empty: the mask had no pixel;
    result: ``RESULT_SUCCESS`` (0), ``RESULT_MAX_STEPS`` (1: CG stopped at ``max_steps``) or
    ``RESULT_NOT_FINITE`` (2: the residual is NaN or inf, e.g. from a NaN in a soft mask or
    right-hand side)."""

    U: Float[Array, "H W"]
    steps: Int[Array, ""]
    residual: Float[Array, ""]
    empty: Bool[Array, ""]
    result: Int[Array, ""]


# ------------------------------------------------------------------ operators on a grid
class _Rows(NamedTuple):
    """Row-to-row column shifts of a banded layout at one level (None fields: a rectangle).

    Row i of the array holds the image columns ``off_i + k``; ``δ_i = off_i − off_{i−1}`` is
    0 or ±``step``. ``up_pos``/``up_neg``: δ_i > 0 / < 0; ``dn_pos``/``dn_neg``: the same for
    δ_{i+1}; all (h, 1) bool.
    """

    step: int = 0
    up_pos: Array | None = None
    up_neg: Array | None = None
    dn_pos: Array | None = None
    dn_neg: Array | None = None


_RECT = _Rows()


def _views(a, rows: _Rows):
    """``at(di, dj)``: the array of values ``di`` rows and ``dj`` columns away from each cell of
    ``a`` (zero beyond the grid), all slices of one padded copy so that XLA fuses them into
    their consumer."""
    h, w = a.shape
    S = max(rows.step, 1) + 1
    p = jnp.pad(a, ((1, 1), (S, S)))

    def at(di, dj):
        return p[1 + di:1 + di + h, S + dj:S + dj + w]

    return at


def _vertical(at, di, dj, rows: _Rows):
    """The cell ``di`` = ±1 rows away at the same image column, then ``dj`` columns over.

    Row i holds image columns ``off_i + k``; with ``δ_i = off_i − off_{i−1}`` the cell above
    (i, k) is (i − 1, k + δ_i) and the one below is (i + 1, k − δ_{i+1})."""
    if rows.up_pos is None:
        return at(di, dj)
    s = rows.step if di < 0 else -rows.step
    pos, neg = (rows.up_pos, rows.up_neg) if di < 0 else (rows.dn_pos, rows.dn_neg)
    return jnp.where(pos, at(di, dj + s), jnp.where(neg, at(di, dj - s), at(di, dj)))


def _neighbour_sum(u, rows: _Rows = _RECT):
    at = _views(u, rows)
    return at(0, -1) + at(0, 1) + _vertical(at, -1, 0, rows) + _vertical(at, 1, 0, rows)


def poisson_operator(m, u, scale=1.0, rows: _Rows = _RECT):
    """``A(m) u`` with ``A = M L M / scale + I − M²`` (module docstring); m, u (h, w)."""
    mu = m * u
    return m * (4.0 * mu - _neighbour_sum(mu, rows)) / scale + (1.0 - m * m) * u


def _row_neighbour(y, rows: _Rows, di, start, width):
    """Columns ``start … start + width − 1`` of the row ``di`` = ±1 away, at the same image
    columns (:func:`_vertical`), zero beyond the grid."""
    h = y.shape[0]
    s = rows.step
    S = s + 1
    p = jnp.pad(y, ((1, 1), (S, S)))

    def at(d):
        c0 = S + start + d
        return p[1 + di:1 + di + h, c0:c0 + width]

    if rows.up_pos is None:
        return at(0)
    if di < 0:
        return jnp.where(rows.up_pos, at(s), jnp.where(rows.up_neg, at(-s), at(0)))
    return jnp.where(rows.dn_pos, at(-s), jnp.where(rows.dn_neg, at(s), at(0)))


def _prolong(c, shape, rows: _Rows = _RECT):
    """Cell-centred bilinear prolongation (h/2, w/2) → (h, w), zero beyond the grid; ``rows``
    describes the coarse grid. Fine child (a, b) of a coarse cell takes 9/16 of it, 3/16 of its
    vertical and horizontal neighbours on the child's side and 1/16 of the diagonal one,
    computed separably: y_b = 3 c + (horizontal neighbour), child = (3 y_b + (vertical
    neighbour of y_b)) / 16, with y_b one column wider on each side so that the diagonal
    neighbour across a band edge is exact."""
    w = c.shape[1]
    cp = jnp.pad(c, ((0, 0), (2, 2)))
    ys = [3 * cp[:, 1:w + 3] + cp[:, 1 + dj:w + 3 + dj] for dj in (-1, 1)]  # columns −1 … w
    out = [[(3 * y[:, 1:w + 1] + _row_neighbour(y, rows, di, 1, w)) / 16 for y in ys]
           for di in (-1, 1)]
    # Interleave: fine (2i + a, 2j + b) takes the (a, b) child, a/b = 0 ↔ offset −1. One
    # (h, 2, w, 2) stack: XLA:CPU turns nested (h, 2w) interleaves into a slow concatenate.
    return jnp.stack([jnp.stack(out[0], axis=-1), jnp.stack(out[1], axis=-1)],
                     axis=1).reshape(shape)


def _restrict(f, rows: _Rows = _RECT):
    """Pᵀ of :func:`_prolong` (``rows``: the coarse grid), written out step by step in reverse
    (about 2× faster on a CPU than ``jax.linear_transpose`` of the prolongation): the
    transpose of "the row above" is "the row below" with the same band shifts. Every child
    view is a strided slice of one padded copy of f, so XLA reads f in place."""
    hc, w = f.shape[0] // 2, f.shape[1] // 2
    s = rows.step
    S = s + 2
    fp = jnp.pad(f, ((2, 2), (2 * S, 2 * S)))

    def child(a, b, di, start):
        """Child (a, b) of coarse rows I + di, coarse columns start … start + w + 1."""
        r0, c0 = 2 + 2 * di + a, 2 * (S + start) + b
        return fp[r0:r0 + 2 * hc:2, c0:c0 + 2 * (w + 2):2]

    def neighbour(a, b, di):
        if rows.up_pos is None:
            return child(a, b, di, -1)
        pos, neg, d = ((rows.up_pos, rows.up_neg, s) if di < 0
                       else (rows.dn_pos, rows.dn_neg, -s))
        return jnp.where(pos, child(a, b, di, -1 + d),
                         jnp.where(neg, child(a, b, di, -1 - d), child(a, b, di, -1)))

    total = 0.0
    for b, dj in ((0, -1), (1, 1)):
        # ȳ_b (columns −1 … w): the transpose of child = (3 y_b + row neighbour of y_b) / 16.
        yb = sum(3 * child(a, b, 0, -1) + neighbour(a, b, -di) for a, di in ((0, -1), (1, 1)))
        total = total + 3 * yb[:, 1:w + 1] + yb[:, 1 - dj:w + 1 - dj]
    return total / 16


def _coarsen_mask(m):
    """The coarse support: a coarse cell is inside when at least 3 of its 4 children are.
    *(Ours: "any child inside" puts the coarse Dirichlet boundary up to a fine cell outside the
    true one, so on thin arms the coarse correction overshoots; "3 of 4" keeps it inside and
    takes ~25 % fewer CG steps on the synthetic arms — 12.8 → 9.4 on the benchmark masks. A
    strip too thin for any coarse cell is left to the smoother, which resolves it alone.)*"""
    h, w = m.shape
    return (jnp.sum(m.reshape(h // 2, 2, w // 2, 2), axis=(1, 3)) >= 3).astype(m.dtype)


def _v_cycle(masks, rows, r, params: PoissonParams, level=0):
    """One V-cycle for A_level e = r (zero initial guess): a symmetric positive operator.
    ``rows[level]`` describes the grid of ``masks[level]``."""
    m, rw = masks[level], rows[level]
    scale = 4.0**level  # rediscretised −Δ with spacing 2^level, in units of the fine level
    w = params.omega / (m * 4.0 / scale + (1.0 - m))  # damped inverse diagonal (binary m)

    def sweep(e):
        return e + w * (r - poisson_operator(m, e, scale, rw))

    if level == len(masks) - 1:
        e = w * r  # the first sweep from e = 0 needs no stencil
        sweeps = params.smoothing * 4 * max(1, -(-min(r.shape) // 8)) - 1
        return jax.lax.fori_loop(0, sweeps, lambda _, e: sweep(e), e)
    e = w * r
    for _ in range(params.smoothing - 1):
        e = sweep(e)
    res = r - poisson_operator(m, e, scale, rw)
    rc = _restrict(res * m, rows[level + 1])  # full weighting: the adjoint of prolongation
    ec = _v_cycle(masks, rows, 0.25 * rc * masks[level + 1], params, level + 1)
    e = e + m * _prolong(ec, r.shape, rows[level + 1])
    for _ in range(params.smoothing):
        e = sweep(e)
    return e


# ----------------------------------------------------------------------------- solving
def _pcg(matvec, b, precond, rtol, max_steps):
    """Preconditioned conjugate gradients; stops when max|r| ≤ rtol · max|b| (or max_steps).

    Returns (x, (steps, max|r| / max|b|)).
    """
    def dot(a, c):
        return jnp.sum(a * c)

    scale = jnp.maximum(jnp.max(jnp.abs(b)), jnp.finfo(b.dtype).tiny)
    zero = jnp.zeros_like(b)

    def cond(state):
        _, r, _, _, step = state
        return (jnp.max(jnp.abs(r)) > rtol * scale) & (step < max_steps)

    def body(state):
        # The preconditioner opens the step (p = 0 at step 0), so the program holds one
        # V-cycle and one operator, not a second copy of each for the initial residual.
        x, r, p, gamma_old, step = state
        z = precond(r)
        gamma = dot(r, z)
        beta = jnp.where(step > 0, gamma / jnp.where(gamma_old > 0, gamma_old, 1.0), 0.0)
        p = z + beta * p
        q = matvec(p)
        pq = dot(p, q)
        alpha = gamma / jnp.where(pq > 0, pq, 1.0)
        return x + alpha * p, r - alpha * q, p, gamma, step + 1

    one = jnp.ones((), b.dtype)
    x, r, _, _, steps = jax.lax.while_loop(cond, body, (zero, b, zero, one, jnp.asarray(0)))
    return x, (steps, jnp.max(jnp.abs(r)) / scale)


def _solve_window(m, params: PoissonParams, rhs=None, band_shifts=None, band=1):
    """Solve on one (h, w) window, sides multiples of 2**(levels − 1).

    ``band_shifts`` (h // band,) int, optional: the window is a banded layout (see
    :class:`BandPlan`) whose band k starts ``band_shifts[k] · band`` image columns right of
    band k − 1 (shifts in {−1, 0, 1}); None: a plain rectangle.

    Our own PCG rather than ``lineax.CG``: lineax declares breakdown when
    |pᵀAp| < 100·n·ε·|γ|, which for float32 on a large grid (n·ε ≈ 1e-2) rejects the normal
    first steps of this Poisson operator. ``lax.custom_linear_solve`` gives the implicit
    derivatives (with respect to b and, through the operator, the soft mask).
    """
    support = [(m > 0).astype(m.dtype)]
    for _ in range(params.levels - 1):
        support.append(_coarsen_mask(support[-1]))
    rows = [_level_rows(band_shifts, band, lv) for lv in range(params.levels)]
    b = m if rhs is None else m * rhs

    def matvec(u):
        return poisson_operator(m, u, 1.0, rows[0])

    def solve(mv, rhs):
        # The V-cycle sees the binary support of m: it only needs to approximate A⁻¹.
        return _pcg(mv, rhs, lambda r: _v_cycle(support, rows, r, params), params.rtol,
                    params.max_steps)

    U, (steps, r) = jax.lax.custom_linear_solve(matvec, b, solve, symmetric=True,
                                                has_aux=True)
    result = jnp.where(jnp.isfinite(r),
                       jnp.where(steps < params.max_steps, RESULT_SUCCESS, RESULT_MAX_STEPS),
                       RESULT_NOT_FINITE)
    return U, steps, r, result


def _level_rows(band_shifts, band, level) -> _Rows:
    """The :class:`_Rows` of level ``level`` of a banded layout (bands of ``band`` fine rows,
    ``band >> level`` rows there, shifted by ``band >> level`` cells); a rectangle if None."""
    if band_shifts is None:
        return _RECT
    height = band >> level
    nb = band_shifts.shape[0]
    d = band_shifts.astype(jnp.int32)[:, None]
    delta = jnp.concatenate([d, jnp.zeros((nb, height - 1), jnp.int32)], axis=1).reshape(-1, 1)
    below = jnp.pad(delta[1:], ((0, 1), (0, 0)))
    return _Rows(height, delta > 0, delta < 0, below > 0, below < 0)


# ------------------------------------------------------------------ banded layouts (host)
class BandPlan(NamedTuple):
    """Where a banded layout sits in its frame (one frame, host numpy).

    The frame (transposed first when ``flip``) is cut into bands of ``band`` rows from row
    ``row0``; band k holds image columns ``offsets[k] … offsets[k] + width − 1``, with
    ``offsets`` multiples of ``band`` that change by at most ``band`` from one band to the next
    (so neighbours across a band edge are a fixed shift apart, and the 2×2 coarsening of
    every multigrid level stays aligned). An arm lying along the rows needs far fewer cells
    than its bounding box when it is diagonal or curved.
    """

    flip: bool
    row0: int
    offsets: np.ndarray  # (nbands,) int
    width: int


def _band_plan_oriented(m: np.ndarray, band: int) -> BandPlan | None:
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return None
    H = m.shape[0]
    cols = np.flatnonzero(m.any(axis=0))
    c0, W = int(cols[0]), int(cols[-1]) + 1 - int(cols[0])  # work on the columns in use
    nb = -(-(int(rows[-1]) + 1 - int(rows[0])) // band)
    # Start early enough that the bands end inside the frame padded to whole bands.
    r0 = min(int(rows[0]), -(-H // band) * band - nb * band)
    sub = np.zeros((nb * band, W), bool)
    sub[: min(nb * band, H - r0)] = m[r0:r0 + nb * band, c0:c0 + W]
    occ = sub.reshape(nb, band, W).any(axis=1)
    has = occ.any(axis=1)
    big = 1 << 30
    lo = np.where(has, c0 + occ.argmax(axis=1), big)
    hi = np.where(has, c0 + W - occ[:, ::-1].argmax(axis=1), -big)
    span = int((hi - lo)[has].max())

    k = np.arange(nb)

    def fit(w):
        """Offsets n (in bands) with n·band ≤ lo, n·band + w ≥ hi, |Δn| ≤ 1, or None."""
        lower = -((w - hi) // band)  # ceil((hi − w) / band)
        upper = lo // band
        # Bounds on n_k given bands 0…k: L_k = max_j (lower_j − (k − j)), U_k likewise.
        L = np.maximum.accumulate(lower + k) - k
        U = np.minimum.accumulate(upper - k) + k
        if np.any(L > U):
            return None
        n = np.empty(nb, np.int64)
        n[-1] = min(max(0, L[-1]), U[-1])
        for j in range(nb - 2, -1, -1):  # back: stay within 1 of the next band's offset
            n[j] = min(max(n[j + 1], L[j]), U[j])
        return n

    w = -(-span // band) * band
    while (n := fit(w)) is None:  # terminates: w ≥ c0 + W + band fits with all n = 0
        w += band
    return BandPlan(False, r0, n * band, w)


def _bucket(n: int) -> int:
    """n rounded up to four significant bits (1…16, 18, 20, …, 32, 36, …)."""
    step = 1 << max(0, int(n).bit_length() - 4)
    return -(-int(n) // step) * step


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
    mask : (H, W) bool, integer (nonzero is inside) or float in [0, 1]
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
    # bool or integer (e.g. 0/255): nonzero is inside
    m = (m != 0).astype(jnp.float32) if not jnp.issubdtype(m.dtype, jnp.floating) else m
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
                        batch: str = "auto", max_groups: int = 3) -> PoissonSolution:
    """:func:`solve_poisson` over a stack (..., H, W) of masks (e.g. (V, T, H, W)).

    On the host, each frame's mask is cut into a banded layout (:class:`BandPlan`: bands of
    ``2**(levels−1)`` rows, each only as wide as the mask needs, the frame transposed when that
    is smaller): a diagonal or bent arm needs a few times fewer cells than its bounding box.
    Only these layouts travel to the device. Frames are grouped by layout shape, transposed
    or not (at most ``max_groups`` shapes, bucketed, merged where that costs the fewest cells;
    each shape is one copy of the solver in the program, ~2.5 s of compiling on a CPU);
    everything runs as one compiled program, which writes each band of the solution straight
    into the full-frame U. ``batch``: ``"vmap"`` (the frames of a group at once: best
    on a GPU), ``"map"`` (``lax.map``, one frame after another: best on a CPU, where a batched
    while-loop runs every frame for the slowest one's steps and leaves the caches), or
    ``"auto"`` (vmap on GPU/TPU, map on CPU). Fields of the result have the leading axes of
    ``masks``; U is full-frame (..., H, W).
    """
    params = PoissonParams() if params is None else params
    masks = np.asarray(masks)
    if masks.ndim < 2:
        raise InputError(f"`masks` must have shape (..., H, W); got {masks.shape}.")
    if np.issubdtype(masks.dtype, np.integer):
        masks = masks != 0  # e.g. 0/255 images: nonzero is inside
    elif np.issubdtype(masks.dtype, np.floating) and not np.all((masks >= 0) & (masks <= 1)):
        raise InputError("float `masks` must lie in [0, 1] with no NaN (bool or integer masks: "
                         "nonzero is inside).")
    if batch not in ("auto", "vmap", "map"):
        raise InputError(f"`batch` must be 'auto', 'vmap' or 'map'; got {batch!r}.")
    if max_groups < 1:
        raise InputError(f"`max_groups` must be ≥ 1; got {max_groups}.")
    lead, (H, W) = masks.shape[:-2], masks.shape[-2:]
    flat = masks.reshape((-1, H, W))
    dtype = flat.dtype if np.issubdtype(flat.dtype, np.floating) else np.float32
    band = 2 ** (params.levels - 1)
    groups = _group_plans(flat, band, max_groups)
    # Output frame padded to whole bands (and at least one layout wide) so that every band
    # lies inside it: dynamic_update_slice would move a block that sticks out.
    Hp, Wp = -(-H // band) * band, -(-W // band) * band
    # per group, which orientations it holds (static: a group of both traces both ways of
    # writing its bands, so the frame must fit a layout's width either way)
    kinds = tuple({(False,): 0, (True,): 1}.get(tuple({f for _, f, _ in items}), 2)
                  for _, _, items in groups)  # 0: plain, 1: transposed, 2: both
    for (_, width, _), kind in zip(groups, kinds, strict=True):
        Hp, Wp = (max(Hp, width) if kind else Hp), (Wp if kind == 1 else max(Wp, width))
    arrays = []
    for nb, width, items in groups:
        n = len(items)
        layouts = np.zeros((n, nb * band, width), dtype)
        shifts = np.zeros((n, nb), np.int32)
        offsets = np.zeros((n, nb), np.int32)
        row0, nbands, index = (np.zeros(n, np.int32) for _ in range(3))
        flips = np.zeros(n, bool)
        cols = np.arange(width)
        for g, (f, flip, plan) in enumerate(items):
            mo = flat[f].T if flip else flat[f]
            limit = (Hp if flip else Wp) - width
            k = len(plan.offsets)
            off = np.clip(plan.offsets, 0, limit)  # still covers the mask (multiples of band)
            off = np.concatenate([off, np.full(nb - k, off[-1])])
            rr = plan.row0 + np.arange(nb * band)
            cc = np.repeat(off, band)[:, None] + cols
            ok = (rr < mo.shape[0])[:, None] & (cc < mo.shape[1])
            layouts[g] = np.where(ok, mo[np.minimum(rr, mo.shape[0] - 1)[:, None],
                                         np.minimum(cc, mo.shape[1] - 1)], 0)
            shifts[g, 1:] = np.diff(off) // band
            offsets[g], row0[g], nbands[g], index[g], flips[g] = off, plan.row0, k, f, flip
        arrays.append((layouts, shifts, offsets, row0, nbands, index, flips))
    if batch == "auto":
        batch = "map" if jax.default_backend() == "cpu" else "vmap"
    arrays = jax.device_put(tuple(arrays))  # one transfer call (jnp.asarray each is slower)
    sol = _solve_groups(arrays, kinds, params, (len(flat), H, W, Hp, Wp), batch)
    return jax.tree.map(lambda x: x.reshape(lead + x.shape[1:]), sol)


def _group_plans(flat, band, max_groups):
    """[(nbands, width, [(frame, flip, BandPlan), …]), …]: each non-empty frame in its
    cheaper orientation (``flip``: transposed), frames merged into at most ``max_groups``
    bucketed layout shapes, greedily where the merge adds the fewest cells. A transposed
    frame's layout is laid out like any other, so one group holds both orientations."""
    keyed = {}
    for f, m in enumerate(flat):
        m = m if m.dtype == bool else m > 0
        options = []
        for flip, mo in ((False, m), (True, m.T)):
            plan = _band_plan_oriented(mo, band)
            if plan is not None:
                nb, wb = _bucket(len(plan.offsets)), _bucket(plan.width // band)
                options.append((nb * wb, flip, nb, wb * band, plan))
        if options:
            _, flip, nb, width, plan = min(options, key=lambda o: (o[0], o[1]))
            keyed.setdefault((nb, width), []).append((f, flip, plan))
    groups = [[*key, items] for key, items in keyed.items()]

    def cells(g):
        return g[0] * g[1] * len(g[2])

    while len(groups) > max_groups:
        best = None
        for a in range(len(groups)):
            for b in range(a + 1, len(groups)):
                ga, gb = groups[a], groups[b]
                merged = [max(ga[0], gb[0]), max(ga[1], gb[1]), ga[2] + gb[2]]
                extra = cells(merged) - cells(ga) - cells(gb)
                if best is None or extra < best[0]:
                    best = (extra, ga, gb, merged)
        _, ga, gb, merged = best
        groups = [g for g in groups if g is not ga and g is not gb] + [merged]
    return [tuple(g) for g in groups]


@functools.partial(jax.jit, static_argnames=("kinds", "shape", "batch"))
def _solve_groups(groups, kinds, params, shape, batch):
    N, H, W, Hp, Wp = shape
    dtype = groups[0][0].dtype if groups else jnp.float32
    out = jnp.zeros((N, Hp, Wp), dtype)
    steps = jnp.zeros(N, jnp.int32)
    residual = jnp.zeros(N, dtype)
    result = jnp.zeros(N, jnp.int32)
    for (layouts, shifts, offsets, row0, nbands, index, flips), kind in zip(groups, kinds,
                                                                             strict=True):
        nb = shifts.shape[1]
        band = layouts.shape[1] // nb

        def one(args, band=band):
            m, s = args
            U, st, res, rs = _solve_window(m, params, band_shifts=s, band=band)
            return U, st, res, rs

        args = (layouts, shifts)
        U, st, res, rs = jax.vmap(one)(args) if batch == "vmap" else jax.lax.map(one, args)
        steps = steps.at[index].set(st.astype(jnp.int32))
        residual = residual.at[index].set(res.astype(dtype))
        result = result.at[index].set(rs.astype(jnp.int32))

        def place(i, out, U=U, offsets=offsets, row0=row0, nbands=nbands, index=index,
                  band=band, flips=flips, kind=kind):
            def one_band(k, out):
                block = jax.lax.dynamic_slice_in_dim(U[i], k * band, band, axis=0)
                r, c = row0[i] + k * band, offsets[i, k]

                def transposed(o):
                    return jax.lax.dynamic_update_slice(o, block.T[None], (index[i], c, r))

                def plain(o):
                    return jax.lax.dynamic_update_slice(o, block[None], (index[i], r, c))

                if kind == 2:
                    return jax.lax.cond(flips[i], transposed, plain, out)
                return transposed(out) if kind == 1 else plain(out)

            return jax.lax.fori_loop(0, nbands[i], one_band, out)

        out = jax.lax.fori_loop(0, index.shape[0], place, out)
    empty = jnp.ones(N, bool)
    for (_, _, _, _, _, index, _) in groups:
        empty = empty.at[index].set(False)
    return PoissonSolution(out[:, :H, :W], steps, residual, empty, result)
