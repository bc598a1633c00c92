"""Benchmark: two-view linear triangulation of 10^6 points, octojax vs OpenCV vs numpy.

Run from the repository root::

    python experiments/bench_geometry.py [--n 1000000] [--repeats 5] [--seed 0]

Scene: two distortion-free 640×480 cameras (f = 900 px) 700 mm from the workspace centre,
80° apart (the geometry of ``octojax.demo.demo_rig`` without its lens distortion). N points
are drawn uniformly in a ±100 mm cube around the cameras' target, projected exactly (float64)
into both views, and Gaussian pixel noise (σ = 0.5 px by default) is added. Every method gets
these same noisy pixels.

Rows:

1. octojax ``triangulate`` in float32 (P and pixels cast once, outside the timing), jitted.
2. octojax ``triangulate`` in float64.
3. ``cv2.triangulatePoints`` (float64 (2, N) inputs, prepared outside the timing) + dehomogenise.
4. numpy, one point at a time: 4×4 DLT matrix + ``np.linalg.svd``; timed on the first
   ``--loop-n`` points (default 2e4) and scaled linearly to N.
5. numpy, batched: ``np.linalg.svd`` on the (N, 4, 4) stack of DLT matrices.

octojax rows run on JAX's default device (the GPU when there is one). Times are medians over
the repetitions, measured after a warm-up run (octojax: the warm-up includes compilation and
is reported separately). Nothing in the table is hard-coded: every number is measured here.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import cv2  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from octojax.geometry import Camera, look_at, triangulate  # noqa: E402

WIDTH, HEIGHT = 640, 480
FOCAL_PX = 900.0
DISTANCE_MM = 700.0
BASELINE_DEG = 80.0
TARGET_MM = np.array([0.0, 0.0, 40.0])
HALF_WIDTH_MM = 100.0


# ----------------------------------------------------------------------------- scene
def make_projections() -> np.ndarray:
    """(2, 3, 4) float64 projection matrices of the distortion-free demo rig."""
    K = np.array([[FOCAL_PX, 0.0, WIDTH / 2], [0.0, FOCAL_PX, HEIGHT / 2], [0.0, 0.0, 1.0]])
    Ps = []
    for az in (-BASELINE_DEG / 2, BASELINE_DEG / 2):
        a = np.deg2rad(az)
        centre = [DISTANCE_MM * np.cos(a), DISTANCE_MM * np.sin(a), 150.0]
        R, t = look_at(centre, tuple(TARGET_MM))
        cam = Camera.from_krt(jnp.asarray(K), R, t, distortion=np.zeros(5))
        Ps.append(np.asarray(cam.P, dtype=np.float64))
    return np.stack(Ps)


def make_points(P: np.ndarray, n: int, noise_px: float, seed: int):
    """True world points (n, 3) and noisy pixels (n, 2 views, 2), both float64."""
    rng = np.random.default_rng(seed)
    X = TARGET_MM + rng.uniform(-HALF_WIDTH_MM, HALF_WIDTH_MM, size=(n, 3))
    Xh = np.concatenate([X, np.ones((n, 1))], axis=1)
    h = np.einsum("vij,nj->nvi", P, Xh)  # (n, V, 3)
    x = h[..., :2] / h[..., 2:]
    x = x + rng.normal(scale=noise_px, size=x.shape)
    return X, x


# --------------------------------------------------------------------------- methods
def dlt_matrices(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(n, 4, 4) DLT matrices: rows x p3 - p1, y p3 - p2 for each of the two views."""
    rows = []
    for v in range(2):
        rows.append(x[:, v, 0:1] * P[v, 2] - P[v, 0])
        rows.append(x[:, v, 1:2] * P[v, 2] - P[v, 1])
    return np.stack(rows, axis=1)


