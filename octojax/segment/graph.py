"""Weighted graphs for SWA (paper §3.1): the finest graph of a (T, H, W) volume, and the
sparse operations coarsening needs, with static (padded) sizes.

A :class:`Graph` stores every undirected edge in both directions (``src → dst``), so sums over
a node's neighbours are one ``segment_sum`` over ``src``: the first half of the edges holds
each undirected edge once with ``src < dst``, the second half the same edges reversed.
Padding edges have weight 0; padding nodes have ``valid`` False and volume 0.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from octojax.errors import InputError

#: aggregate features, volume-weighted means over the voxels of an aggregate
FEATURES = ("intensity", "intensity2", "x", "y", "t")


class Graph(eqx.Module):
    """A graph of N (padded) nodes and E (padded) directed edges.

    src, dst : (E,) int32 edge ends; weight : (E,) couplings (0 on padding), re-weighted by
    the aggregates' features — seeds and interpolation use these; plain : (E,) the same
    couplings before this level's re-weighting — the Galerkin product sums these;
    valid : (N,) real nodes; volume : (N,) voxels per node (Σ of fine volumes);
    features : (N, 5) means of :data:`FEATURES` over the node's voxels; internal : (N,) the
    coupling inside each aggregate (the diagonal of the Galerkin product; 0 for voxels);
    dropped : (N,) the coupling to other nodes that sparsification removed, at this level or
    below (0 for voxels; it still counts in the node's cut).
    """

    src: Int[Array, " E"]
    dst: Int[Array, " E"]
    weight: Float[Array, " E"]
    valid: Bool[Array, " N"]
    volume: Float[Array, " N"]
    features: Float[Array, "N 5"]
    internal: Float[Array, " N"]
    plain: Float[Array, " E"]
    dropped: Float[Array, " N"]

    @property
    def n_nodes(self) -> int:
        return self.valid.shape[0]

    def degree(self) -> Float[Array, " N"]:
        """Σ_j w_ij per node (N,)."""
        return jax.ops.segment_sum(self.weight, self.src, self.n_nodes)


def voxel_graph(volume: Float[Array, "T H W"], alpha: float = 10.0) -> Graph:
    """The finest graph of a (T, H, W) volume of intensities in [0, 1] (§3.1): one node per
    voxel (index ``(t·H + y)·W + x``), 6-connected, couplings ``exp(−alpha |I_i − I_j|)``,
    every node with volume 1."""
    volume = jnp.asarray(volume)
    if volume.ndim != 3:
        raise InputError(f"`volume` must have shape (T, H, W); got {volume.shape}.")
    if not jnp.issubdtype(volume.dtype, jnp.floating):  # the couplings take its dtype
        raise InputError(f"`volume` must hold float intensities in [0, 1]; got dtype "
                         f"{volume.dtype} (for 8-bit frames, give volume / 255).")
    if volume.dtype.itemsize < 4:  # float16's range cannot hold the seeds' tie-break hash
        volume = volume.astype(jnp.float32)
    return _voxel_graph(volume, alpha)


@jax.jit
def _voxel_graph(volume, alpha):
    T, H, W = volume.shape
    N = T * H * W
    idx = jnp.arange(N, dtype=jnp.int32).reshape(T, H, W)
    I = volume.reshape(-1)
    los, his, oks = [], [], []
    for axis in range(3):
        n = volume.shape[axis]
        lo = jax.lax.slice_in_dim(idx, 0, n - 1, axis=axis) if n > 1 else None
        hi = jax.lax.slice_in_dim(idx, 1, n, axis=axis) if n > 1 else None
        # fixed size per axis (N edges, the missing last slice padded) keeps E = 6 N
        a = jnp.full((N,), 0, jnp.int32)
        b = jnp.full((N,), 0, jnp.int32)
        ok = jnp.zeros((N,), bool)
        if lo is not None:
            m = lo.size
            a = a.at[:m].set(lo.reshape(-1))
            b = b.at[:m].set(hi.reshape(-1))
            ok = ok.at[:m].set(True)
        los.append(a)
        his.append(b)
        oks.append(ok)
    src, dst, ok = jnp.concatenate(los + his), jnp.concatenate(his + los), jnp.concatenate(oks * 2)
    w = jnp.where(ok, jnp.exp(-alpha * jnp.abs(I[src] - I[dst])), 0.0).astype(volume.dtype)
    tt, yy, xx = jnp.meshgrid(jnp.arange(T), jnp.arange(H), jnp.arange(W), indexing="ij")
    feats = jnp.stack([I, I * I, xx.reshape(-1), yy.reshape(-1), tt.reshape(-1)], axis=1)
    return Graph(src, dst, w, jnp.ones((N,), bool), jnp.ones((N,), volume.dtype),
                 feats.astype(volume.dtype), jnp.zeros((N,), volume.dtype), w,
                 jnp.zeros((N,), volume.dtype))


def dense_weights(graph: Graph, plain: bool = False) -> np.ndarray:
    """The (N, N) coupling matrix of a small graph (``plain``: before re-weighting), on the
    host (tests, inspection), with the internal couplings on the diagonal."""
    W = np.zeros((graph.n_nodes,) * 2)
    w = graph.plain if plain else graph.weight
    np.add.at(W, (np.asarray(graph.src), np.asarray(graph.dst)), np.asarray(w))
    W[np.diag_indices_from(W)] += np.asarray(graph.internal)
    return W
