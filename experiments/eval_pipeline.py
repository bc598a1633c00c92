"""The whole pipeline on the synthetic benchmark (issue 7's acceptance), with the naive
alternative beside it.

Run from the repository root::

    python experiments/eval_pipeline.py [--frames 20] [--seed 0] [--difficulty medium]

For each movement preset, ``octojax.demo.run_demo`` renders 2 views × F frames at 640×480,
writes the recording, tracks it with default settings (silhouettes: the renderer's, standing
in for SWA) and evaluates it against the truth. Printed per preset: 3D backbone error (median
and 95th percentile of point distances, % of the true arm length), median tip and base error,
valid frames, and the stage timings (wall, compile, warm).

Baseline, on the same 2D backbones: what a user without epipolar matching would do — pair the
i-th point of each view's curve (both resampled evenly in arc length) and triangulate the pairs
with the same DLT. Its error shows what the matching (§3.3) buys.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from octojax.demo import run_demo
from octojax.geometry import triangulate
from octojax.io import read_calibration, read_npz
from octojax.io.results import read_result
from octojax.metrics import curve_distances


def naive_error(out, truth):
    """Point i of view 0 with point i of view 1, triangulated; % of length (median, p95)."""
    res = read_result(out / "result")
    rig = read_calibration(out / "scene" / "calibration.toml")
    p2 = jnp.asarray(np.moveaxis(res["points2d"], 0, 2))  # (T, N, V, 2)
    X = np.asarray(triangulate(rig.P, rig.undistort_points(p2)))
    rel = []
    for f in range(X.shape[0]):
        t = truth["backbone3d"][res["frame"][f]]
        if np.all(np.isfinite(X[f])):
            L = np.sum(np.linalg.norm(np.diff(t, axis=0), axis=-1))
            rel.append(curve_distances(X[f], t) / L * 100)
    rel = np.concatenate(rel)
    return float(np.median(rel)), float(np.percentile(rel, 95))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--difficulty", default="medium")
    args = ap.parse_args()
    rows = []
    for preset in ("reach", "curl", "swing"):
        with tempfile.TemporaryDirectory() as d:
            out = Path(d)
            rep = run_demo(out, preset, args.difficulty, args.seed, args.frames)
            truth = read_npz(out / "scene" / "truth.npz")
            naive = naive_error(out, truth)
        t = rep["timings"]
        rows.append((preset, rep["backbone3d"]["median_percent"], rep["backbone3d"]["p95_percent"],
                     rep["tip"]["median_percent"], rep["base"]["median_percent"],
                     100 * rep["valid_frames"], *naive, t["total_wall_s"], t["total_compile_s"]))
    print(f"\n2 views × {args.frames} frames × 640×480, {args.difficulty}, seed {args.seed};"
          " errors in % of the true arm length")
    head = ("preset", "median", "p95", "tip", "base", "valid %", "naive median", "naive p95",
            "wall s", "compile s")
    print(" | ".join(head))
    for r in rows:
        print(" | ".join([r[0]] + [f"{v:.2f}" for v in r[1:]]))


if __name__ == "__main__":
    main()
