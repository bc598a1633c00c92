"""The SWA segment pyramid of a video volume (paper §3.1) and silhouettes from clicks.

:func:`build_pyramid` coarsens the finest graph level after level (host loop, each level's
work jitted on arrays padded to powers of two) until the graph stops shrinking. Per level it
keeps the interpolation P (as padded rows), the plain Galerkin graph (volumes, features,
couplings, internal couplings) and the saliency Γ of every aggregate.

Labels are hard and top-down, as the method has them: the memberships of the nodes of each
level in the aggregates of level s come down the pyramid from them — M_{s−1} = sharpen(Ps),
M_r = sharpen(P_{r+1} M_{r+1}) (entries below d1 = 0.15 → 0, above 1 − d1 → 1, rows
renormalised) — and a voxel's label is its strongest membership in P1 M1. Only level 1 has as
many rows as a large fraction of the voxels; the voxels' own rows are one product, of which
each row's strongest entry is kept. Level 0's labels are the voxels themselves.
"""

from __future__ import annotations

import ctypes
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from scipy import ndimage, sparse

from octojax.errors import InputError
from octojax.params import is_int
from octojax.segment.coarsen import (
    GALERKIN_METHODS,
    Interpolation,
    bucket,
    coarse_graph,
    galerkin_method,
    galerkin_sums,
    host_operands,
    interpolation,
    interpolation_matrix,
    saliency,
    scipy_sums,
    seed_counts,
    select_seeds,
)
from octojax.segment.graph import Graph, voxel_graph
from octojax.segment.host import host_threads, in_blocks, stacked

RANGE_SLACK = 1e-6  # intensities this far outside [0, 1] pass (float rounding)
_FINE_NODES = 1 << 20
"""Levels of more aggregates than this pad their node count in fine buckets (≤ 25 %), the
others to a power of two (small levels of different videos then share their shapes, and
compile once). The Galerkin table's size (``galerkin = "table"``) follows the padded
count, so a finer padding can give a level a smaller table, whose sums run in another
order (the same to rounding); scipy's product does not depend on it."""


@dataclass(frozen=True)
class SWAParams:
    """alpha : intensity coupling exp(−alpha |ΔI|) on the finest graph (≈ 10);
    beta : the seed rule's strength (≈ 0.2); alpha_intensity : re-weighting of coarse
    couplings by mean-intensity difference (≈ 20); alpha_std, std_from : re-weighting by
    the difference of the intensity's standard deviation inside the aggregates, from level
    ``std_from`` on (§3.1's variance feature; 0: off — on the benchmark clips it did not
    help, README); sparsify : drop weak interpolation weights; drop : drop coarse couplings
    weaker than this share of the strongest at both their ends; min_shrink : stop when a
    level keeps more than this share of the nodes (or all of them); max_levels : at most
    this many levels above the voxels; galerkin : how Pᵀ W P is summed — ``"scipy"``
    (scipy's sparse products on the host, threaded), ``"table"`` (a jitted hash table, any
    device) or ``"auto"`` (scipy when the graph lives on a CPU: 2–3× faster there; the
    table elsewhere), the same to rounding (:func:`~octojax.segment.coarsen.galerkin_sums`)."""

    alpha: float = 10.0
    beta: float = 0.2
    alpha_intensity: float = 20.0
    alpha_std: float = 0.0
    std_from: int = 1
    sparsify: bool = True
    drop: float = 0.05
    min_shrink: float = 0.9
    max_levels: int = 30
    galerkin: str = "auto"

    def __post_init__(self):
        def check(name, ok, valid):
            try:
                good = bool(ok(getattr(self, name)))
            except TypeError:  # e.g. a string for a number
                good = False
            if not good:
                raise InputError(f"SWA `{name}` must be {valid}; got {getattr(self, name)!r}.")

        # alpha = 0 would make every finest coupling 1: the graph would not see the image
        check("alpha", lambda v: 0 < v < math.inf, "finite and > 0")
        check("beta", lambda v: 0 < v < 1, "in (0, 1)")
        for name in ("alpha_intensity", "alpha_std"):
            check(name, lambda v: 0 <= v < math.inf, "finite and ≥ 0 (0: off)")
        for name in ("std_from", "max_levels"):
            check(name, lambda v: is_int(v) and v >= 1, "an integer ≥ 1")
        check("drop", lambda v: 0 <= v < 1, "in [0, 1)")
        check("min_shrink", lambda v: 0 < v <= 1, "in (0, 1]")
        check("sparsify", lambda v: isinstance(v, bool | np.bool_), "True or False")
        if self.galerkin not in GALERKIN_METHODS:
            raise InputError(f"SWA `galerkin` must be one of {GALERKIN_METHODS}; got "
                             f"{self.galerkin!r}.")


