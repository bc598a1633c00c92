"""Accuracy against ground truth (NumPy, host side): curves in 2D or 3D.

Conventions: curves are (n, D) arrays ordered base → tip; truths are dense polylines (m, D).
"""

from __future__ import annotations

import numpy as np
import skimage.graph


def _project_onto_polyline(points, polyline):
    """For points (n, D): distance to a polyline (m, D), the arc length of the nearest point
    on it, and that point. Returns (distance (n,), arc (n,), nearest (n, D))."""
    a = polyline[:-1]
    ab = polyline[1:] - a
    ab2 = np.maximum(np.sum(ab * ab, -1), 1e-300)
    ap = points[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab[None], -1) / ab2, 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab[None], axis=-1)  # (n, m-1)
    k = np.argmin(d, axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.sqrt(ab2))])
    rows = np.arange(len(points))
    tk = t[rows, k]
    return d[rows, k], s[k] + tk * np.sqrt(ab2[k]), a[k] + tk[:, None] * ab[k]


def nearest_on_polyline(points, polyline) -> np.ndarray:
    """The nearest point (n, D) on a polyline (m, D) to each of points (n, D)."""
    return _project_onto_polyline(np.asarray(points, float), np.asarray(polyline, float))[2]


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
    d, s, _ = _project_onto_polyline(curve, truth)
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


def silhouette_ends(mask) -> tuple[np.ndarray, np.ndarray]:
    """The two ends (x, y) of an elongated silhouette (H, W) bool: a double sweep of geodesic
    distances inside it (the farthest pixel from any pixel, then the farthest from that)."""
    mask = np.asarray(mask, bool)
    cost = np.where(mask, 1.0, np.inf)
    a = tuple(np.argwhere(mask)[0])
    for _ in range(2):
        dist, _ = skimage.graph.MCP_Geometric(cost).find_costs([a])
        dist[~mask] = -1
        b = np.unravel_index(np.argmax(dist), mask.shape)
        a, first = b, a
    return np.array(first[::-1], float), np.array(a[::-1], float)


def end_to_end_error(curve, mask) -> float:
    """How far (px) a curve (n, 2) falls short of running end to end in its silhouette: the
    larger of its two end distances to :func:`silhouette_ends`, in the better orientation."""
    c, (e1, e2) = np.asarray(curve, float), silhouette_ends(mask)
    return float(min(max(np.linalg.norm(c[0] - e1), np.linalg.norm(c[-1] - e2)),
                     max(np.linalg.norm(c[0] - e2), np.linalg.norm(c[-1] - e1))))


def _pooled(d) -> dict[str, float]:
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(d)), "p95": float(np.percentile(d, 95))}


def mask_iou(masks, truth) -> np.ndarray:
    """Intersection over union per frame of two (..., H, W) bool stacks → (...); 1.0 where both
    are empty (:func:`evaluate` leaves such frames out of its mean)."""
    masks, truth = np.asarray(masks, bool), np.asarray(truth, bool)
    inter = np.sum(masks & truth, axis=(-2, -1))
    union = np.sum(masks | truth, axis=(-2, -1))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def _listed(frames) -> str:
    """Frame numbers for a message: the first five, and how many in all."""
    f = [int(x) for x in frames]
    return ", ".join(map(str, f[:5])) + (f" … ({len(f)} frames)" if len(f) > 5 else "")


