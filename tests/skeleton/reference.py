"""The same discrete Poisson system, assembled on the mask's pixels and solved by SciPy."""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl


def spsolve_poisson(mask, rhs=None):
    """U with 4u_i − Σ_{neighbours in mask} u_j = f_i on the mask, 0 elsewhere: (H, W)."""
    mask = np.asarray(mask, bool)
    H, W = mask.shape
    ii = np.flatnonzero(mask)
    n = len(ii)
    idx = -np.ones(H * W, np.int64)
    idx[ii] = np.arange(n)
    ys, xs = np.divmod(ii, W)
    rows, cols, vals = [np.arange(n)], [np.arange(n)], [np.full(n, 4.0)]
    for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        y2, x2 = ys + dy, xs + dx
        ok = (y2 >= 0) & (y2 < H) & (x2 >= 0) & (x2 < W)
        j = np.full(n, -1)
        j[ok] = idx[y2[ok] * W + x2[ok]]
        k = j >= 0
        rows.append(np.arange(n)[k])
        cols.append(j[k])
        vals.append(np.full(int(k.sum()), -1.0))
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n))
    f = np.ones(n) if rhs is None else np.asarray(rhs, float).ravel()[ii]
    U = np.zeros(H * W)
    if n:
        U[ii] = spl.spsolve(A, f)
    return U.reshape(H, W)