@dataclass
class Level:
    """One level s ≥ 1: the interpolation P from level s − 1, a sparse (N_{s−1}, N_s) matrix
    on the host (the levels' padded sizes; padding rows empty; the voxels' memberships come
    down through them, sharpened: :func:`level_labels`); the real node count; per
    aggregate (padded to the level's size) its saliency Γ (padded entries +inf) and volume.
    Kept only when asked, for checks: ``interpolation``, P as the padded rows the kernels
    use; ``graph``, the coarse graph (couplings re-weighted and sparsified, as the next
    level coarsens it); and ``coarsened``, the graph of level s − 1 the seeds were chosen
    on."""

    P: sparse.csr_array
    n: int
    gamma: np.ndarray
    volume: np.ndarray
    interpolation: Interpolation | None = None
    graph: Graph | None = None
    coarsened: Graph | None = None


@dataclass
class Pyramid:
    """The levels above the voxels of a (T, H, W) ``volume`` (kept, for pictures)."""

    shape: tuple[int, int, int]
    levels: list[Level] = field(default_factory=list)
    volume: np.ndarray | None = None

    @property
    def n_levels(self) -> int:
        """Levels above the voxels."""
        return len(self.levels)


def build_pyramid(volume, params: SWAParams | None = None, keep_graphs: bool = False,
                  progress=None) -> Pyramid:
    """The SWA pyramid of a (T, H, W) volume of intensities in [0, 1]."""
    params = SWAParams() if params is None else params
    if not isinstance(params, SWAParams):
        raise InputError(f"build_pyramid's `params` must be SWAParams (the coarsening's); got "
                         f"{type(params).__name__} (a SegmentationParams holds them as .swa).")
    volume = jnp.asarray(check_intensities(volume, "volume"))
    g = voxel_graph(volume, params.alpha)
    n = g.n_nodes
    pyr = Pyramid(tuple(volume.shape), volume=np.asarray(volume))
    for s in range(1, params.max_levels + 1):
        seeds = select_seeds(g, params.beta)
        nc, capacity = seed_counts(g, seeds)
        _release_freed_memory()
        if nc <= 1 or nc > params.min_shrink * n or nc >= n:  # nc = n: every node a seed
            break
        # P's row capacity in fine buckets (≤ 25 % padding; 12, not 16, at levels 2–3 of a
        # 20×480×640 video)
        P = interpolation(g, seeds, bucket(capacity, 8, fine=True), params.sparsify)
        if not keep_graphs:  # the re-weighted couplings chose the seeds and P: not needed now
            g = eqx.tree_at(lambda t: t.weight, g, jnp.zeros((0,), g.weight.dtype))
        n_coarse = bucket(nc, 1 << 10, fine=nc > _FINE_NODES)
        # the padded rows are not kept (their memory bounds the next level's peak): P goes
        # to the host as a sparse matrix of its nonzero entries (scipy's Galerkin product
        # uses it too), and P and the fine graph are freed before the coarse graph is made
        # — before scipy's product, whose operands are on the host
        host_P = interpolation_matrix(P, n_coarse)
        checks = {"interpolation": P, "coarsened": g} if keep_graphs else {}
        if galerkin_method(params.galerkin, g) == "scipy":
            ops = host_operands(g, P, n_coarse, host_P)
            P = g = None
            _release_freed_memory()
            sums = scipy_sums(ops)
            del ops
        else:
            sums = galerkin_sums(g, P, n_coarse, method="table")
            P = g = None
        _release_freed_memory()
        coarse, cut = coarse_graph(sums, params.alpha_intensity, params.drop,
                                   params.alpha_std if s >= params.std_from else 0.0)
        del sums
        pyr.levels.append(Level(host_P, nc, np.asarray(saliency(coarse, cut)),
                                np.asarray(coarse.volume), **checks,
                                graph=coarse if keep_graphs else None))
        if progress is not None:
            progress("SWA levels", s, params.max_levels)
        # ``g`` is now the only reference to the level's graph (the next level frees it)
        g, n, coarse, cut = coarse, nc, None, None
    return pyr


