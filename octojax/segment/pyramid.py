"""The SWA segment pyramid of a video volume (paper §3.1) and silhouettes from clicks.

:func:`build_pyramid` coarsens the finest graph level after level (host loop, each level's
work jitted on arrays padded to powers of two) until the graph stops shrinking. Per level it
keeps the interpolation P (as padded rows), the plain Galerkin graph (volumes, features,
couplings, internal couplings) and the saliency Γ of every aggregate.

Labels are hard and top-down *(a departure: the method's memberships are the products
``P0 P1 … P(s−1)``, sharpened between levels; we assign every node to its strongest parent,
level by level, which is that product with sharpening at d1 = 0.5 and keeps memory at one
integer per voxel)*. Level 0's labels are the voxels themselves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np
from scipy import sparse

from octojax.errors import InputError
from octojax.segment.coarsen import (
    Interpolation,
    bucket,
    galerkin,
    interpolation,
    saliency,
    seed_counts,
    select_seeds,
)
from octojax.segment.graph import Graph, voxel_graph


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
    on the host (the levels' padded sizes; padding rows empty; soft memberships of the voxels
    are the products ``P1 @ P2 @ …``); ``parent`` (N_{s−1},) each node's strongest aggregate
    (the hard labels' step); the real node count; per aggregate (padded to the level's size)
    its saliency Γ (padded entries +inf) and volume. Kept only when asked, for checks:
    ``interpolation``, P as the padded rows the kernels use; ``graph``, the coarse graph
    (couplings re-weighted and sparsified, as the next level coarsens it); and
    ``coarsened``, the graph of level s − 1 the seeds were chosen on."""

    P: sparse.csr_array
    parent: np.ndarray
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
        if nc <= 1 or nc > params.min_shrink * n:
            break
        # P's row capacity in fine buckets (≤ 25 % padding; 12, not 16, at levels 2–3 of a
        # 20×480×640 video). The node counts stay powers of two: the seed rule's tie-break
        # depends on the padded count, so finer padding would change every pyramid.
        P = interpolation(g, seeds, bucket(capacity, 8, fine=True), params.sparsify)
        coarse, cut = galerkin(g, P, bucket(nc, 1 << 10), params.alpha_intensity, params.drop,
                               params.alpha_std if s >= params.std_from else 0.0)
        # the padded rows are not kept (their memory bounds the next level's peak): P goes
        # to the host as a sparse matrix of its nonzero entries
        Ph, parent = _on_host(P, coarse.n_nodes)
        pyr.levels.append(Level(Ph, parent, nc, np.asarray(saliency(coarse, cut)),
                                np.asarray(coarse.volume), *((P, coarse, g) if keep_graphs
                                                             else ())))
        del P, cut
        if progress is not None:
            progress("SWA levels", s, params.max_levels)
        g, n = coarse, nc
    return pyr


def _on_host(P: Interpolation, n_coarse: int) -> tuple[sparse.csr_array, np.ndarray]:
    """P's padded rows as a host CSR matrix (N, n_coarse), and each row's strongest column."""
    cols, vals = np.asarray(P.cols), np.asarray(P.vals)
    parent = cols[np.arange(len(cols)), np.argmax(vals, axis=1)]
    nz = vals > 0
    indptr = np.concatenate([[0], np.cumsum(np.sum(nz, axis=1))])
    return sparse.csr_array((vals[nz], cols[nz], indptr), shape=(len(cols), n_coarse)), parent


def labels(pyramid: Pyramid, level: int) -> np.ndarray:
    """Hard labels (T, H, W) int32 of every voxel at ``level`` (0: the voxel index)."""
    if not 0 <= level <= pyramid.n_levels:
        raise InputError(f"`level` must be in [0, {pyramid.n_levels}]; got {level}.")
    T, H, W = pyramid.shape
    lab = np.arange(T * H * W, dtype=np.int32)
    for lv in pyramid.levels[:level]:
        lab = lv.parent[lab]
    return lab.reshape(T, H, W)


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
    ids = (clicks[:, 2] * H + clicks[:, 1]) * W + clicks[:, 0]  # the clicked voxels, traced up
    scores = []
    for lv in pyramid.levels:
        ids = lv.parent[ids]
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
    ids = (c[:, 2] * H + c[:, 1]) * W + c[:, 0]  # the clicked voxels, traced up
    lab = np.arange(T * H * W, dtype=np.int32)
    flat = moving.ravel()
    scores = []
    for lv in pyramid.levels:
        lab, ids = lv.parent[lab], lv.parent[ids]
        chosen = np.zeros(len(lv.gamma), bool)  # padded: covers every parent id
        chosen[ids] = True
        sil = chosen[lab]
        scores.append(np.sum(sil & flat) / max(np.sum(sil | flat), 1))
    return int(np.argmax(scores)) + 1
