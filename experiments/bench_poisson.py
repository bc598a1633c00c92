"""Benchmark: the silhouette Poisson solve, octojax vs scipy ``spsolve`` vs pyamg.

Run from the repository root::

    python experiments/bench_poisson.py [--preset reach] [--difficulty medium] [--seed 0]
                                        [--frames 20] [--repeats 3]

Problem: ΔU = −1 inside a mask, U = 0 outside, 5-point Laplacian with h = 1, i.e. for every
mask pixel ``4 u_i − Σ_{neighbours j inside} u_j = 1``. The masks are the silhouettes of
``make_scene(preset, difficulty, views=2, frames=F, seed=s).masks`` ((2, F, 480, 640) bool;
40 frames by default). Every method solves the same masks in the same run.

Rows:

1. octojax ``solve_poisson_stack(masks)`` (float32, default ``PoissonParams``: rtol 1e-4,
   which bounds the error by 1e-4 · max U; ``batch="auto"``: ``lax.map`` on CPU, ``vmap`` on
   GPU/TPU). Masks travel as banded layouts (see ``poisson.BandPlan``), in at most three shapes
   (transposed frames grouped with the others). The first call compiles; compile + first run is
   reported in the note. The ms/frame is the median of ``--repeats`` (≥ 3) warm calls on the
   whole stack (host array in, ``U`` ready on the device), divided by the number of frames.
2. octojax with ``batch="vmap"`` (skipped with ``--no-extra``).
3. octojax with ``PoissonParams(rtol=1e-5)``, ten times tighter (skipped with ``--no-extra``).
4. scipy: per frame, the sparse matrix on the mask's pixels only (vectorised numpy, CSC) and
   ``scipy.sparse.linalg.spsolve``; time includes assembly; ms/frame = (sum over frames) /
   frames, the median over ``--repeats`` passes. This is the reference solution.
5. pyamg: per frame, the same assembly, ``pyamg.ruge_stuben_solver(A)`` (classical
   Ruge–Stüben AMG) and ``.solve(b, tol=1e-8)`` (stand-alone V-cycles); time includes
   assembly + setup + solve, timed like row 4.

Timing: after one warm-up pass of every method (octojax compiles there), ``--repeats``
rounds run every method once, in turn, so that a change of the machine's speed during the run
(shared or throttled cores) reaches them all alike; each row is the median over the rounds.

Accuracy: max over frames of max|U − U_spsolve| / max U_spsolve. octojax rows run on JAX's
default backend (the GPU when there is one) and are labelled with it. Nothing in the table is
hard-coded: every number is measured here.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import pyamg
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from octojax.skeleton import poisson as _poisson
from octojax.skeleton.poisson import (
    PoissonParams,
    largest_bbox,
    solve_poisson_stack,
    window_shape,
)
from octojax.synth.scene import make_scene

TARGET = "target: octojax ≥ 2× faster than spsolve per recording at 1e-4 relative accuracy"


# ----------------------------------------------------------------------------- assembly
def assemble(mask: np.ndarray):
    """(A, b, idx): A (n, n) CSC of ``4u_i − Σ_{inside neighbours} u_j`` on the mask's n
    pixels, b = 1, idx (H, W) int pixel → unknown (−1 outside)."""
    H, W = mask.shape
    n = int(mask.sum())
    idx = np.full((H, W), -1, dtype=np.int64)
    idx[mask] = np.arange(n)
    # Horizontal and vertical inside–inside pairs; each gives two symmetric −1 entries.
    h_pair = mask[:, :-1] & mask[:, 1:]
    v_pair = mask[:-1, :] & mask[1:, :]
    a = np.concatenate([idx[:, :-1][h_pair], idx[:-1, :][v_pair]])
    c = np.concatenate([idx[:, 1:][h_pair], idx[1:, :][v_pair]])
    diag = np.arange(n)
    rows = np.concatenate([diag, a, c])
    cols = np.concatenate([diag, c, a])
    vals = np.concatenate([np.full(n, 4.0), np.full(2 * a.size, -1.0)])
    A = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
    return A, np.ones(n), idx


def scatter(u: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = np.zeros(mask.shape, dtype=np.float64)
    out[mask] = u
    return out


# ----------------------------------------------------------------------------- methods
def run_spsolve(flat: np.ndarray):
    Us, t0 = [], time.perf_counter()
    for m in flat:
        A, b, _ = assemble(m)
        Us.append(spla.spsolve(A, b) if b.size else np.zeros(0))
    return time.perf_counter() - t0, Us


def run_pyamg(flat: np.ndarray):
    Us, its, t0 = [], [], time.perf_counter()
    for m in flat:
        A, b, _ = assemble(m)
        if not b.size:
            Us.append(np.zeros(0))
            its.append(0)
            continue
        ml = pyamg.ruge_stuben_solver(A.tocsr())  # pyamg works on CSR
        res: list[float] = []
        Us.append(ml.solve(b, tol=1e-8, residuals=res))
        its.append(len(res) - 1)
    return time.perf_counter() - t0, Us, its


def _compiled_programs() -> int:
    """How many programs the stack solver's jit holds (−1 when JAX does not say)."""
    try:
        return int(_poisson._solve_groups._cache_size())
    except AttributeError:
        return -1