def check_intensities(volume, name: str) -> np.ndarray:
    """``volume`` as a (T, H, W) float array of finite intensities in [0, 1] (floats narrower
    than 32 bits — float16, bfloat16 — as float32), or an InputError naming ``name``."""
    try:
        volume = np.asarray(volume)
    except ValueError:  # a list of frames of different sizes
        raise InputError(f"`{name}` must be one (T, H, W) array; got frames of different "
                         "sizes.") from None
    if volume.ndim != 3 or min(volume.shape) < 1:
        raise InputError(f"`{name}` must have shape (T, H, W) with T, H, W ≥ 1; got "
                         f"{volume.shape}.")
    if not jnp.issubdtype(volume.dtype, jnp.floating):  # numpy's misses ml_dtypes' bfloat16
        raise InputError(f"`{name}` must hold float intensities in [0, 1]; got dtype "
                         f"{volume.dtype} (for 8-bit frames, give {name} / 255).")
    lo, hi = float(np.min(volume)), float(np.max(volume))
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InputError(f"`{name}` holds NaN or inf; give intensities in [0, 1] (frames "
                         "that could not be read must be left out or filled).")
    if lo < -RANGE_SLACK or hi > 1 + RANGE_SLACK:
        raise InputError(f"`{name}` must hold intensities in [0, 1]; its values span "
                         f"[{lo:.4g}, {hi:.4g}] (rescale, e.g. (v − min) / (max − min), or "
                         "clip).")
    return volume.astype(np.float32) if volume.dtype.itemsize < 4 else volume


def _release_freed_memory() -> None:
    """Give the memory freed since the last call back to the system (glibc's
    ``malloc_trim``; elsewhere nothing). The allocator keeps freed blocks below its mmap
    threshold (up to 32 MiB) in the heap, where the next level's large arrays cannot use
    them: on a 20 × 480 × 640 video they held 0.4 GiB at level 2's peak."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


try:
    _MALLOC_TRIM = ctypes.CDLL(None).malloc_trim
except (AttributeError, OSError):  # not glibc
    _MALLOC_TRIM = None


SHARPEN = 0.15
"""d1, the memberships' sharpening between levels (ALGORITHMS.md §3.1)."""


def _sharpened(M: sparse.csr_array, d1: float) -> sparse.csr_array:
    """Rows of memberships (summing to 1) sharpened: entries below d1 → 0 (a row keeps its
    largest), rows renormalised to sum 1 — which takes an entry above 1 − d1 to 1, the others
    being below d1. Empty rows stay empty."""
    counts = np.diff(M.indptr)
    full = counts > 0
    top = np.zeros(len(counts), M.data.dtype)
    top[full] = np.maximum.reduceat(M.data, M.indptr[:-1][full])
    keep = M.data >= np.repeat(np.minimum(top, d1), counts)
    data, indices = M.data[keep], M.indices[keep]
    indptr = np.concatenate([[0], np.cumsum(keep, dtype=M.indptr.dtype)])[M.indptr]
    kept = np.diff(indptr)
    total = np.ones(len(counts), data.dtype)
    total[full] = np.add.reduceat(data, indptr[:-1][full])
    return sparse.csr_array((data / np.repeat(total, kept), indices, indptr), shape=M.shape)


