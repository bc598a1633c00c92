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
    """Row blocks (CSR, as :func:`in_blocks` returns them) stacked into one matrix."""
    return parts[0] if len(parts) == 1 else sparse.vstack(parts, format="csr")

