"""One SWA coarsening step (paper §3.1; Sharon, Brandt & Basri 2000): seeds by the β rule,
interpolation weights P, Galerkin coarse couplings Pᵀ W P, volumes, features, re-weighting.

The Galerkin product is summed on a CPU by scipy's sparse products on the host (threaded),
elsewhere by a jitted hash table (:func:`galerkin_sums`): XLA's scatters, which the table is
made of, run on one core of a CPU.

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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int
from scipy import sparse

from octojax.errors import InputError
from octojax.segment.graph import Graph
from octojax.segment.host import host_threads, in_blocks, stacked

_TINY = 1e-12
_TIES = 1 - 1e-4  # relative slack of the drop test (float32 rounding is ~1e-7)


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


def _prefix(x, op=jnp.add, block: int = 16):
    """Inclusive prefix sums (``op`` jnp.add) or maxima (jnp.maximum) of a 1-D integer or
    bool array (bool: counted as int32): along blocks of ``block`` entries, then over the
    blocks' last entries (recursively, down to 64 k entries), combined. *(XLA's CPU cumsum
    and cummax scan the whole array in about log2(n) passes; in blocks they ran 1.8–2.6×
    faster on 2–50 M entries. Integers: the same result.)*"""
    x = x.astype(jnp.int32) if x.dtype == jnp.bool_ else x
    n = x.shape[0]
    if n <= 1 << 16:  # short: XLA's own (fewer operations to compile)
        return jnp.cumsum(x, dtype=x.dtype) if op is jnp.add else lax.cummax(x)
    ident = 0 if op is jnp.add else jnp.iinfo(x.dtype).min
    m = -(-n // block)
    xb = jnp.pad(x, (0, m * block - n), constant_values=ident).reshape(m, block)
    within = jnp.cumsum(xb, axis=1, dtype=x.dtype) if op is jnp.add else lax.cummax(xb, 1)
    if m > 1:
        before = jnp.concatenate([jnp.full((1,), ident, x.dtype),
                                  _prefix(within[:, -1], op, block)[:-1]])
        within = op(within, before[:, None])
    return within.reshape(-1)[:n]


def _compress(keep, length: int, *arrays, fill=0):
    """The entries of each (n,) array where ``keep``, in order, in the first slots of an
    array of ``length`` (``fill`` after them; kept entries past ``length`` are dropped)."""
    pos = jnp.where(keep, _prefix(keep) - 1, length)
    return tuple(jnp.full((length + 1,), fill, x.dtype).at[pos].set(x, mode="drop")[:length]
                 for x in arrays)


GALERKIN_METHODS = ("auto", "scipy", "table")
"""How :func:`galerkin_sums` sums Pᵀ W P."""

_INDEXED = 2**31  # entries int32 positions index

_STAGED = 1 << 20  # entries from which seed rounds and Galerkin inserts go in stages


def _stages(n: int, last: int) -> tuple[list[int], list[int]]:
    """The staged arrays' lengths for rounds over n entries (n/4, n/16, n/64; none below
    :data:`_STAGED`), and each run's stop — its rounds go on while more than it is left:
    ``stops[0]`` for the run over all n, ``stops[k + 1]`` for stage k's (the next stage's
    length; ``last`` after the final run)."""
    lengths = [n >> 2, n >> 4, n >> 6] if n >= _STAGED else []
    return lengths, lengths + [last]


def _tiebreak(n: int, dtype):
    """A deterministic pseudo-random number in [0, 1) per node (a hash of its index)."""
    i = jnp.arange(n, dtype=jnp.uint32)
    h = (i * jnp.uint32(2654435761)) ^ (i >> 16)
    h = h * jnp.uint32(2246822519)
    return (h >> 8).astype(dtype) / float(1 << 24)


@functools.partial(jax.jit, static_argnames="max_rounds")
def select_seeds(graph: Graph, beta: float = 0.2, max_rounds: int = 64) -> Bool[Array, " N"]:
    """Seeds C (N,) bool with ``Σ_{j∈C} w_ij ≥ β Σ_j w_ij`` for every valid non-seed i.

    Rounds of a parallel independent set: every unsatisfied node whose priority (its coupling
    to the unsatisfied, plus a tie-break) beats its unsatisfied neighbours' becomes a seed.
    A round needs only the edges touching an unsatisfied node; on large graphs, once at most
    a quarter could, they are gathered (in order: the sums are the same to the bit) and the
    rounds go on over those, then again at 1/16 and 1/64."""
    N, E = graph.n_nodes, graph.src.shape[0]
    w, src, dst = graph.weight, graph.src, graph.dst
    strength = jax.ops.segment_sum(w, src, N)
    isolated = graph.valid & (strength <= _TINY)
    noise = _tiebreak(N, w.dtype)
    ones = jnp.ones((E,), jnp.int32)
    touching = jax.ops.segment_sum(ones, src, N) + jax.ops.segment_sum(ones, dst, N)

    def unsatisfied(seeds, un, edges):
        s, d, c = edges
        to_c = jax.ops.segment_sum(c * seeds[d], s, N)
        return un & ~seeds & (to_c < beta * strength)

    def rounds(state, edges, stop):
        s, d, c = edges

        def body(state):
            seeds, un, k, _ = state
            pri = jax.ops.segment_sum(c * un[d], s, N)
            pri = pri / jnp.maximum(jnp.max(pri), _TINY) + 1e-3 * noise
            rival = jax.ops.segment_max(jnp.where(un[d] & (c > 0), pri[d], -1.0), s, N)
            new = un & (pri > rival)
            seeds = seeds | new
            return seeds, unsatisfied(seeds, un, edges), k + 1, jnp.any(new)

        # a round that adds no seed leaves the state as it was, and so would every later one
        # (neighbours whose priorities tie exactly block each other): stop there. A stage
        # stops when the edges touching the unsatisfied (at most their ends' edge counts)
        # fit the next stage's arrays.
        return lax.while_loop(
            lambda st: jnp.any(st[1]) & st[3] & (st[2] < max_rounds)
            & (jnp.sum(jnp.where(st[1], touching, 0)) > stop), body, state)

    lengths, stops = _stages(E, -1)
    edges = (src, dst, w)
    state = (isolated, unsatisfied(isolated, graph.valid, edges), jnp.zeros((), jnp.int32),
             jnp.array(True))
    state = rounds(state, edges, stops[0])
    for k, length in enumerate(lengths):
        un = state[1]
        # past the active ones: node 0, coupling 0
        edges = _compress(un[edges[0]] | un[edges[1]], length, *edges)
        state = rounds(state, edges, stops[k + 1])
    seeds, un, _, _ = state
    # whatever is left (ties, or max_rounds reached) becomes a seed: β then holds
    return seeds | un


@jax.jit
def _seed_counts(graph: Graph, seeds):
    counts = jax.ops.segment_sum((seeds[graph.dst] & (graph.weight > 0)).astype(jnp.int32),
                                 graph.src, graph.n_nodes)
    return jnp.sum(seeds), jnp.max(jnp.where(seeds, 1, counts))


def seed_counts(graph: Graph, seeds) -> tuple[int, int]:
    """Host: the number of seeds, and the row capacity of P (the most entries any row needs:
    its seed neighbours, or 1 for a seed)."""
    n, m = _seed_counts(graph, seeds)
    return int(n), int(m)


@functools.partial(jax.jit, static_argnames=("m", "sparsify"))
def interpolation(graph: Graph, seeds, m: int, sparsify: bool = True) -> Interpolation:
    """P from the seeds (§3.1): ``P_iK = w_iK / Σ_{L∈C} w_iL`` for non-seeds, ``P_II = 1``.

    ``m``: at least the row capacity (:func:`seed_counts`). ``sparsify``: drop a row's entries below
    10 % when together they hold at most 40 % of its weight, and renormalise. Each row's
    entries come first (slots ``0 … nnz − 1``), padding after.
    """
    N, E = graph.n_nodes, graph.src.shape[0]
    if N * (m + 1) >= 2**31:  # P's entries are indexed in int32
        raise InputError(f"an SWA level of {N} nodes is too large for this implementation: "
                         "segment in shorter time windows (`window`) or at a smaller `scale`.")
    src, dst, w = graph.src, graph.dst, graph.weight
    coarse_index = jnp.where(seeds, _prefix(seeds) - 1, -1).astype(jnp.int32)
    use = seeds[dst] & ~seeds[src] & (w > 0) & graph.valid[src]
    # each used edge's rank within its row: m rounds, each taking every row's lowest free edge
    # (no sort: XLA's CPU sort is ~10× slower than these segment reductions)
    eid = jnp.arange(E, dtype=jnp.int32)

    def take_first(k, state):
        rank, free = state
        first = jax.ops.segment_min(jnp.where(free, eid, E), src, N)
        hit = free & (first[src] == eid)
        return jnp.where(hit, k, rank), free & ~hit

    rank, _, _ = lax.while_loop(
        lambda s: jnp.any(s[1]) & (s[2] < m),
        lambda s: (*take_first(s[2], s[:2]), s[2] + 1),
        (jnp.full((E,), m, jnp.int32), use, jnp.zeros((), jnp.int32)))
    # flat scatters (no (E, 2) index array: it bounded level 2's peak memory); unused edges
    # are dropped
    flat = jnp.where(rank < m, src * m + rank, N * m)
    cols = jnp.zeros((N * m,), jnp.int32).at[flat].set(coarse_index[dst], mode="drop")
    vals = jnp.zeros((N * m,), w.dtype).at[flat].set(w, mode="drop")
    cols, vals = cols.reshape(N, m), vals.reshape(N, m)
    vals = vals / jnp.maximum(jnp.sum(vals, axis=1, keepdims=True), _TINY)
    if sparsify:
        small = (vals > 0) & (vals < 0.1)
        dropped = jnp.sum(jnp.where(small, vals, 0.0), axis=1, keepdims=True)
        vals = jnp.where(small & (dropped <= 0.4), 0.0, vals)
        vals = vals / jnp.maximum(jnp.sum(vals, axis=1, keepdims=True), _TINY)
        cols, vals = _left_align(cols, vals)
    seed_row = jnp.zeros((m,), w.dtype).at[0].set(1.0)
    vals = jnp.where(seeds[:, None], seed_row[None, :], vals)
    cols = jnp.where(seeds[:, None], jnp.maximum(coarse_index, 0)[:, None], cols)
    vals = jnp.where(graph.valid[:, None], vals, 0.0)
    return Interpolation(cols, vals, seeds, coarse_index, jnp.sum(seeds).astype(jnp.int32))


def _left_align(cols, vals):
    """Move each row's nonzero entries to its first slots, keeping their order."""
    N, m = cols.shape
    keep = vals > 0
    flat = jnp.where(keep, jnp.cumsum(keep, axis=1) - 1 + m * jnp.arange(N)[:, None], N * m)
    cols, vals = (jnp.zeros((N * m,), x.dtype).at[flat.reshape(-1)].set(x.reshape(-1),
                                                                        mode="drop")
                  for x in (cols, vals))
    return cols.reshape(N, m), vals.reshape(N, m)