def _strongest(M: sparse.csr_array) -> np.ndarray:
    """Each (nonempty) row's column of its largest entry, the lowest column of equals."""
    counts = np.diff(M.indptr)
    top = np.maximum.reduceat(M.data, M.indptr[:-1])
    return np.minimum.reduceat(np.where(M.data == np.repeat(top, counts), M.indices,
                                        M.shape[1]), M.indptr[:-1]).astype(np.int32)


def _scattered(M: sparse.csr_array, rows: np.ndarray, n: int) -> sparse.csr_array:
    """M's rows placed at ``rows`` (increasing) of an (n, ·) matrix, the other rows empty."""
    counts = np.zeros(n, np.int64)
    counts[rows] = np.diff(M.indptr)
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(M.indptr.dtype)
    return sparse.csr_array((M.data, M.indices, indptr), shape=(n, M.shape[1]))


def _restricted(pyramid: Pyramid, voxels) -> tuple[list, list]:
    """The rows that ``voxels`` (flat indices) reach at each level below the top, and each
    level's P restricted to them: ``(Ps, reach)`` with ``Ps[r] = P_{r+1}[reach[r]]``, made
    once for every level's labels (:func:`level_labels`)."""
    reach = [np.asarray(voxels, np.int64).ravel()]
    for lv in pyramid.levels[:-1]:
        reach.append(np.unique(lv.P[reach[-1]].indices))
    return [lv.P[rows] for lv, rows in zip(pyramid.levels, reach[:pyramid.n_levels],
                                           strict=True)], reach


def _top_down(pyramid: Pyramid, level: int, sub, d1: float,
              pool: ThreadPoolExecutor, threads: int) -> np.ndarray:
    """Hard labels (n,) int32 at ``level`` ≥ 1 of every voxel (``sub`` None) or of the voxels
    ``sub = _restricted(pyramid, voxels)`` holds: M_{s−1} = sharpen(P_s), M_r =
    sharpen(P_{r+1} M_{r+1}) for r = s − 2 … 1, and a voxel's label is the strongest entry of
    its row of P_1 M_1 (sharpening keeps a row's strongest entry, so the last one is not
    needed). For some voxels only the rows of the nodes they reach are multiplied, at their
    places in each level (the same sums)."""
    T, H, W = pyramid.shape
    if sub is None:
        Ps, reach = [lv.P for lv in pyramid.levels[:level]], None
        Ps[0] = Ps[0][:T * H * W]
    else:
        Ps, reach = sub[0][:level], sub[1]
    M = None  # level r + 1's memberships (None: level s's own, the identity)
    for r in range(level - 1, 0, -1):
        parts = in_blocks(lambda B, M=M: _sharpened(B if M is None else B @ M, d1), Ps[r],
                          pool, threads)
        M = stacked(parts)
        if reach is not None:
            M = _scattered(M, reach[r], pyramid.levels[r].P.shape[0])
    return np.concatenate(in_blocks(lambda B: _strongest(B if M is None else B @ M),
                                    Ps[0], pool, threads))


def level_labels(pyramid: Pyramid, voxels=None, d1: float = SHARPEN):
    """Yield, for levels s = 1 … n, the hard labels (n_voxels,) int32 of ``voxels`` (flat
    indices into the (T, H, W) volume; default every voxel, in order): the strongest of each
    voxel's top-down memberships ``P1 sharpen(P2 sharpen(… sharpen(Ps)))`` (§3.1). The
    voxels are checked when it is called, before the first level."""
    if voxels is not None:
        voxels = np.asarray(voxels)
        N = int(np.prod(pyramid.shape))
        if voxels.dtype == bool or (voxels.size and not np.issubdtype(voxels.dtype,
                                                                       np.integer)):
            raise InputError(f"`voxels` must be flat indices into the {pyramid.shape} volume "
                             f"(for a mask, np.flatnonzero(mask)); got dtype {voxels.dtype}.")
        if voxels.size and (voxels.min() < 0 or voxels.max() >= N):
            raise InputError(f"`voxels` holds indices outside the volume's {N} voxels "
                             f"[0, {N}): [{voxels.min()}, {voxels.max()}].")
    return _level_labels(pyramid, voxels, d1)