def _true_curves(truth: dict, key: str, frames: np.ndarray, n_views: int | None = None):
    """The truth's curves at the result's frames: backbone3d (T', m, 3) → (T, m, 3) when
    ``n_views`` is None, else backbone2d (V, T', m, 2) → (V, T, m, 2); a ValueError naming
    what does not fit (shape, views, frames, NaN/inf, a 3D curve of length 0)."""
    a = np.asarray(truth[key])
    want, D, lead = ("(T', m, 3)", 3, 1) if n_views is None else ("(V, T', m, 2)", 2, 2)
    if (a.ndim != lead + 2 or a.shape[-1] != D or a.shape[-2] < 2
            or not np.issubdtype(a.dtype, np.number)):
        raise ValueError(f"the truth's {key} has shape {a.shape} ({a.dtype}), not {want}: "
                         "numbers, m >= 2 points per curve, base → tip.")
    if n_views is None and frames.max() >= len(a):
        raise ValueError(f"the result has frame {frames.max()} but the truth only {len(a)}"
                         " frames.")
    if n_views is not None and (frames.max() >= a.shape[1] or len(a) != n_views):
        raise ValueError(f"the truth's {key} has shape {a.shape}, but the result has "
                         f"{n_views} views and frame {frames.max()}.")
    a = a[..., frames, :, :].astype(float)
    for v, ok in enumerate(np.isfinite(a).all(axis=(-2, -1)).reshape(-1, len(frames))):
        if not ok.all():
            where = "" if n_views is None else f" in view {v}"
            raise ValueError(f"the truth's {key} holds NaN or inf{where} at frame(s) "
                             f"{_listed(frames[~ok])}: the figures need a whole true curve at "
                             "every frame of the result; give a truth without gaps there, or "
                             "evaluate a result of the annotated frames only.")
    if n_views is None:
        zero = np.sum(np.linalg.norm(np.diff(a, axis=1), axis=-1), axis=1) <= 0
        if zero.any():
            raise ValueError(f"the truth's {key} has length 0 at frame(s) "
                             f"{_listed(frames[zero])} (all its points coincide).")
    return a