def interpolation_matrix(P: Interpolation, n_coarse: int) -> sparse.csr_array:
    """Host: P's padded rows as a CSR matrix (N, n_coarse) of their nonzero entries (32-bit
    indices where they fit: scipy's products then run faster)."""
    cols, vals = np.asarray(P.cols), np.asarray(P.vals)
    nz = vals > 0
    indptr = np.concatenate([[0], np.cumsum(np.sum(nz, axis=1))])
    index = np.int32 if max(indptr[-1], n_coarse) < 2**31 else np.int64
    return sparse.csr_array((vals[nz], cols[nz].astype(index), indptr.astype(index)),
                            shape=(len(cols), n_coarse))


def _pair_terms(graph: Graph, P: Interpolation):
    """The fine couplings Galerkin sums over (:func:`_fine_pair`): per pair, the terms
    ``P_iK P_jL`` it makes (nonzero entries of row i × row j; 0 when its coupling is 0),
    and each row's nonzero count (N,)."""
    nnz = jnp.sum(P.vals > 0, axis=1).astype(jnp.int32)
    i, j, w = _fine_pair(graph, jnp.arange(graph.src.shape[0] // 2 + graph.n_nodes,
                                           dtype=jnp.int32))
    return jnp.where(w > 0, nnz[i] * nnz[j], 0), nnz