def _level_labels(pyramid: Pyramid, voxels, d1: float):
    n = int(np.prod(pyramid.shape)) if voxels is None else np.asarray(voxels).size
    sub = None if voxels is None else _restricted(pyramid, voxels)
    threads = host_threads(n)
    with ThreadPoolExecutor(threads) as pool:
        for s in range(1, pyramid.n_levels + 1):
            yield _top_down(pyramid, s, sub, d1, pool, threads)


def labels(pyramid: Pyramid, level: int, d1: float = SHARPEN) -> np.ndarray:
    """Hard labels (T, H, W) int32 of every voxel at ``level`` (0: the voxel index)."""
    if not (is_int(level) and 0 <= level <= pyramid.n_levels):
        raise InputError(f"`level` must be in [0, {pyramid.n_levels}]; got {level}.")
    T, H, W = pyramid.shape
    if level == 0:
        return np.arange(T * H * W, dtype=np.int32).reshape(T, H, W)
    threads = host_threads(T * H * W)
    with ThreadPoolExecutor(threads) as pool:
        return _top_down(pyramid, level, None, d1, pool, threads).reshape(T, H, W)


@dataclass(frozen=True)
class Segments:
    """The K segments of one level of a pyramid (§3.1), as :func:`segments` returns them.

    labels (T, H, W) int32: each voxel's segment (hard, top-down: :func:`labels`). From the
    aggregates (soft memberships, Σ_i P_iK V_i): ``volume`` (K,) voxels and ``gamma`` (K,)
    the saliency Γ (cut / internal coupling; low: salient). From the voxels labelled K
    (``size`` (K,) their number; segments without voxels — a coarse aggregate can lose
    every voxel to stronger ones — have NaN statistics and a box of −1): ``intensity``,
    ``intensity_std`` (K,) the mean and standard deviation of the intensity; ``centroid``
    (K, 3) and ``spread`` (K, 3) the mean and standard deviation of (x, y, t) in pixels and
    frames; ``velocity`` (K, 2) px/frame, the least-squares slope of x and y on t (the
    space-time second moments; NaN for a segment in one frame); ``box`` (K, 6) int, the
    bounding box ``x0, y0, t0, x1, y1, t1`` (stops exclusive)."""

    labels: np.ndarray
    volume: np.ndarray
    gamma: np.ndarray
    size: np.ndarray
    intensity: np.ndarray
    intensity_std: np.ndarray
    centroid: np.ndarray
    spread: np.ndarray
    velocity: np.ndarray
    box: np.ndarray


