"""Accuracy against ground truth (NumPy, host side): curves in 2D or 3D.

Conventions: curves are (n, D) arrays ordered base → tip; truths are dense polylines (m, D).
"""

from __future__ import annotations

import numpy as np


def _project_onto_polyline(points, polyline):
    """For points (n, D): distance to a polyline (m, D) and the arc length of the nearest
    point on it. Returns (distance (n,), arc (n,))."""
    a = polyline[:-1]
    ab = polyline[1:] - a
    ab2 = np.maximum(np.sum(ab * ab, -1), 1e-300)
    ap = points[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab[None], -1) / ab2, 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab[None], axis=-1)  # (n, m-1)
    k = np.argmin(d, axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.sqrt(ab2))])
    rows = np.arange(len(points))
    return d[rows, k], s[k] + t[rows, k] * np.sqrt(ab2[k])


def curve_distances(curve, truth) -> np.ndarray:
    """Distance (n,) from each point of a curve (n, D) to the true polyline (m, D)."""
    return _project_onto_polyline(np.asarray(curve, float), np.asarray(truth, float))[0]


def curve_errors(curve, truth) -> dict[str, float]:
    """Errors of a curve (n, D) against the true polyline (m, D), both base → tip.

    median, p95, max : distance from the curve's points to the true polyline;
    base, tip : distance between the curve's end points and the true ones;
    coverage : the share of the true arc length between the curve's ends (projected onto the
        truth); ordered : whether the curve's base projects before its tip on the truth.
    Every value is NaN when the curve holds NaN (a frame without a curve).
    """
    curve = np.asarray(curve, float)
    truth = np.asarray(truth, float)
    if not np.all(np.isfinite(curve)):
        keys = ("median", "p95", "max", "base", "tip", "coverage")
        return {k: float("nan") for k in keys} | {"ordered": False}
    d, s = _project_onto_polyline(curve, truth)
    length = float(np.sum(np.linalg.norm(np.diff(truth, axis=0), axis=-1)))
    return {
        "median": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
        "max": float(d.max()),
        "base": float(np.linalg.norm(curve[0] - truth[0])),
        "tip": float(np.linalg.norm(curve[-1] - truth[-1])),
        "coverage": float((s[-1] - s[0]) / length),
        "ordered": bool(s[-1] > s[0]),
    }