def evaluate(result: dict, truth: dict) -> dict:
    """Accuracy of a run (arrays as :func:`octojax.io.results.read_result` gives) against a
    truth (as ``octojax synth`` writes: backbone3d (T', m, 3), backbone2d (V, T', m, 2), masks
    (V, T', H, W); m points per curve, base → tip, any m >= 2; frames matched by the result's
    ``frame`` indices, so the truth must cover frames 0 … max(frame) of the video files).

    Returns a dict: ``backbone3d`` (median, p95 of the distances from the result's valid
    points to the true curve, in world units and as % of the true length, pooled over all
    frames), ``tip`` / ``base`` (median, over the frames with a 3D backbone, of the distance
    between the curve's end point and the true one, valid or not; world units and %),
    ``length`` (median |length error| over those frames, and %), ``valid_frames`` (the
    fraction of the result's frames with a 3D backbone), ``valid_points`` (the fraction of
    valid points over all frames), ``frames`` (the result's frame count), ``backbone2d`` (per
    view: median, p95 px, pooled over the valid 2D points), ``iou`` (per view: mean silhouette
    IoU over the frames where the truth's or the result's silhouette is not empty; NaN where
    there is none). A figure without any frame to cover is NaN.

    A ValueError names a truth that does not fit the result: another shape, fewer frames or
    views, NaN/inf at one of the result's frames, a 3D curve of length 0.
    """
    frames = np.asarray(result["frame"]).astype(int).reshape(-1)
    if frames.size == 0:
        raise ValueError("the result has no frames; there is nothing to evaluate.")
    if frames.min() < 0:
        raise ValueError(f"the result has frame {frames.min()}; its frames must be indices "
                         "(0 and up) in the video files, as octojax track writes them.")
    t3 = _true_curves(truth, "backbone3d", frames)
    P, ok = np.asarray(result["points3d"], float), np.asarray(result["valid3d"], bool)
    T = len(frames)
    dists, rel, tips, bases, lengths = [], [], [], [], []
    for f in range(T):
        L = float(np.sum(np.linalg.norm(np.diff(t3[f], axis=0), axis=-1)))
        if not ok[f].any():
            continue
        d = curve_distances(P[f][ok[f]], t3[f])
        dists.append(d)
        rel.append(d / L * 100)
        c = P[f]
        tips.append((np.linalg.norm(c[-1] - t3[f][-1]), L))
        bases.append((np.linalg.norm(c[0] - t3[f][0]), L))
        est = float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=-1)))
        lengths.append((abs(est - L), L))

    def ends(pairs):
        if not pairs:
            return {"median": float("nan"), "median_percent": float("nan")}
        a = np.asarray(pairs)
        return {"median": float(np.median(a[:, 0])),
                "median_percent": float(np.median(a[:, 0] / a[:, 1] * 100))}

    pooled = _pooled(np.concatenate(dists) if dists else [])
    pooled_rel = _pooled(np.concatenate(rel) if rel else [])
    out = {
        "backbone3d": {"median": pooled["median"], "p95": pooled["p95"],
                       "median_percent": pooled_rel["median"], "p95_percent": pooled_rel["p95"]},
        "tip": ends(tips), "base": ends(bases), "length": ends(lengths),
        "valid_frames": float(np.mean(np.any(ok, axis=1))), "valid_points": float(np.mean(ok)),
        "frames": T,
    }
    if "backbone2d" in truth and "points2d" in result:
        p2, ok2 = np.asarray(result["points2d"], float), np.asarray(result["valid2d"], bool)
        t2 = _true_curves(truth, "backbone2d", frames, len(p2))
        out["backbone2d"] = []
        for v in range(p2.shape[0]):
            d = [curve_distances(p2[v, f][ok2[v, f]], t2[v, f]) for f in range(T)
                 if ok2[v, f].any()]
            out["backbone2d"].append(_pooled(np.concatenate(d) if d else []))
    if "masks" in truth and "masks" in result:
        rm, tm = np.asarray(result["masks"], bool), np.asarray(truth["masks"])
        if rm.ndim != 4 or rm.shape[1] != T:
            raise ValueError(f"the result's masks have shape {rm.shape}, not (V, {T}, H, W) for"
                             f" its {T} frames: its silhouettes.npz is another run's; run "
                             "octojax track again.")
        if tm.ndim != 4 or frames.max() >= tm.shape[1] or len(tm) != len(rm):
            raise ValueError(f"the truth's masks has shape {tm.shape}, but the result has "
                             f"{len(rm)} views and frame {frames.max()}.")
        tm = tm[:, frames].astype(bool)
        if tm.shape[2:] != rm.shape[2:]:
            raise ValueError(f"the truth's masks are {tm.shape[3]}×{tm.shape[2]} images, the "
                             f"result's {rm.shape[3]}×{rm.shape[2]}.")
        out["iou"] = []
        for v in range(len(rm)):  # frames without an arm in either silhouette left out
            iou = mask_iou(rm[v], tm[v])[np.any(rm[v] | tm[v], axis=(-2, -1))]
            out["iou"].append(float(np.mean(iou)) if iou.size else float("nan"))
    return out


def accuracy_tables(report: dict, names) -> tuple[list[tuple], list[tuple]]:
    """:func:`evaluate`'s figures as table rows, for the CLI and the report: the 3D rows
    (error, world units, % of arm length) and the per-view 2D rows (view, 2D median px,
    2D p95 px, silhouette IoU, "-" where undefined; empty without 2D backbone or IoU
    figures)."""
    def f(x, digits=2):  # "-" where undefined: NaN, or null as evaluation.json stores it
        return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"

    b3, tip, base, length = (report[k] for k in ("backbone3d", "tip", "base", "length"))
    rows3d = [("backbone, median", f(b3["median"]), f(b3["median_percent"])),
              ("backbone, 95th percentile", f(b3["p95"]), f(b3["p95_percent"])),
              ("tip, median", f(tip["median"]), f(tip["median_percent"])),
              ("base, median", f(base["median"]), f(base["median_percent"])),
              ("length error, median", f(length["median"]), f(length["median_percent"]))]
    b2, iou = report.get("backbone2d") or [], report.get("iou") or []
    rows2d = [(names[v] if v < len(names) else f"view {v}",
               *((f(b2[v]["median"]), f(b2[v]["p95"])) if v < len(b2) else ("-", "-")),
               f(iou[v], 3) if v < len(iou) else "-")
              for v in range(max(len(b2), len(iou)))]
    return rows3d, rows2d