def segments(pyramid: Pyramid, level: int, lab: np.ndarray | None = None) -> Segments:
    """The segments of ``level`` ≥ 1 with their statistics and bounding boxes
    (:class:`Segments`); ``lab``: the level's labels if already made (:func:`labels`).
    *(The second moments come from the hard labels, on demand, not carried up as aggregate
    features: no re-weighting uses them — one by the velocity they give was tried and made
    the clicked segment worse, README — and six more feature columns made every pyramid
    10–20 % slower.)*"""
    if not (is_int(level) and 1 <= level <= pyramid.n_levels):
        raise InputError(f"`level` must be in [1, {pyramid.n_levels}]; got {level}.")
    if pyramid.volume is None:
        raise InputError("the pyramid keeps no volume; build it with build_pyramid.")
    T, H, W = pyramid.shape
    lab = labels(pyramid, level) if lab is None else np.asarray(lab)
    if lab.shape != (T, H, W):
        raise InputError(f"`lab` must have the pyramid's shape {(T, H, W)}; got {lab.shape}.")
    lv = pyramid.levels[level - 1]
    K = lv.n
    if lab.dtype.kind == "f" and np.array_equal(lab, np.round(lab)):  # e.g. read from a file
        lab = lab.astype(np.int64)
    if lab.dtype.kind not in "iu" or (lab.size and (lab.min() < 0 or lab.max() >= K)):
        raise InputError(f"`lab` must hold level {level}'s labels, integers in [0, {K}) "
                         f"(labels(pyramid, {level})); got dtype {lab.dtype}"
                         + (f", values in [{lab.min()}, {lab.max()}]." if lab.size else "."))
    # sums per segment of 1, x, y, x², y², I, I², and x·t, y·t, t, t² from them: one frame
    # at a time (memory one frame's, not the video's float64 copies), coordinates from the
    # volume's centre so the moments keep their precision
    y, x = (c.ravel() - (n - 1) / 2 for c, n in
            zip(np.indices((H, W), dtype=np.float64), (H, W), strict=True))
    xx, yy = x * x, y * y
    sums = np.zeros((11, K))  # accumulated in place: K may be millions at level 1
    for f in range(T):
        lf, I = lab[f].ravel(), pyramid.volume[f].ravel().astype(np.float64)
        t = f - (T - 1) / 2
        for k, q in enumerate((None, x, y, xx, yy, I, I * I)):
            per = np.bincount(lf, weights=q, minlength=K)[:K]
            sums[k] += per
            if k == 0:
                sums[9] += t * per
                sums[10] += t * t * per
            elif k <= 2:
                sums[6 + k] += t * per
    size = sums[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        sx, sy, sxx, syy, si, sii, sxt, syt, st, stt = sums[1:] / size
    m = np.stack([sx, sy, st], axis=1)
    var = np.stack([sxx, syy, stt], axis=1) - m**2
    intensity, var_i = si, sii - si**2
    vt = np.where(var[:, 2] > 1e-9, var[:, 2], np.nan)
    velocity = np.stack([sxt - sx * st, syt - sy * st], axis=1) / vt[:, None]
    box = np.full((K, 6), -1, np.int64)
    for k, sl in enumerate(ndimage.find_objects(lab + 1, max_label=K)):
        if sl is not None:
            (t0, t1), (y0, y1), (x0, x1) = ((a.start, a.stop) for a in sl)
            box[k] = (x0, y0, t0, x1, y1, t1)
    return Segments(lab, lv.volume[:K], lv.gamma[:K], size, intensity,
                    np.sqrt(np.maximum(var_i, 0.0)), m + (np.array([W, H, T]) - 1) / 2,
                    np.sqrt(np.maximum(var, 0.0)), velocity, box)


def silhouettes(pyramid: Pyramid, level: int, clicks) -> np.ndarray:
    """The union of the segments at ``level`` that contain the clicks (K, 3) = (x, y, frame):
    a (T, H, W) bool array (the user's first action, §3.1)."""
    clicked_voxels(pyramid.shape, clicks)
    lab = labels(pyramid, level)
    return np.isin(lab, clicked_segments(lab, clicks))


def clicked_segments(lab: np.ndarray, clicks) -> np.ndarray:
    """The ids (sorted, unique) of the segments of labels ``lab`` (T, H, W) under the clicks
    (K, 3) = (x, y, frame), each rounded to its voxel."""
    xi, yi, fi = clicked_voxels(lab.shape, clicks).T
    return np.unique(lab[fi, yi, xi])


def click_array(clicks) -> np.ndarray:
    """Clicks as a (K, 3) float array of (x, y, frame) rows, K ≥ 1, all finite."""
    try:
        c = np.asarray(clicks, float)
    except (TypeError, ValueError):  # not numbers
        c = None
    if c is None or c.ndim == 0:  # e.g. None, a string, a single number
        raise InputError(f"`clicks` must be (x, y, frame) rows of numbers, shape (K, 3); got "
                         f"{clicks!r}.")
    if c.size == 0:
        raise InputError("`clicks` is empty; click at least one point inside the arm.")
    if c.ndim > 2 or c.shape[-1] != 3:
        raise InputError(f"`clicks` must be (x, y, frame) rows, shape (K, 3); got {c.shape}.")
    c = c.reshape(-1, 3)
    if not np.isfinite(c).all():
        raise InputError(f"a click is NaN or infinite: {c.tolist()}.")
    return c


def clicked_voxels(shape: tuple[int, int, int], clicks) -> np.ndarray:
    """The voxels (K, 3) int (x, y, frame) of clicks, each rounded to the nearest, checked to
    lie inside a volume of ``shape`` (T, H, W)."""
    c = click_array(clicks)
    T, H, W = shape
    voxels = np.round(c).astype(int)
    if np.any((voxels < 0) | (voxels >= [W, H, T])):
        raise InputError(f"a click lies outside the {W}×{H}×{T} volume: {c.tolist()}.")
    return voxels


def auto_level(pyramid: Pyramid, clicks, max_share: float = 0.5) -> int:
    """``level = "auto"``: the level at which the clicked segments are most salient — the
    lowest mean saliency Γ (cut / internal coupling, with the couplings that sparsification
    dropped still counted in the cut) of the segments containing the clicks — among the
    levels where those segments hold at most ``max_share`` of the volume (more: they are the
    background, and at the top of the pyramid nothing is left to cut from). Finer levels cut
    the arm into pieces joined by strong couplings (high Γ); coarser ones merge it with the
    background across its weakest boundary (Γ rises again). Fails when the arm's boundary is
    weaker than its internal texture: then no level holds the arm as one salient segment.
    *(The raw Γ, not a scale-normalised one: Γ · V^(1/3) favoured the finest levels once
    the dropped couplings were counted.)*"""
    T, H, W = pyramid.shape
    if pyramid.n_levels == 0:
        raise InputError("the pyramid has no levels above the voxels.")
    if not 0 < max_share <= 1:
        raise InputError(f"`max_share` is a share of the volume, in (0, 1]; got {max_share}.")
    clicks = clicked_voxels(pyramid.shape, clicks)
    voxels = (clicks[:, 2] * H + clicks[:, 1]) * W + clicks[:, 0]
    scores = []
    for lv, ids in zip(pyramid.levels, level_labels(pyramid, voxels), strict=True):
        share = np.sum(lv.volume[np.unique(ids)]) / (T * H * W)
        scores.append(float(np.mean(lv.gamma[ids])) if share <= max_share else np.inf)
    return int(np.argmin(scores)) + 1


def propose_level(pyramid: Pyramid, moving, clicks) -> int:
    """An automatic choice of the level *(ours)*: the one whose clicked segments best cover
    where the video moves.

    moving (T, H, W) bool at the pyramid's size: the moving region (e.g.
    :func:`octojax.proposals.motion_masks`); clicks (K, 3) (x, y, frame) in the pyramid's
    pixels, surely inside the arm. Returns the level at which the union of the clicked
    segments has the highest IoU with ``moving`` (the finest of equals): finer levels hold
    pieces of the arm, coarser ones spill into the background, which never moves. Unlike
    :func:`auto_level` it does not need the arm's boundary to be its most salient one.
    """
    moving = np.asarray(moving, bool)
    if moving.shape != pyramid.shape:
        raise InputError(f"`moving` must have the pyramid's shape {pyramid.shape}; got "
                         f"{moving.shape}.")
    if not moving.any():
        raise InputError("`moving` is empty: nothing moves, so no level covers it; choose "
                         "the level by eye (viz.pyramid_figure) or with auto_level.")
    if pyramid.n_levels == 0:
        raise InputError("the pyramid has no levels above the voxels.")
    T, H, W = pyramid.shape
    c = clicked_voxels(pyramid.shape, clicks)
    ids = (c[:, 2] * H + c[:, 1]) * W + c[:, 0]  # the clicked voxels
    flat = moving.ravel()
    scores = []
    for lv, lab in zip(pyramid.levels, level_labels(pyramid), strict=True):
        chosen = np.zeros(len(lv.gamma), bool)  # padded: covers every label
        chosen[lab[ids]] = True
        sil = chosen[lab]
        scores.append(np.sum(sil & flat) / max(np.sum(sil | flat), 1))
    return int(np.argmax(scores)) + 1