def first_octojax(masks: np.ndarray, params: PoissonParams, batch: str):
    """(first call s, whether it compiled, solution)."""
    before = _compiled_programs()
    t0 = time.perf_counter()
    sol = solve_poisson_stack(masks, params, batch=batch)
    sol.U.block_until_ready()
    return time.perf_counter() - t0, _compiled_programs() != before, sol


def pass_octojax(masks: np.ndarray, params: PoissonParams, batch: str) -> float:
    """Seconds for one warm call on the whole stack (host array in, U ready)."""
    t0 = time.perf_counter()
    solve_poisson_stack(masks, params, batch=batch).U.block_until_ready()
    return time.perf_counter() - t0


def rel_error(U_stack: np.ndarray, refs: list[np.ndarray], flat: np.ndarray) -> float:
    worst = 0.0
    for U, ref, m in zip(U_stack, refs, flat, strict=True):
        if not ref.size:
            continue
        full = scatter(ref, m)
        worst = max(worst, float(np.max(np.abs(U.astype(np.float64) - full)) / ref.max()))
    return worst


# ----------------------------------------------------------------------------- main
def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="reach")
    ap.add_argument("--difficulty", default="medium")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3, help="warm repetitions (≥ 3)")
    ap.add_argument("--no-extra", action="store_true",
                    help="skip the batch='vmap' and rtol=1e-5 octojax rows")
    args = ap.parse_args(argv)
    repeats = max(3, args.repeats)

    scene = make_scene(args.preset, args.difficulty, views=2, frames=args.frames,
                       seed=args.seed)
    masks = np.asarray(scene.masks, dtype=bool)
    flat = masks.reshape((-1,) + masks.shape[-2:])
    nf = flat.shape[0]
    pixels = flat.reshape(nf, -1).sum(axis=1)
    params = PoissonParams()
    extent = largest_bbox(flat)
    window = window_shape(extent, params.levels)
    band = 2 ** (params.levels - 1)
    groups = _poisson._group_plans(flat, band, 3)  # solve_poisson_stack's default
    cells = sum(nb * band * width * len(items) for nb, width, items in groups) / nf
    layout = ", ".join(f"{len(items)}×({nb * band}×{width}, "
                       f"{sum(flip for _, flip, _ in items)} transposed)"
                       for nb, width, items in groups)
    backend = jax.default_backend()
    dev_label = backend if backend == "cpu" else f"{backend}: {jax.devices()[0].device_kind}"

    configs = [("octojax", params, "auto")]
    if not args.no_extra:
        configs += [("octojax, batch=vmap", params, "vmap"),
                    ("octojax, rtol=1e-5", PoissonParams(rtol=1e-5), "auto")]
    # Warm-up: one pass of each method (octojax compiles here), then `repeats` rounds in which
    # every method runs once, in turn, so that a drift of the machine's speed during the run
    # reaches all of them alike.
    run_spsolve(flat[:1])
    _, refs = run_spsolve(flat)
    run_pyamg(flat[:1])
    _, am_U, am_its = run_pyamg(flat)
    firsts = {name: first_octojax(masks, prm, batch) for name, prm, batch in configs}
    times = {name: [] for name in ["spsolve", "pyamg", *firsts]}
    for _ in range(repeats):
        times["spsolve"].append(run_spsolve(flat)[0])
        times["pyamg"].append(run_pyamg(flat)[0])
        for name, prm, batch in configs:
            times[name].append(pass_octojax(masks, prm, batch))
    sp_ms = statistics.median(times["spsolve"]) / nf * 1e3
    am_ms = statistics.median(times["pyamg"]) / nf * 1e3
    am_err = max((float(np.max(np.abs(u - r)) / r.max()) for u, r in zip(am_U, refs, strict=True)
                  if r.size), default=0.0)

    rows = []
    results = {}
    for name, prm, batch in configs:
        first, compiled, sol = firsts[name]
        warm = statistics.median(times[name])
        U = np.asarray(sol.U).reshape(flat.shape)
        steps = np.asarray(sol.steps).ravel()
        capped = int(np.sum(np.asarray(sol.result) != 0))
        err = rel_error(U, refs, flat)
        ms = warm / nf * 1e3
        chosen = batch if batch != "auto" else ("map" if backend == "cpu" else "vmap")
        kind = "compile+first run" if compiled else "first run (no new compile)"
        note = (f"{dev_label}; batch={chosen}; rtol={prm.rtol:g}; {kind} {first:.2f} s "
                f"for the stack; warm stack {warm * 1e3:.0f} ms")
        if capped:
            note += f"; {capped} frame(s) hit max_steps"
        results[name] = (ms, err)
        rows.append((name, str(U.dtype), ms, sp_ms / ms, f"{err:.1e}",
                     f"CG max {steps.max()} / mean {steps.mean():.1f}", note))
    rows.append(("scipy spsolve", "float64", sp_ms, 1.0, "reference",
                 "direct", "CSC on mask pixels, SuperLU; assembly included"))
    rows.append(("pyamg ruge_stuben", "float64", am_ms, sp_ms / am_ms, f"{am_err:.1e}",
                 f"V-cycles max {max(am_its)} / mean {np.mean(am_its):.1f}",
                 "assembly + RS setup + solve(tol=1e-8), per frame"))

    print(f"machine: {platform.platform()}, os.cpu_count()={os.cpu_count()}, "
          f"jax.devices()={jax.devices()}, jax.default_backend()={backend!r}; "
          f"jax {jax.__version__}, scipy {scipy.__version__}, pyamg {pyamg.__version__}, "
          f"numpy {np.__version__}")
    print(f"masks: make_scene({args.preset!r}, {args.difficulty!r}, views=2, "
          f"frames={args.frames}, seed={args.seed}).masks {masks.shape}; {nf} frames; "
          f"pixels inside: mean {pixels.mean():.0f}, min {pixels.min()}, max {pixels.max()}; "
          f"largest bbox {extent[0]}×{extent[1]} (one bucketed window would be "
          f"{window[0]}×{window[1]} = {window[0] * window[1]} cells); octojax banded layouts "
          f"{layout}: mean {cells:.0f} cells/frame (levels={params.levels}); "
          f"timings: median of {repeats} interleaved rounds")
    print(TARGET)
    print()
    print("| method | dtype | ms/frame (warm) | speed-up vs spsolve | accuracy vs spsolve "
          "| iterations | note |")
    print("|---|---|---|---|---|---|---|")
    for name, dtype, ms, speed, acc, its, note in rows:
        print(f"| {name} | {dtype} | {ms:.2f} | {speed:.2f}× | {acc} | {its} | {note} |")
    print()
    for name, (ms, err) in results.items():
        met = sp_ms / ms >= 2.0 and err <= 1e-4
        print(f"{name}: {sp_ms / ms:.2f}× spsolve at {err:.1e} relative error → target "
              f"{'met' if met else 'not met'}")


if __name__ == "__main__":
    jnp.zeros(1).block_until_ready()  # initialise the backend before any timing
    main()
