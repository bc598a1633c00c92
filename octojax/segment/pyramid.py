"""The SWA segment pyramid of a video volume (paper §3.1) and silhouettes from clicks.

:func:`build_pyramid` coarsens the finest graph level after level (host loop, each level's
work jitted on arrays padded to powers of two) until the graph stops shrinking. Per level it
keeps the interpolation P (as padded rows), the plain Galerkin graph (volumes, features,
couplings, internal couplings) and the saliency Γ of every aggregate.

Labels are hard and top-down, as the method has them: the memberships of the voxels in the
aggregates of level s are the products ``P1 P2 … Ps``, sharpened after every product (entries
below d1 = 0.15 → 0, above 1 − d1 → 1, rows renormalised), and a voxel's label is its
strongest membership. :func:`level_labels` walks the levels once; voxels whose membership is
a single 1 are carried as one integer, the others as sparse rows (on the 20 × 480 × 640
benchmark scene, three quarters of the voxels keep two or more memberships ≥ d1 at every
level). Level 0's labels are the voxels themselves.
"""

from __future__ import annotations

import ctypes
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from scipy import sparse

from octojax.errors import InputError
from octojax.segment.coarsen import (
    Interpolation,
    bucket,
    coarse_graph,
    galerkin_sums,
    interpolation,
    saliency,
    seed_counts,
    select_seeds,
)
from octojax.segment.graph import Graph, voxel_graph

_FINE_NODES = 1 << 20
"""Levels of more aggregates than this pad their node count in fine buckets (≤ 25 %), the
others to a power of two (small levels of different videos then share their shapes, and
compile once). The Galerkin table's size follows the padded count, so a finer padding can
give a level a smaller table, whose sums run in another order (the same to rounding): every
level of a 20 × 480 × 640 video kept its table size, and its pyramid, to the bit."""


@dataclass(frozen=True)
class SWAParams:
    """alpha : intensity coupling exp(−alpha |ΔI|) on the finest graph (≈ 10);
    beta : the seed rule's strength (≈ 0.2); alpha_intensity : re-weighting of coarse
    couplings by mean-intensity difference (≈ 20); alpha_std, std_from : re-weighting by
    the difference of the intensity's standard deviation inside the aggregates, from level
    ``std_from`` on (§3.1's variance feature; 0: off — on the benchmark clips it did not
    help, README); sparsify : drop weak interpolation weights; drop : drop coarse couplings
    weaker than this share of the strongest at both their ends; min_shrink : stop when a
    level keeps more than this share of the nodes; max_levels : at most this many levels
    above the voxels."""

    alpha: float = 10.0
    beta: float = 0.2
    alpha_intensity: float = 20.0
    alpha_std: float = 0.0
    std_from: int = 1
    sparsify: bool = True
    drop: float = 0.05
    min_shrink: float = 0.9
    max_levels: int = 30


@dataclass
class Level:
    """One level s ≥ 1: the interpolation P from level s − 1, a sparse (N_{s−1}, N_s) matrix
    on the host (the levels' padded sizes; padding rows empty; the voxels' memberships are
    the products ``P1 @ P2 @ …``, sharpened: :func:`level_labels`); the real node count; per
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
    volume = jnp.asarray(volume)
    if volume.ndim != 3:
        raise InputError(f"`volume` must have shape (T, H, W); got {volume.shape}.")
    g = voxel_graph(volume, params.alpha)
    n = g.n_nodes
    pyr = Pyramid(tuple(volume.shape), volume=np.asarray(volume))
    for s in range(1, params.max_levels + 1):
        seeds = select_seeds(g, params.beta)
        nc, capacity = seed_counts(g, seeds)
        _release_freed_memory()
        if nc <= 1 or nc > params.min_shrink * n:
            break
        # P's row capacity in fine buckets (≤ 25 % padding; 12, not 16, at levels 2–3 of a
        # 20×480×640 video)
        P = interpolation(g, seeds, bucket(capacity, 8, fine=True), params.sparsify)
        if not keep_graphs:  # the re-weighted couplings chose the seeds and P: not needed now
            g = eqx.tree_at(lambda t: t.weight, g, jnp.zeros((0,), g.weight.dtype))
        n_coarse = bucket(nc, 1 << 10, fine=nc > _FINE_NODES)
        sums = galerkin_sums(g, P, n_coarse)
        # the padded rows are not kept (their memory bounds the next level's peak): P goes
        # to the host as a sparse matrix of its nonzero entries, and P and the fine graph
        # are freed before the coarse graph is made
        host_P = _on_host(P, n_coarse)
        checks = {"interpolation": P, "coarsened": g} if keep_graphs else {}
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


def _on_host(P: Interpolation, n_coarse: int) -> sparse.csr_array:
    """P's padded rows as a host CSR matrix (N, n_coarse) of their nonzero entries (32-bit
    indices: the products of the labels run faster)."""
    cols, vals = np.asarray(P.cols), np.asarray(P.vals)
    nz = vals > 0
    indptr = np.concatenate([[0], np.cumsum(np.sum(nz, axis=1))])
    index = np.int32 if max(indptr[-1], n_coarse) < 2**31 else np.int64
    return sparse.csr_array((vals[nz], cols[nz].astype(index), indptr.astype(index)),
                            shape=(len(cols), n_coarse))


SHARPEN = 0.15
"""d1, the memberships' sharpening between levels (ALGORITHMS.md §3.1)."""