def _fine_pair(graph: Graph, k):
    """The fine pairs ``k`` (any shape) as (i, j, w): each undirected edge once, k < E/2
    (the graph's first half, i < j), then every node's internal coupling as (i, i,
    W_ii / 2); past the last, w = 0."""
    half, N = graph.src.shape[0] // 2, graph.n_nodes
    edge, e, node = k < half, jnp.minimum(k, half - 1), jnp.clip(k - half, 0, N - 1)
    return (jnp.where(edge, graph.src[e], node), jnp.where(edge, graph.dst[e], node),
            jnp.where(edge, graph.plain[e],
                      jnp.where(k < half + N, 0.5 * graph.internal[node], 0.0)))


@jax.jit
def count_terms(graph: Graph, P: Interpolation):
    """Host helper: the number of nonzero terms ``w_ij P_iK P_jL`` of Pᵀ W P (int32, and
    approximately in floating point, to detect overflow), and of the fine pairs (undirected
    edges and internal couplings) they come from."""
    count = _pair_terms(graph, P)[0]
    return jnp.sum(count), jnp.sum(count.astype(jnp.float32)), jnp.sum(count > 0)


def _mix(x):
    x = x.astype(jnp.uint32) * jnp.uint32(0x9E3779B1)
    return (x ^ (x >> 15)).astype(jnp.int32)


class _Table(eqx.Module):
    """An open-addressing hash table of undirected coarse pairs (K < L): ``lo, hi`` (S,) the
    keys (−1: empty) and ``weight`` (S,) the summed terms."""

    lo: Int[Array, " S"]
    hi: Int[Array, " S"]
    weight: Float[Array, " S"]


def _probe_rounds(table: _Table, a, b, h, done, stop: int, max_rounds: int):
    """Linear-probing rounds for the pairs ``(a, b)`` (first probe ``h``; ``done`` rows
    skip) until at most ``stop`` are left, or after ``max_rounds``: each pair claims its
    probe slot if empty (the lowest row wins and writes its key) and is placed once the slot
    holds its key. The claim is a minimum into the empty slot's ``hi`` of ``row − n − 1``
    (below −1, the empty mark, and overwritten by the winner's key in the same round).
    Returns the table, each pair's probe offset, and which pairs are placed."""
    size, n = table.lo.shape[0], a.shape[0]
    claimant = jnp.arange(n, dtype=jnp.int32) - n - 1

    def body(state):
        lo, hi, probe, done, k = state
        p = (h + probe) % size
        claim = ~done & (lo[p] < 0)
        hi = hi.at[jnp.where(claim, p, size)].min(claimant, mode="drop")
        win = jnp.where(claim & (hi[p] == claimant), p, size)
        lo, hi = lo.at[win].set(a, mode="drop"), hi.at[win].set(b, mode="drop")
        done = done | ((lo[p] == a) & (hi[p] == b))
        return lo, hi, jnp.where(done, probe, probe + 1), done, k + 1

    lo, hi, probe, done, _ = lax.while_loop(
        lambda s: (jnp.sum(~s[3]) > stop) & (s[4] < max_rounds), body,
        (table.lo, table.hi, jnp.zeros(a.shape, jnp.int32), done, jnp.zeros((), jnp.int32)))
    return _Table(lo, hi, table.weight), probe, done