def numpy_loop(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per-point DLT + SVD, the way a plain Python/numpy implementation does it."""
    out = np.empty((x.shape[0], 3))
    P0, P1 = P[0], P[1]
    for i in range(x.shape[0]):
        (u0, v0), (u1, v1) = x[i]
        A = np.array([u0 * P0[2] - P0[0], v0 * P0[2] - P0[1],
                      u1 * P1[2] - P1[0], v1 * P1[2] - P1[1]])
        Xh = np.linalg.svd(A)[2][-1]
        out[i] = Xh[:3] / Xh[3]
    return out


def numpy_batched(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched DLT: one np.linalg.svd call on the (n, 4, 4) stack."""
    A = dlt_matrices(P, x)
    Vt = np.linalg.svd(A)[2]
    Xh = Vt[:, -1, :]
    return Xh[:, :3] / Xh[:, 3:]


def opencv(P0, P1, pts0, pts1) -> np.ndarray:
    Xh = cv2.triangulatePoints(P0, P1, pts0, pts1)  # (4, n)
    return (Xh[:3] / Xh[3:]).T


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def _octojax_version() -> str:
    try:
        from importlib.metadata import version

        return version("octojax")
    except Exception:  # not installed as a distribution
        return "?"


# ---------------------------------------------------------------------------- timing
def time_reps(fn, repeats: int):
    """(median seconds, last result) over ``repeats`` calls of ``fn``."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def time_jax(fn, repeats: int):
    """(first call incl. compile, median warm seconds, result) for a jitted JAX fn()."""
    t0 = time.perf_counter()
    fn().block_until_ready()
    first = time.perf_counter() - t0
    med, out = time_reps(lambda: fn().block_until_ready(), repeats)
    return first, med, out


def error_stats(est: np.ndarray, truth: np.ndarray, ref: np.ndarray):
    """Median and p99 3D error (mm); max |est - ref| / |ref| and max |est - ref| (mm)."""
    est = np.asarray(est, dtype=np.float64)
    err = np.linalg.norm(est - truth, axis=1)
    diff = np.linalg.norm(est - ref, axis=1)
    rel = diff / np.linalg.norm(ref, axis=1)
    return (float(np.median(err)), float(np.percentile(err, 99)), float(np.max(rel)),
            float(np.max(diff)))


# ------------------------------------------------------------------------------ main
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000, help="number of points")
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed repetitions per method (OpenCV at least 3, octojax at "
                             "least 5; the numpy loop runs min(repeats, 3) times)")
    parser.add_argument("--loop-n", type=int, default=20_000,
                        help="points the per-point numpy loop is timed on (scaled to --n)")
    parser.add_argument("--noise", type=float, default=0.5, help="pixel noise sigma (px)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    n = args.n
    loop_n = min(args.loop_n, n)
    reps_jax = max(args.repeats, 5)
    reps_cv = max(args.repeats, 3)
    reps_np = max(args.repeats, 1)
    reps_loop = max(min(args.repeats, 3), 1)

    backend = jax.default_backend()
    dev = jax.devices()[0]
    dev_label = f"{backend.upper()} ({getattr(dev, 'device_kind', dev.platform)})"
    print(
        f"# machine: os.cpu_count()={os.cpu_count()}, cpu={_cpu_model()}, "
        f"jax.devices()={jax.devices()}, JAX backend={backend.upper()}, "
        f"jax {jax.__version__}, numpy {np.__version__}, cv2 {cv2.__version__} "
        f"(cv2 threads {cv2.getNumThreads()}), octojax {_octojax_version()}, "
        f"python {platform.python_version()}"
    )
    print(
        f"# problem: N={n:,} two-view points, uniform in ±{HALF_WIDTH_MM:g} mm around "
        f"{tuple(TARGET_MM.tolist())} mm; 2 cameras {WIDTH}×{HEIGHT}, f={FOCAL_PX:g} px, "
        f"{DISTANCE_MM:g} mm away, {BASELINE_DEG:g}° apart, no distortion; pixel noise "
        f"σ={args.noise:g} px; seed {args.seed}"
    )

    P = make_projections()
    truth, x = make_points(P, n, args.noise, args.seed)

    # ---- inputs for each method, prepared outside every timing
    P0, P1 = np.ascontiguousarray(P[0]), np.ascontiguousarray(P[1])
    pts0 = np.ascontiguousarray(x[:, 0, :].T)  # (2, n) float64
    pts1 = np.ascontiguousarray(x[:, 1, :].T)
    P32 = jax.device_put(jnp.asarray(P, dtype=jnp.float32))
    x32 = jax.device_put(jnp.asarray(x, dtype=jnp.float32))
    P64 = jax.device_put(jnp.asarray(P, dtype=jnp.float64))
    x64 = jax.device_put(jnp.asarray(x, dtype=jnp.float64))
    for a in (P32, x32, P64, x64):
        a.block_until_ready()
    tri = jax.jit(lambda P_, x_: triangulate(P_, x_))

    # ---- OpenCV (the reference for speed-up and relative difference)
    opencv(P0, P1, pts0, pts1)  # warm-up
    t_cv, X_cv = time_reps(lambda: opencv(P0, P1, pts0, pts1), reps_cv)

    rows = []  # (method, device, dtype, t for n, first-call, note, est, truth, ref)

    # ---- octojax float32 / float64
    for name, Pj, xj, dt in (("octojax triangulate", P32, x32, "float32"),
                             ("octojax triangulate", P64, x64, "float64")):
        first, med, out = time_jax(lambda Pj=Pj, xj=xj: tri(Pj, xj), reps_jax)
        est = np.asarray(out)
        assert est.dtype == np.dtype(dt), est.dtype
        rows.append((name, dev_label, dt, med, first,
                     f"median of {reps_jax}", est, truth, X_cv))

    rows.append(("cv2.triangulatePoints", "CPU", "float64", t_cv, None,
                 f"median of {reps_cv}", X_cv, truth, X_cv))

    # ---- numpy per-point loop (timed on loop_n points, scaled to n)
    xs = x[:loop_n]
    t_loop, X_loop = time_reps(lambda: numpy_loop(P, xs), reps_loop)
    rows.append(("numpy loop (svd per point)", "CPU", "float64", t_loop * n / loop_n, None,
                 f"timed on {loop_n:.0e} pts, scaled x{n / loop_n:g}; median of {reps_loop}; "
                 f"errors on those {loop_n:.0e}", X_loop, truth[:loop_n], X_cv[:loop_n]))

    # ---- numpy batched SVD
    numpy_batched(P, x)  # warm-up
    t_np, X_np = time_reps(lambda: numpy_batched(P, x), reps_np)
    rows.append(("numpy batched svd (N,4,4)", "CPU", "float64", t_np, None,
                 f"median of {reps_np}", X_np, truth, X_cv))

    # ---- table
    print()
    print(f"| method | device | dtype | time for {n:.0e} pts (s) | points/s | speed-up vs "
          "OpenCV | median 3D err (mm) | p99 3D err (mm) | max rel diff to OpenCV | "
          "max abs diff to OpenCV (mm) | "
          "compile+first run (s) | note |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for name, devl, dt, t, first, note, est, tr, ref in rows:
        med_err, p99_err, rel, absd = error_stats(est, tr, ref)
        first_s = "—" if first is None else f"{first:.3f}"
        print(f"| {name} | {devl} | {dt} | {t:.4f} | {n / t:,.0f} | {t_cv / t:.2f}× | "
              f"{med_err:.4f} | {p99_err:.4f} | {rel:.2e} | {absd:.2e} | {first_s} | {note} |")
    print()
    print("# max rel diff to OpenCV = max over points of |X - X_cv| / |X_cv| (|X_cv| measured "
          "from the world origin, which lies inside the workspace, so points near it inflate "
          "this ratio); max abs diff = max |X - X_cv| in mm.")
    print("# octojax solves the conditioned (normalised) DLT, OpenCV and numpy the raw DLT on "
          "the given P (triangulate's docstring: same point for noise-free pixels, slightly "
          "different with noise).")
    print("# times exclude input conversion; OpenCV and numpy times include dehomogenising.")


if __name__ == "__main__":
    main()