def _sharpened(M: sparse.csr_array, d1: float, pool: ThreadPoolExecutor | None = None,
               blocks: int = 1) -> sparse.csr_array:
    """Rows of memberships (summing to 1) sharpened: entries below d1 → 0 (a row keeps its
    largest), rows renormalised to sum 1 — which takes an entry above 1 − d1 to 1, the others
    being below d1. Empty rows stay empty. With a ``pool``: in ``blocks`` of rows on it."""
    cuts = np.linspace(0, M.shape[0], blocks + 1).astype(np.int64)
    parts = list((map if pool is None else pool.map)(
        partial(_sharpened_rows, M, d1=d1), cuts[:-1], cuts[1:]))
    if len(parts) == 1:
        return sparse.csr_array(parts[0], shape=M.shape)
    offsets = np.cumsum([0] + [len(data) for data, _, _ in parts])
    indptr = np.concatenate([[0]] + [ptr[1:] + o for (_, _, ptr), o in
                                     zip(parts, offsets[:-1], strict=True)])
    return sparse.csr_array((np.concatenate([data for data, _, _ in parts]),
                             np.concatenate([indices for _, indices, _ in parts]),
                             indptr.astype(M.indptr.dtype)), shape=M.shape)


def _sharpened_rows(M: sparse.csr_array, a: int, b: int, *, d1: float):
    """:func:`_sharpened` of rows a … b − 1: their data, indices and indptr (from 0)."""
    lo = M.indptr[a]
    data, indices, ptr = M.data[lo:M.indptr[b]], M.indices[lo:M.indptr[b]], M.indptr[a:b + 1] - lo
    counts = np.diff(ptr)
    full = counts > 0
    top = np.zeros(len(counts), data.dtype)
    top[full] = np.maximum.reduceat(data, ptr[:-1][full])
    keep = data >= np.repeat(np.minimum(top, d1), counts)
    data, indices = data[keep], indices[keep]
    indptr = np.concatenate([[0], np.cumsum(keep, dtype=ptr.dtype)])[ptr]
    kept = np.diff(indptr)
    total = np.ones(len(counts), data.dtype)
    total[full] = np.add.reduceat(data, indptr[:-1][full])
    return data / np.repeat(total, kept), indices, indptr


def _strongest(M: sparse.csr_array) -> np.ndarray:
    """Each (nonempty) row's column of its largest entry, the lowest column of equals."""
    counts = np.diff(M.indptr)
    top = np.maximum.reduceat(M.data, M.indptr[:-1])
    return np.minimum.reduceat(np.where(M.data == np.repeat(top, counts), M.indices,
                                        M.shape[1]), M.indptr[:-1]).astype(np.int32)


class _Walk:
    """Some voxels' sharpened memberships at the current level: ``hard`` (n,) the node of
    those whose membership is a single 1, else −1; ``soft`` the others' rows (CSR), at
    positions ``soft_at``."""

    def __init__(self, voxels: np.ndarray, n_rows: int, carry_hard: bool):
        """``carry_hard`` False (a few voxels): every row is kept, none needs S."""
        n = len(voxels)
        self.hard = voxels.astype(np.int32) if carry_hard else np.full(n, -1, np.int32)
        self.soft_at = np.zeros(0, np.int64) if carry_hard else np.arange(n)
        self.soft = None if carry_hard else sparse.csr_array(
            (np.ones(n), voxels, np.arange(n + 1)), shape=(n, n_rows))

    def step(self, P: sparse.csr_array, S: sparse.csr_array, lead: np.ndarray,
             single: np.ndarray, d1: float) -> None:
        """Up one level: P its interpolation, S = sharpen(P) (None: no voxel is carried
        hard), ``lead`` and ``single`` each node's strongest aggregate and whether its row of
        S is that one alone."""
        hard = self.hard
        if self.soft is not None:
            self.soft = _sharpened(self.soft @ P, d1)
        if S is None:
            return
        h = np.nonzero(hard >= 0)[0]
        go = h[~single[hard[h]]]  # wholly in a node that splits
        rows = S[hard[go]]
        hard[h] = lead[hard[h]]
        hard[go] = -1
        soft = rows if self.soft is None else sparse.vstack([self.soft, rows], format="csr")
        soft_at = np.concatenate([self.soft_at, go])
        settled = np.diff(soft.indptr) == 1
        hard[soft_at[settled]] = soft.indices[soft.indptr[:-1][settled]]
        self.soft, self.soft_at = soft[~settled], soft_at[~settled]

    def labels(self) -> np.ndarray:
        lab = self.hard.copy()
        if len(self.soft_at):
            lab[self.soft_at] = _strongest(self.soft)
        return lab