def _insert(table: _Table, a, b, v, active, n_rows):
    """Add the terms ``v`` of the pairs ``(a, b)`` (``a < n_rows``, traced; ``active`` ones)
    into the table, equal pairs into one slot. The first probe of (a, b) lies in a's own
    stretch of the table (``S / n_rows`` slots), so neighbouring aggregates hit nearby
    memory. Rounds run over all pairs until a quarter are left, then over those gathered
    into an array a quarter as long, and so on down to 1/64 (a round's pairs and their
    winners are the same as over all pairs: the gathers keep the pairs' order). Returns the
    table and whether every active pair found a slot (False: the table is full)."""
    size, n = table.lo.shape[0], a.shape[0]
    stride = jnp.maximum(size // jnp.maximum(n_rows, 1), 1).astype(jnp.int32)
    h = (a * stride + (_mix(b) & 0x7FFFFFFF) % stride) % size
    # each stage's rounds stop when at most the next stage's length is left (the last, when
    # none is); a table too full for these round limits reports it (the caller grows it).
    # Below a million pairs the stages save little and cost ~1.5 s of compiling per level.
    lengths, stops = _stages(n, 0)
    table, probe, done = _probe_rounds(table, a, b, h, ~active, stops[0],
                                       64 if lengths else 1024)
    placed = jnp.sum(~done) <= stops[0]
    idx = None  # the stage's pairs, as rows of (a, b) (n: none)
    for k, length in enumerate(lengths):
        stop = stops[k + 1]
        rows = jnp.arange(n, dtype=jnp.int32) if idx is None else idx
        idx, = _compress(~done, length, rows, fill=n)
        ic = jnp.minimum(idx, n - 1)
        table, p, done = _probe_rounds(table, a[ic], b[ic], (h[ic] + probe[ic]) % size,
                                       idx == n, stop, 1024 if stop == 0 else 64)
        probe = probe.at[idx].add(p, mode="drop")
        placed = placed & (jnp.sum(~done) <= stop)
    slot = jnp.where(active, (h + probe) % size, size)
    return eqx.tree_at(lambda t: t.weight, table,
                       table.weight.at[slot].add(v, mode="drop")), placed


@functools.partial(jax.jit, static_argnames=("n_coarse", "chunk", "size"))
def _galerkin_table(graph: Graph, P: Interpolation, n_coarse: int, n_chunks: int, chunk: int,
                    size: int):
    """Every term of Pᵀ W P, ``chunk`` terms at a time (``n_chunks · chunk`` at least
    :func:`count_terms`): the diagonal summed per aggregate, the off-diagonal per
    undirected pair (K < L) in a hash table of ``size`` slots. Returns the table's keys
    (−1: empty) and sums, the diagonal, and whether the table held every pair."""
    count, nnz = _pair_terms(graph, P)
    # the pairs with terms, first: one chunk's terms then lie within chunk + 1 consecutive
    # pairs (padded with empty ones past the end, to slice them). Kept: each slot's pair
    # (m0: none) and its first term; a chunk gathers its pairs from the graph (copies of
    # the fine pairs' ends and couplings would bound level 2's peak memory)
    m0 = count.shape[0]
    n = m0 + chunk + 1
    pair, = _compress(count > 0, n, jnp.arange(m0, dtype=jnp.int32), fill=m0)
    count = count.at[pair].get(mode="fill", fill_value=0)
    start = _prefix(count) - count
    total = jnp.sum(count)
    t = jnp.arange(chunk, dtype=start.dtype)

    def one_chunk(c, state):
        table, diag, placed = state
        t0 = c * chunk
        first = jnp.searchsorted(start, t0, side="right") - 1  # the pair holding term t0
        cp, cs = (lax.dynamic_slice_in_dim(x, first, chunk + 1) for x in (pair, start))
        ci, cj, cw = _fine_pair(graph, cp)
        cn = jnp.where(cw > 0, nnz[ci] * nnz[cj], 0)
        # term t0 + t belongs to the chunk's pair whose first term is the last start ≤ it
        at = jnp.where(cn > 0, jnp.maximum(cs - t0, 0), chunk)
        e = _prefix(jnp.zeros((chunk,), jnp.int32).at[at].max(
            jnp.arange(chunk + 1, dtype=jnp.int32), mode="drop"), jnp.maximum)
        ok = t0 + t < total
        local = (t0 + t - cs[e]).astype(jnp.int32)
        nj = jnp.maximum(nnz[cj[e]], 1)
        a, b = local // nj, local % nj
        K, L = P.cols[ci[e], a], P.cols[cj[e], b]
        v = jnp.where(ok, cw[e] * P.vals[ci[e], a] * P.vals[cj[e], b], 0.0)
        # each undirected fine pair stands for w_ij and w_ji: twice on the diagonal, and once
        # per orientation of an off-diagonal coarse pair (both share one table entry)
        diag = diag.at[jnp.where(K == L, K, n_coarse)].add(2.0 * v, mode="drop")
        off = ok & (K != L) & (v > 0)
        table, fits = _insert(table, jnp.minimum(K, L), jnp.maximum(K, L), v, off,
                              P.n_coarse)
        return table, diag, placed & fits

    empty = jnp.full((size,), -1, jnp.int32)
    table = _Table(empty, empty, jnp.zeros((size,), graph.plain.dtype))
    table, diag, placed = lax.fori_loop(
        0, n_chunks, one_chunk,
        (table, jnp.zeros((n_coarse,), graph.plain.dtype), jnp.array(True)))
    return (table.lo, table.hi, table.weight, diag), placed


@functools.partial(jax.jit, static_argnames="n_coarse")
def _coarse_nodes(graph: Graph, P: Interpolation, n_coarse: int):
    """Per aggregate (n_coarse,): volume ``V_K = Σ_i P_iK V_i``, features ``Q_K = Σ_i P_iK
    V_i Q_i / V_K`` (n_coarse, F) and the dropped couplings carried up, ``Σ_i P_iK
    dropped_i``. Needs no table: run before it is filled, so its (N·m)-sized products never
    share memory with it."""
    pv = P.vals * graph.volume[:, None]  # (N, m) P_iK V_i
    rows = P.cols.reshape(-1)
    vol = jax.ops.segment_sum(pv.reshape(-1), rows, n_coarse)
    # one feature at a time: an (N·m,) product per feature, not (N·m, F); the sums' order is
    # the (N·m, F) form's (summing P's columns in turn instead moved ulps that made level 2's
    # seed rounds 3× slower on a 20×480×640 video)
    def add_feature(k, acc):
        x = lax.dynamic_index_in_dim(graph.features, k, axis=1, keepdims=False)
        return lax.dynamic_update_index_in_dim(
            acc, jax.ops.segment_sum((pv * x[:, None]).reshape(-1), rows, n_coarse), k, 1)

    F = graph.features.shape[1]
    feats = lax.fori_loop(0, F, add_feature, jnp.zeros((n_coarse, F), pv.dtype)) / \
        jnp.maximum(vol, _TINY)[:, None]
    below = jax.ops.segment_sum((P.vals * graph.dropped[:, None]).reshape(-1), rows, n_coarse)
    return vol, feats, below


@functools.partial(jax.jit, static_argnames=("n_coarse", "n_used"))
def _coarse_pairs(table_lo, table_hi, table_weight, feats, below, n_coarse: int, n_used: int,
                  alphas, drop):
    """From the filled table of :func:`_galerkin_table`: its used slots gathered, in order,
    into ``n_used`` entries (at least the used count; a table is at most about half full, so
    every array below is smaller than the table), then the cut, the re-weighted couplings and
    which pairs stay (``feats``, ``below``: from :func:`_coarse_nodes`). Sums match the
    table's to the bit: the order is kept, and the empty slots only added zeros."""
    taken = table_lo >= 0
    lo, hi, wc = _compress(taken, n_used, jnp.maximum(table_lo, 0), jnp.maximum(table_hi, 0),
                           jnp.where(taken, table_weight, 0.0))
    used = jnp.arange(n_used) < jnp.sum(taken)
    cut = jax.ops.segment_sum(wc, lo, n_coarse) + jax.ops.segment_sum(wc, hi, n_coarse)
    q = _contrasts(feats)  # per aggregate, then gathered per pair
    contrast = jnp.abs(q[lo] - q[hi])
    wr = wc * jnp.exp(-alphas[0] * contrast[:, 0]) * jnp.exp(-alphas[1] * contrast[:, 1])
    strongest = jnp.maximum(jax.ops.segment_max(wr, lo, n_coarse),
                            jax.ops.segment_max(wr, hi, n_coarse))
    # ties kept: on flat regions (couplings exactly 1) many couplings sit exactly at the
    # threshold, and which side a rounding error put them on changed the whole pyramid
    keep = used & (wr > 0) & (wr >= (drop * _TIES) * jnp.minimum(strongest[lo], strongest[hi]))
    # couplings dropped here or below stay in the cut of the aggregates at their ends
    lost = jnp.where(used & ~keep, wc, 0.0)
    dropped = below + jax.ops.segment_sum(lost, lo, n_coarse) + jax.ops.segment_sum(
        lost, hi, n_coarse)
    return (lo, hi, wr, wc, keep, dropped), cut + below


def _contrasts(feats):
    """(…, 2) the features coarse couplings are re-weighted by: mean intensity and intensity
    standard deviation (from :data:`~octojax.segment.graph.FEATURES`)."""
    std = jnp.sqrt(jnp.maximum(feats[..., 1] - feats[..., 0] ** 2, 0.0))
    return jnp.stack([feats[..., 0], std], axis=-1)


@functools.partial(jax.jit, static_argnames="n_pairs")
def _compact(lo, hi, wr, wc, keep, dropped, diag, vol, feats, n_valid, n_pairs: int) -> Graph:
    """The kept pairs of the table as ``n_pairs`` undirected edges, both directions stored."""
    a, b, u, c = _compress(keep, n_pairs, lo, hi, wr, wc)
    valid = jnp.arange(vol.shape[0]) < n_valid
    return Graph(jnp.concatenate([a, b]), jnp.concatenate([b, a]), jnp.concatenate([u, u]),
                 valid, vol, feats, diag, jnp.concatenate([c, c]), dropped)


def _too_large(what: str) -> InputError:
    return InputError(f"an SWA level has {what}, more than this implementation indexes "
                      "(2³¹): segment in shorter time windows (`window`) or at a smaller "
                      "`scale`.")


@jax.jit
def _coupling_entries(graph: Graph):
    """W as (row, column, coupling) entries (E + N,): every directed edge's plain coupling
    (padding: (0, 0, 0)), then the internal couplings on the diagonal."""
    i = jnp.arange(graph.n_nodes, dtype=jnp.int32)
    return (jnp.concatenate([graph.src, i]), jnp.concatenate([graph.dst, i]),
            jnp.concatenate([graph.plain, graph.internal]))


class GalerkinSums(eqx.Module):
    """Pᵀ W P summed, before the coarse graph is made of it (:func:`galerkin_sums`): the
    coarse pairs' keys ``lo < hi`` (S,) (``lo`` −1: an unused slot) and summed couplings
    ``weight`` (S,), in the hash table's slots or the sparse product's entries;
    per aggregate (n_coarse,) ``diag`` (the internal coupling), ``volume``, ``features``
    (n_coarse, F) and the dropped couplings carried up, ``below``; ``n_real`` the real
    aggregates."""

    lo: Int[Array, " S"]
    hi: Int[Array, " S"]
    weight: Float[Array, " S"]
    diag: Float[Array, " Nc"]
    volume: Float[Array, " Nc"]
    features: Float[Array, "Nc F"]
    below: Float[Array, " Nc"]
    n_real: Int[Array, ""]


@dataclass
class HostOperands:
    """What scipy's Galerkin product needs, on the host and detached from the device's fine
    graph and P (which the caller can then free): ``W`` (N, N) CSR, the plain couplings and
    the internal ones on the diagonal; ``P`` (N, n_coarse) CSR; ``nodes``, the aggregates'
    (volume, features, below) from :func:`_coarse_nodes`; ``n_real`` the real aggregates.
    :func:`scipy_sums` consumes W and P (sets them to None) to free them as it goes."""

    W: sparse.csr_array | None
    P: sparse.csr_array | None
    nodes: tuple
    n_real: Array


def host_operands(graph: Graph, P: Interpolation, n_coarse: int,
                  P_host: sparse.csr_array | None = None) -> HostOperands:
    """Host: the :class:`HostOperands` of one level (``P_host``: P as
    :func:`interpolation_matrix` makes it, if the caller has it)."""
    N = graph.n_nodes
    # the aggregates first, so that their (N·m)-sized products and W are not held together
    nodes = jax.block_until_ready(_coarse_nodes(graph, P, n_coarse))
    P_host = interpolation_matrix(P, n_coarse) if P_host is None else P_host
    r, c, v = (np.asarray(x) for x in _coupling_entries(graph))  # views of the device's
    W = sparse.coo_array((v, (r, c)), shape=(N, N)).tocsr()  # padding's zeros summed
    return HostOperands(W, P_host, nodes, P.n_coarse)


def scipy_sums(ops: HostOperands) -> GalerkinSums:
    """Host: :class:`GalerkinSums` by scipy's sparse products, ``W P`` then ``Pᵀ (W P)``
    (Gustavson's row by row: a dense accumulator per row, no hashing), each in blocks of
    rows on threads, summed in float64 and rounded once to W's dtype *(so float32 sums do
    not depend on the order they are added in: the pyramid's choices turn on ulps —
    README)*. The pairs K < L come in order (``lo`` −1 past them, padded to a bucketed
    length: one compilation for similar levels). Each array is freed as soon as it is used
    up (level 1 of a 20 × 480 × 640 video holds ~50 M entries of each product)."""
    W, P64, ops.W, ops.P = ops.W, ops.P.astype(np.float64, copy=False), None, None
    dtype, n_coarse = W.dtype, P64.shape[1]
    threads = host_threads(W.shape[0])
    with ThreadPoolExecutor(threads) as pool:
        # W's blocks are widened to float64 one at a time
        parts = in_blocks(lambda rows, B=P64: rows.astype(np.float64, copy=False) @ B, W,
                          pool, threads)
        del W
        WP = stacked(parts)
        PT = P64.T.tocsr()
        del P64
        parts = in_blocks(lambda rows, B=WP: rows @ B, PT, pool, threads)
    del WP, PT
    firsts = np.cumsum([0] + [part.shape[0] for part in parts])  # each block's first row

    def rows(k):
        return np.repeat(np.arange(firsts[k], firsts[k + 1], dtype=np.int32),
                         np.diff(parts[k].indptr))

    # (each block's rows are made again below rather than kept: an int32 per entry)
    upper = [rows(k) < part.indices for k, part in enumerate(parts)]
    counts = [int(np.count_nonzero(up)) for up in upper]
    if sum(counts) >= _INDEXED:
        raise _too_large(f"{sum(counts)} coarse couplings")
    size = bucket(sum(counts), 1 << 12, fine=True)
    lo, hi = np.full(size, -1, np.int32), np.zeros(size, np.int32)
    weight, diag = np.zeros(size, dtype), np.zeros(n_coarse, dtype)
    at = 0
    for k, part in enumerate(parts):
        up, n = upper[k], counts[k]
        lo[at:at + n], hi[at:at + n], weight[at:at + n] = rows(k)[up], part.indices[up], \
            part.data[up]
        diag[firsts[k]:firsts[k + 1]] = part.diagonal(k=firsts[k])
        parts[k] = upper[k] = None  # used up
        at += n
    lo, hi, weight, diag = (jnp.asarray(x) for x in (lo, hi, weight, diag))
    return GalerkinSums(lo, hi, weight, diag, *ops.nodes, ops.n_real)


def galerkin_method(method: str, graph: Graph) -> str:
    """``"scipy"`` or ``"table"``: how :func:`galerkin_sums` sums a level's product for
    ``method`` (:data:`GALERKIN_METHODS`; ``"auto"``: scipy when the graph lives on a
    CPU)."""
    if method not in GALERKIN_METHODS:
        raise InputError(f"Galerkin `method` must be one of {GALERKIN_METHODS}; got "
                         f"{method!r}.")
    if method == "auto":
        devices = graph.src.devices() if isinstance(graph.src, jax.Array) else ()  # numpy: host
        return "scipy" if all(d.platform == "cpu" for d in devices) else "table"
    return method


def galerkin_sums(graph: Graph, P: Interpolation, n_coarse: int, chunk: int = 1 << 21,
                  table: int | None = None, method: str = "auto",
                  P_host: sparse.csr_array | None = None) -> GalerkinSums:
    """Every term ``w_ij P_iK P_jL`` of the plain couplings' Pᵀ W P summed per coarse pair,
    and the aggregates' volumes ``V_K = Σ_i P_iK V_i`` and features ``Q_K = Σ_i P_iK V_i
    Q_i / V_K`` (host function; the first half of :func:`galerkin`, the only one that needs
    the fine graph and P — the caller can free them before :func:`coarse_graph`).

    ``method`` (:data:`GALERKIN_METHODS`): ``"table"`` — jitted, on any device: each
    undirected edge's terms, ``chunk`` at a time, coalesced in one hash table filled in
    parallel rounds (memory follows the distinct coarse pairs, not the terms; ``table``:
    its initial number of slots, by default about twice the fine pairs, doubled until every
    pair fits) *(no sort: XLA's CPU sort is ~10× slower)*; ``"scipy"`` — on the host,
    :func:`scipy_sums` of :func:`host_operands` (``P_host``: P as
    :func:`interpolation_matrix` makes it, if the caller has it); ``"auto"`` — scipy when
    the graph lives on a CPU, where XLA's scatters run on one core: levels 1–4 of a
    20 × 480 × 640 video summed in 15 s instead of 36 s on 2 cores (README). Both give the
    same pairs, their sums the same to rounding (another order).
    """
    if galerkin_method(method, graph) == "scipy":
        return scipy_sums(host_operands(graph, P, n_coarse, P_host))
    vol, feats, below = _coarse_nodes(graph, P, n_coarse)
    n_terms, approx, n_fine = count_terms(graph, P)
    if float(approx) > _INDEXED - 2 * chunk:  # term positions are int32
        raise _too_large(f"{float(approx):.3g} coupling terms")
    n_terms, n_fine = int(n_terms), int(n_fine)
    chunk = min(bucket(n_terms, 1 << 12), chunk)
    n_chunks = -(-max(n_terms, 1) // chunk)
    # distinct coarse pairs: at most the terms, and measured 0.3–1.3× the fine pairs; a
    # table at most about half full keeps probing short. One too small is doubled.
    size = bucket(min(n_terms, 2 * n_fine) + n_coarse, 1 << 12, fine=True) \
        if table is None else table
    while True:
        (lo, hi, weight, diag), placed = _galerkin_table(graph, P, n_coarse, n_chunks, chunk,
                                                         size)
        if bool(placed):
            return GalerkinSums(lo, hi, weight, diag, vol, feats, below, P.n_coarse)
        if size > 4 * n_terms:  # at most a quarter full, yet not placed: cannot happen
            raise RuntimeError(f"Galerkin hash table of {size} slots could not hold the "
                               f"pairs of {n_terms} terms; please report this.")
        size *= 2


def coarse_graph(sums: GalerkinSums, alpha_intensity: float = 20.0, drop: float = 0.0,
                 alpha_std: float = 0.0) -> tuple[Graph, Float[Array, " Nc"]]:
    """The coarse graph (padded to the sums' n_coarse nodes) and each aggregate's cut, from
    :func:`galerkin_sums` (host function; the second half of :func:`galerkin`)."""
    alphas = jnp.asarray([alpha_intensity, alpha_std], sums.weight.dtype)
    n_used = bucket(int(jnp.sum(sums.lo >= 0)), 1 << 13, fine=True)
    (lo, hi, wr, wc, keep, dropped), cut = _coarse_pairs(
        sums.lo, sums.hi, sums.weight, sums.features, sums.below, sums.diag.shape[0], n_used,
        alphas, drop)
    n_pairs = bucket(int(jnp.sum(keep)), 1 << 13, fine=True)
    return _compact(lo, hi, wr, wc, keep, dropped, sums.diag, sums.volume, sums.features,
                    sums.n_real, n_pairs), cut


def galerkin(graph: Graph, P: Interpolation, n_coarse: int, alpha_intensity: float = 20.0,
             drop: float = 0.0, alpha_std: float = 0.0, chunk: int = 1 << 21,
             table: int | None = None, method: str = "auto"
             ) -> tuple[Graph, Float[Array, " Nc"]]:
    """The coarse graph (padded to ``n_coarse`` nodes) and each aggregate's cut:
    :func:`galerkin_sums` then :func:`coarse_graph`.

    Couplings ``W_c = Pᵀ W P`` of the plain couplings; the off-diagonal goes to edges, the
    diagonal to ``internal``; ``cut`` (Nc,) = ``Σ_{L≠K} W_KL`` for the saliency. The
    returned graph's ``weight`` is ``plain · exp(−alpha_intensity |ΔQ_intensity| −
    alpha_std |Δσ_I|)`` (§3.1's re-weighting; σ_I the intensity's standard deviation inside
    the aggregate) *(ours: applied to the plain product at each level, not compounded over
    levels — compounded, small differences in mean intensity along a shaded arm cut it into
    isolated pieces)*, and a coupling weaker than ``drop`` × the strongest of both its ends
    is dropped *(ours: keeps coarse graphs sparse in 3D, where Galerkin products fill in)*;
    ``alpha_intensity = alpha_std = drop = 0`` gives Pᵀ W P itself. The dropped couplings
    are summed per aggregate into ``dropped`` and carried up (``Pᵀ dropped``); ``cut``
    counts them, so Γ does not fall to 0 for an aggregate whose weak couplings were dropped
    *(ours: they would be cut, or internal to a coarser aggregate; we count them as cut)*.
    ``chunk``, ``table``, ``method``: as :func:`galerkin_sums`.
    """
    return coarse_graph(galerkin_sums(graph, P, n_coarse, chunk, table, method),
                        alpha_intensity, drop, alpha_std)


def bucket(n: int, least: int = 8, fine: bool = False) -> int:
    """The padded size for n entries: the next power of two, at least ``least`` (a power of
    two) — small levels then share their shapes, and compile once. ``fine``: the next of
    4, 5, 6, 7 × a power of two instead (at most 25 % padding, for the largest arrays)."""
    p = max(1 << int(np.ceil(np.log2(max(n, 1)))), least)
    if fine and p > least:
        step = p // 8
        return max(-(-n // step) * step, p // 2)
    return p


@jax.jit
def saliency(graph: Graph, cut: Float[Array, " N"]) -> Float[Array, " N"]:
    """Γ per aggregate (§3.1): cut / internal coupling, ``Σ_{L≠K} W_KL / (0.5 W_KK)``, from
    a level ≥ 1 (``cut``: from :func:`galerkin`, of the plain couplings before re-weighting,
    the dropped ones included; the graph's own edges lack those). Equals
    ``uᵀ W (1 − u) / (0.5 uᵀ W u)`` on the finest graph with u the aggregate's memberships
    (``uᵀ L u`` when they are 0/1). Low Γ = salient. Padding nodes and aggregates without
    internal coupling get +inf."""
    ok = graph.valid & (graph.internal > _TINY)
    return jnp.where(ok, cut / jnp.where(ok, 0.5 * graph.internal, 1.0), jnp.inf)


@jax.jit
def normalized_saliency(graph: Graph, cut: Float[Array, " N"]) -> Float[Array, " N"]:
    """Γ · V^(1/3): for a compact space-time blob the cut grows as V^(2/3) and the internal
    coupling as V, so this compares aggregates of different sizes and levels."""
    return saliency(graph, cut) * jnp.cbrt(jnp.maximum(graph.volume, 0.0))
