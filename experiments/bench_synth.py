"""Render time and truth checks of the synthetic benchmark at the paper's scale.

    python experiments/bench_synth.py [--views 2] [--frames 20]

For each preset × difficulty: wall time of ``make_scene`` (the first call in the process
includes JAX compilation and is reported separately), and the checks the truth must pass:
max |project(backbone3d) − backbone2d| (px) through the written calibration, and the fraction
of true 2D backbone points inside their silhouette. There is no other tool to compare with: the
target is absolute (< 10 s for 2 views × 20 frames × 640×480 on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from octojax.io import read_calibration, read_npz
from octojax.io.scene import write_scene
from octojax.synth import make_scene


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args()
    print(f"# machine: {os.cpu_count()} CPUs, JAX {jax.__version__} on "
          f"{jax.default_backend()}; {args.views} views × {args.frames} frames × 640×480")
    print("| preset | difficulty | render (s) | write (s) | max reprojection (px) |"
          " backbone inside silhouette | note |")
    print("|---|---|---:|---:|---:|---:|---|")
    first = True
    for preset in ("reach", "curl", "swing"):
        for difficulty in ("easy", "medium", "hard"):
            t0 = time.perf_counter()
            scene = make_scene(preset, difficulty, views=args.views, frames=args.frames)
            t1 = time.perf_counter()
            with tempfile.TemporaryDirectory() as d:
                write_scene(scene, d)
                t2 = time.perf_counter()
                rig = read_calibration(f"{d}/calibration.toml")
                truth = read_npz(f"{d}/truth.npz")
            proj = np.moveaxis(np.asarray(rig.project(jnp.asarray(truth["backbone3d"]))), 2, 0)
            err = np.abs(proj - truth["backbone2d"]).max()
            b = np.round(truth["backbone2d"]).astype(int)
            V, T, n, _ = b.shape
            m = truth["masks"]
            v, t = np.meshgrid(np.arange(V), np.arange(T), indexing="ij")
            inside = m[v[..., None], t[..., None], np.clip(b[..., 1], 0, m.shape[2] - 1),
                       np.clip(b[..., 0], 0, m.shape[3] - 1)].mean()
            note = "first call: includes compilation" if first else "warm"
            first = False
            print(f"| {preset} | {difficulty} | {t1 - t0:.2f} | {t2 - t1:.2f} | {err:.2e} |"
                  f" {inside:.4f} | {note} |")


if __name__ == "__main__":
    main()