def _walks(pyramid: Pyramid, voxels, d1: float):
    """Yield, after each level, the walks of ``voxels`` (flat indices; None: all) in blocks of
    at most 1 M voxels (the temporaries of a step are a block's) on a thread per core (scipy
    and numpy release the GIL: 2 cores ≈ 1.9× on 6 M voxels)."""
    T, H, W = pyramid.shape
    vox = np.arange(T * H * W) if voxels is None else np.asarray(voxels).ravel()
    threads = max(1, min(os.cpu_count() or 1, 8, len(vox) // 100_000))
    n = max(threads, -(-len(vox) // 1_000_000))
    carry_hard = len(vox) >= 10_000  # else the nodes' rows S would cost more than the voxels
    rows0 = pyramid.levels[0].P.shape[0] if pyramid.levels else T * H * W
    walks = [_Walk(b, rows0, carry_hard) for b in np.array_split(vox, n)]
    S = lead = single = None
    with ThreadPoolExecutor(threads) as pool:
        for lv in pyramid.levels:
            if carry_hard:
                # a node's row: where a voxel wholly in it goes
                S = _sharpened(lv.P, d1, pool, threads)
                single = np.diff(S.indptr) == 1
                lead = np.zeros(S.shape[0], np.int32)
                lead[single] = S.indices[S.indptr[:-1][single]]
            list(pool.map(partial(_Walk.step, P=lv.P, S=S, lead=lead, single=single, d1=d1),
                          walks))
            yield walks, pool


def level_labels(pyramid: Pyramid, voxels=None, d1: float = SHARPEN):
    """Yield, for levels s = 1 … n, the hard labels (n_voxels,) int32 of ``voxels`` (flat
    indices into the (T, H, W) volume; default every voxel, in order): the strongest of each
    voxel's sharpened memberships ``sharpen(… sharpen(sharpen(P1) P2) … Ps)`` (§3.1)."""
    for walks, pool in _walks(pyramid, voxels, d1):
        yield np.concatenate(list(pool.map(_Walk.labels, walks)))


def labels(pyramid: Pyramid, level: int, d1: float = SHARPEN) -> np.ndarray:
    """Hard labels (T, H, W) int32 of every voxel at ``level`` (0: the voxel index)."""
    if not 0 <= level <= pyramid.n_levels:
        raise InputError(f"`level` must be in [0, {pyramid.n_levels}]; got {level}.")
    T, H, W = pyramid.shape
    if level == 0:
        return np.arange(T * H * W, dtype=np.int32).reshape(T, H, W)
    for s, (walks, pool) in enumerate(_walks(pyramid, None, d1), 1):
        if s == level:
            return np.concatenate(list(pool.map(_Walk.labels, walks))).reshape(T, H, W)


def silhouettes(pyramid: Pyramid, level: int, clicks) -> np.ndarray:
    """The union of the segments at ``level`` that contain the clicks (K, 3) = (x, y, frame):
    a (T, H, W) bool array (the user's first action, §3.1)."""
    T, H, W = pyramid.shape
    clicks = np.asarray(clicks, float).reshape(-1, 3)
    if len(clicks) == 0:
        raise InputError("`clicks` is empty; click at least one point inside the arm.")
    xi, yi, fi = (np.round(clicks[:, k]).astype(int) for k in range(3))
    if np.any((xi < 0) | (xi >= W) | (yi < 0) | (yi >= H) | (fi < 0) | (fi >= T)):
        raise InputError(f"a click lies outside the {W}×{H}×{T} volume: {clicks.tolist()}.")
    lab = labels(pyramid, level)
    return np.isin(lab, np.unique(lab[fi, yi, xi]))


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
    clicks = np.round(np.asarray(clicks, float).reshape(-1, 3)).astype(int)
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
    if pyramid.n_levels == 0:
        raise InputError("the pyramid has no levels above the voxels.")
    T, H, W = pyramid.shape
    c = np.round(np.asarray(clicks, float).reshape(-1, 3)).astype(int)
    if len(c) == 0:
        raise InputError("`clicks` is empty; give at least one point inside the arm.")
    if np.any((c < 0) | (c >= [W, H, T])):
        raise InputError(f"a click lies outside the {W}×{H}×{T} volume: {c.tolist()}.")
    ids = (c[:, 2] * H + c[:, 1]) * W + c[:, 0]  # the clicked voxels
    flat = moving.ravel()
    scores = []
    for lv, lab in zip(pyramid.levels, level_labels(pyramid), strict=True):
        chosen = np.zeros(len(lv.gamma), bool)  # padded: covers every label
        chosen[lab[ids]] = True
        sil = chosen[lab]
        scores.append(np.sum(sil & flat) / max(np.sum(sil | flat), 1))
    return int(np.argmax(scores)) + 1
