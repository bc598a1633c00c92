"""One SWA coarsening step (paper §3.1; Sharon, Brandt & Basri 2000): seeds by the β rule,
interpolation weights P, Galerkin coarse couplings Pᵀ W P, volumes, features, re-weighting.

Seed selection is parallel *(ours: classical SWA scans greedily)*: in rounds, every node not
yet satisfied (``Σ_{j∈C} w_ij < β Σ_j w_ij``) whose priority — its coupling to the other
unsatisfied nodes, plus a small deterministic tie-break — beats every unsatisfied neighbour's
joins the seeds, until every node is a seed or satisfied (as PMIS coarsening does in parallel
AMG). A node with no coupling becomes a seed. The result satisfies the β test by construction.

Sizes are data-dependent; each function works on padded arrays of a static size, and the
host (:mod:`octojax.segment.pyramid`) picks bucketed sizes between levels.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from octojax.segment.graph import Graph

_TINY = 1e-12


class Interpolation(eqx.Module):
    """The interpolation P (N_fine × N_coarse) as padded rows.

    cols : (N, m) coarse indices of each fine node's entries (0 on padding); vals : (N, m)
    their weights (0 on padding; every valid row sums to 1); seeds : (N,) bool;
    coarse_index : (N,) each seed's coarse node (−1 for the others); n_coarse : () int.
    """

    cols: Int[Array, "N m"]
    vals: Float[Array, "N m"]
    seeds: Bool[Array, " N"]
    coarse_index: Int[Array, " N"]
    n_coarse: Int[Array, ""]


def _tiebreak(n: int, dtype):
    """A deterministic pseudo-random number in [0, 1) per node (a hash of its index)."""
    i = jnp.arange(n, dtype=jnp.uint32)
    h = (i * jnp.uint32(2654435761)) ^ (i >> 16)
    h = h * jnp.uint32(2246822519)
    return (h >> 8).astype(dtype) / float(1 << 24)


@functools.partial(jax.jit, static_argnames="max_rounds")
def select_seeds(graph: Graph, beta: float = 0.2, max_rounds: int = 64) -> Bool[Array, " N"]:
    """Seeds C (N,) bool with ``Σ_{j∈C} w_ij ≥ β Σ_j w_ij`` for every valid non-seed i."""
    N = graph.n_nodes
    w, src, dst = graph.weight, graph.src, graph.dst
    strength = jax.ops.segment_sum(w, src, N)
    isolated = graph.valid & (strength <= _TINY)
    noise = _tiebreak(N, w.dtype)

    def unsatisfied(seeds):
        to_c = jax.ops.segment_sum(w * seeds[dst], src, N)
        return graph.valid & ~seeds & (to_c < beta * strength)

    def body(state):
        seeds, k = state
        un = unsatisfied(seeds)
        pri = jax.ops.segment_sum(w * un[dst], src, N)
        pri = pri / jnp.maximum(jnp.max(pri), _TINY) + 1e-3 * noise
        rival = jax.ops.segment_max(jnp.where(un[dst] & (w > 0), pri[dst], -1.0), src, N)
        return seeds | (un & (pri > rival)), k + 1

    def cond(state):
        seeds, k = state
        return jnp.any(unsatisfied(seeds)) & (k < max_rounds)

    seeds, _ = lax.while_loop(cond, body, (isolated, jnp.zeros((), jnp.int32)))
    # whatever is left after max_rounds (never seen in practice) becomes a seed: β then holds
    return seeds | unsatisfied(seeds)


def row_capacity(graph: Graph, seeds) -> int:
    """Host: the most entries any row of P needs (its seed neighbours, or 1 for a seed)."""
    counts = jax.ops.segment_sum((seeds[graph.dst] & (graph.weight > 0)).astype(jnp.int32),
                                 graph.src, graph.n_nodes)
    return int(jnp.max(jnp.where(seeds, 1, counts)))


@functools.partial(jax.jit, static_argnames=("m", "sparsify"))
def interpolation(graph: Graph, seeds, m: int, sparsify: bool = True) -> Interpolation:
    """P from the seeds (§3.1): ``P_iK = w_iK / Σ_{L∈C} w_iL`` for non-seeds, ``P_II = 1``.

    ``m``: the row capacity (:func:`row_capacity`). ``sparsify``: drop a row's entries below
    10 % when together they hold at most 40 % of its weight, and renormalise.
    """
    N, E = graph.n_nodes, graph.src.shape[0]
    src, dst, w = graph.src, graph.dst, graph.weight
    coarse_index = jnp.where(seeds, jnp.cumsum(seeds) - 1, -1).astype(jnp.int32)
    use = seeds[dst] & ~seeds[src] & (w > 0) & graph.valid[src]
    # rank of each used edge within its source row, by a stable sort on the source
    order = jnp.argsort(jnp.where(use, src, N), stable=True)
    s_sorted = jnp.where(use, src, N)[order]
    first = jnp.searchsorted(s_sorted, s_sorted, side="left")
    rank_sorted = jnp.arange(E) - first
    rank = jnp.zeros((E,), jnp.int32).at[order].set(rank_sorted.astype(jnp.int32))
    slot = jnp.where(use & (rank < m), rank, m)  # m: dropped (never for the right capacity)
    cols = jnp.zeros((N, m + 1), jnp.int32).at[src, slot].set(coarse_index[dst])
    vals = jnp.zeros((N, m + 1), w.dtype).at[src, slot].set(jnp.where(use, w, 0.0))
    cols, vals = cols[:, :m], vals[:, :m]
    total = jnp.sum(vals, axis=1, keepdims=True)
    vals = vals / jnp.maximum(total, _TINY)
    if sparsify:
        small = (vals > 0) & (vals < 0.1)
        dropped = jnp.sum(jnp.where(small, vals, 0.0), axis=1, keepdims=True)
        vals = jnp.where(small & (dropped <= 0.4), 0.0, vals)
        vals = vals / jnp.maximum(jnp.sum(vals, axis=1, keepdims=True), _TINY)
    seed_row = jnp.zeros((m,), w.dtype).at[0].set(1.0)
    vals = jnp.where(seeds[:, None], seed_row[None, :], vals)
    cols = jnp.where(seeds[:, None], jnp.maximum(coarse_index, 0)[:, None], cols)
    vals = jnp.where(graph.valid[:, None], vals, 0.0)
    return Interpolation(cols, vals, seeds, coarse_index, jnp.sum(seeds).astype(jnp.int32))


_BIG = jnp.iinfo(jnp.int32).max


def _coalesce(a, b, v, keep, size: int):
    """Sum the values v over equal (a, b) pairs (int32, no overflow) where ``keep``: returns
    ``size`` slots (a, b, v, valid) in (a, b) order, and the number of distinct pairs."""
    a = jnp.where(keep, a, _BIG).astype(jnp.int32)
    b = jnp.where(keep, b, _BIG).astype(jnp.int32)
    a, b, v, keep = lax.sort((a, b, v, keep), num_keys=2)  # one pass, values carried along
    new = jnp.concatenate([jnp.ones((1,), bool), (a[1:] != a[:-1]) | (b[1:] != b[:-1])])
    seg = jnp.where(keep, jnp.cumsum(new) - 1, size)  # dropped entries → an overflow slot
    seg = jnp.minimum(seg, size)
    vs = jax.ops.segment_sum(jnp.where(keep, v, 0.0), seg, size + 1)[:size]
    out_a = jnp.zeros((size + 1,), jnp.int32).at[seg].set(a)[:size]
    out_b = jnp.zeros((size + 1,), jnp.int32).at[seg].set(b)[:size]
    count = jnp.sum(new & keep)
    valid = jnp.arange(size) < count
    return out_a, out_b, jnp.where(valid, vs, 0.0), valid, count


def _wp_terms(graph: Graph, P: Interpolation):
    """The terms of W P (N_f × N_c), W with its internal couplings on the diagonal:
    rows i, columns L, values; (E + N)·m entries."""
    m, N = P.cols.shape[1], graph.n_nodes
    rows = jnp.concatenate([jnp.repeat(graph.src, m), jnp.repeat(jnp.arange(N, dtype=jnp.int32),
                                                                   m)])
    cols = jnp.concatenate([P.cols[graph.dst].reshape(-1), P.cols.reshape(-1)])
    vals = jnp.concatenate([(graph.weight[:, None] * P.vals[graph.dst]).reshape(-1),
                            (graph.internal[:, None] * P.vals).reshape(-1)])
    return rows, cols, vals


@jax.jit
def count_wp(graph: Graph, P: Interpolation):
    """Host helper: distinct (i, L) entries of W P."""
    i, L, v = _wp_terms(graph, P)
    return _coalesce(i, L, v, v > 0, 1)[4]


def _ptwp_terms(graph: Graph, P: Interpolation, n_wp: int):
    """The terms of Pᵀ (W P): (K, L, value), from W P coalesced to ``n_wp`` entries."""
    i, L, v = _wp_terms(graph, P)
    i, L, a, ok, _ = _coalesce(i, L, v, v > 0, n_wp)
    m = P.cols.shape[1]
    K = P.cols[i].reshape(-1)
    val = (P.vals[i] * a[:, None]).reshape(-1)
    L = jnp.repeat(L, m)
    ok = jnp.repeat(ok, m) & (val > 0)
    return K, L, val, ok


@functools.partial(jax.jit, static_argnames="n_wp")
def count_coarse_edges(graph: Graph, P: Interpolation, n_wp: int):
    """Host helper: distinct off-diagonal (K, L) pairs of Pᵀ W P."""
    K, L, v, ok = _ptwp_terms(graph, P, n_wp)
    return _coalesce(K, L, v, ok & (K != L), 1)[4]


@functools.partial(jax.jit, static_argnames=("n_coarse", "n_wp", "n_edges"))
def galerkin(graph: Graph, P: Interpolation, n_coarse: int, n_wp: int, n_edges: int,
             alpha_intensity: float = 20.0) -> tuple[Graph, Graph]:
    """The coarse graph (padded to ``n_coarse`` nodes, ``n_edges`` directed edges).

    Couplings ``W_c = Pᵀ (W P)`` in two sparse products, each coalesced (``n_wp``: the
    entries of W P, from :func:`count_wp`; peak memory O((E + N)·m) for rows of P with at most
    m entries); the off-diagonal goes to edges, the diagonal to ``internal``. Volumes
    ``V_K = Σ_i P_iK V_i``, features ``Q_K = Σ_i P_iK V_i Q_i / V_K``. Returns (plain,
    reweighted): the second has its edge couplings multiplied by ``exp(−alpha_intensity
    |ΔQ_intensity|)`` (§3.1's feature re-weighting), for the next coarsening; saliency uses
    the plain one.
    """
    Nc = n_coarse
    K, L, v, ok = _ptwp_terms(graph, P, n_wp)
    on_diag = ok & (K == L)
    diag = jax.ops.segment_sum(jnp.where(on_diag, v, 0.0), jnp.where(on_diag, K, 0), Nc)
    src, dst, w, real, _ = _coalesce(K, L, v, ok & (K != L), n_edges)
    pv = P.vals * graph.volume[:, None]  # (N, m) P_iK V_i
    rows = P.cols.reshape(-1)
    vol = jax.ops.segment_sum(pv.reshape(-1), rows, Nc)
    feats = jax.ops.segment_sum((pv[..., None] * graph.features[:, None, :]).reshape(
        -1, graph.features.shape[1]), rows, Nc) / jnp.maximum(vol, _TINY)[:, None]
    valid = jnp.arange(Nc) < P.n_coarse
    plain = Graph(src, dst, w, valid, vol, feats, diag)
    dI = jnp.abs(feats[src, 0] - feats[dst, 0])
    reweighted = Graph(src, dst, w * jnp.exp(-alpha_intensity * dI), valid, vol, feats, diag)
    return plain, reweighted


def saliency(graph: Graph) -> Float[Array, " N"]:
    """Γ per aggregate (§3.1): cut / internal coupling, ``Σ_{L≠K} W_KL / (0.5 W_KK)``, from
    the plain Galerkin graph of a level ≥ 1. Equals ``uᵀ W (1 − u) / (0.5 uᵀ W u)`` on the
    finest graph with u the aggregate's memberships (``uᵀ L u`` when they are 0/1). Low Γ =
    salient. Padding nodes and aggregates without internal coupling get +inf."""
    cut = graph.degree()
    ok = graph.valid & (graph.internal > _TINY)
    return jnp.where(ok, cut / jnp.where(ok, 0.5 * graph.internal, 1.0), jnp.inf)


def normalized_saliency(graph: Graph) -> Float[Array, " N"]:
    """Γ · V^(1/3): for a compact space-time blob the cut grows as V^(2/3) and the internal
    coupling as V, so this compares aggregates of different sizes and levels."""
    return saliency(graph) * jnp.cbrt(jnp.maximum(graph.volume, 0.0))
