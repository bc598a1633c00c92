"""Host-side sparse products (scipy) in blocks of rows on threads: the labels' top-down
products (:mod:`octojax.segment.pyramid`) and, on a CPU, the Galerkin product's
(:func:`octojax.segment.coarsen.galerkin_sums`). scipy and numpy release the GIL, so the
blocks run in parallel."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy import sparse

BLOCK = 1_000_000
"""The most rows one block holds (its temporaries are a block's)."""


def host_threads(n: int) -> int:
    """Threads for products over n rows (or voxels): one per core (at most 8) from 100 000
    on, one below."""
    return max(1, min(os.cpu_count() or 1, 8, n // 100_000))


def in_blocks(f, M: sparse.csr_array, pool: ThreadPoolExecutor, threads: int) -> list:
    """``[f(M[a:b]), …]`` over runs of M's rows, on ``pool``: one run for one thread, else at
    least one per thread and at most :data:`BLOCK` rows each."""
    n = M.shape[0]
    blocks = max(threads, -(-n // BLOCK)) if threads > 1 and n > 1 else 1
    if blocks == 1:
        return [f(M)]
    cuts = np.linspace(0, n, blocks + 1).astype(np.int64)
    return list(pool.map(lambda a, b: f(M[a:b]), cuts[:-1], cuts[1:]))


def stacked(parts: list) -> sparse.csr_array:
    """Row blocks (CSR, as :func:`in_blocks` returns them) stacked into one matrix; the
    list is emptied, each block freed once copied (the blocks and the whole are not held
    together)."""
    if len(parts) == 1:
        return parts.pop()
    nnz = sum(part.nnz for part in parts)
    n, width = sum(part.shape[0] for part in parts), parts[0].shape[1]
    index = np.int32 if max(nnz, width) < 2**31 else np.int64
    indptr, indices = np.zeros(n + 1, index), np.empty(nnz, index)
    data = np.empty(nnz, np.result_type(*(part.dtype for part in parts)))
    row = at = 0
    while parts:
        part = parts.pop(0)
        rows, k = part.shape[0], part.nnz
        indptr[row + 1:row + rows + 1] = part.indptr[1:] + at
        indices[at:at + k], data[at:at + k] = part.indices, part.data
        row, at = row + rows, at + k
        del part
    return sparse.csr_array((data, indices, indptr), shape=(n, width))

