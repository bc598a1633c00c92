"""SWA segmentation (paper §3.1, issue 6): accuracy against the truth, beside frame-by-frame
SWA and OpenCV's MOG2 background subtraction, and cost against volume size.

Run from the repository root::

    python experiments/bench_segment.py accuracy [--frames 20] [--scale 0.5] [--seed 0]
    python experiments/bench_segment.py cost [--sizes 20x240x320 20x480x640 100x480x640]
    python experiments/bench_segment.py worm [--frames 500] [--window 20]
    python experiments/bench_segment.py galerkin [--sizes 20x480x640]

``accuracy``: synthetic scenes (reach movement, 2 views × F frames × 640×480, each
difficulty) and the first F frames of ../shared/data/worm_wormtracer (truth: the hand-made
masks, largest component). Methods, same frames:

- SWA: :func:`octojax.segment.segment_video`, one click per view (frame 0, the middle of the
  true backbone; the worm: its most interior pixel), level "auto", frames resized by
  ``--scale``, the whole clip in one window.
- SWA frame by frame: the pyramid of each frame alone (T = 1), *given a click in every frame*
  (an advantage: the space-time volume gets one), level "auto" per frame.
- MOG2: ``cv2.createBackgroundSubtractorMOG2`` learnt over the clip, then applied to each
  frame (learning rate 0); the connected component holding the click's pixel in each frame
  (the true backbone's middle; a user would have to click it), else the largest.

Printed: mean IoU with the true masks over all frames and views, and seconds per view.

``worm``: the first ``--frames`` frames of ../shared/data/worm_wormtracer (all 500 by
default) segmented as one user would: one click (frame 0, the mask's most interior pixel),
level "auto", scale 1, windows of ``--window`` frames overlapping by 4, the labels carried
from window to window. Printed: mean and median IoU with the masks (largest component), the
mean per 50 frames, the missed (false negative) and extra (false positive) area as shares
of the true area, and the seconds.

``cost``: each size (T, H, W) of the reach scene's view 0, segmented at scale 1 in a fresh
process: wall seconds (compile included, then warm), µs per voxel, peak resident memory
after the first run and after both (the second run's peak is higher by memory the
allocator kept from the first).
Up to ``--window`` frames (default 20, :class:`SegmentationParams`' own) make one window;
longer videos are segmented in windows of that many frames overlapping by 4, as
:func:`segment_video` does by default, so memory stays that of one window.

``galerkin``: the Galerkin sums Pᵀ W P of levels 1–4 of that scene's pyramid (the first
size), by the jitted hash table (the path for other devices) and by scipy's sparse products
(the CPU's, threaded in blocks of rows), and, as a user would write it, ``P.T @ (W @ P)``
on one thread; warm seconds on the same graph and P, and their largest relative difference.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
from scipy import ndimage

from octojax.segment import SegmentationParams, SWAParams, segment_video
from octojax.synth.scene import make_scene

WORM = Path(__file__).resolve().parents[2] / "shared" / "data" / "worm_wormtracer"


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def _largest(mask):
    lab, n = ndimage.label(mask)
    return lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1) if n else mask


def _component_at(mask, x, y):
    lab, n = ndimage.label(mask)
    if n == 0:
        return mask
    k = lab[int(round(y)), int(round(x))]
    return lab == k if k else _largest(mask)


def swa(video, clicks, scale):
    return segment_video(video, clicks[:1], "auto",
                         SegmentationParams(scale=scale, window=0)).masks


def swa_frames(video, clicks, scale):
    out = []
    for t in range(len(video)):
        x, y, _ = clicks[t]
        out.append(segment_video(video[t:t + 1], [[x, y, 0]], "auto",
                                 SegmentationParams(scale=scale, window=0)).masks[0])
    return np.stack(out)


def mog2(video, clicks, scale):
    sub = cv2.createBackgroundSubtractorMOG2(history=len(video), detectShadows=False)
    frames = (np.clip(video, 0, 1) * 255).astype(np.uint8)
    for f in frames:
        sub.apply(f)
    return np.stack([_component_at(sub.apply(f, learningRate=0) > 0, *clicks[t][:2])
                     for t, f in enumerate(frames)])


METHODS = {"SWA (space-time)": swa, "SWA frame by frame": swa_frames, "MOG2": mog2}


def _worm(frames):
    fr = np.stack([cv2.imread(str(WORM / "frames" / f"WT{i:04d}.png"), 0)
                   for i in range(frames)]).astype(np.float32) / 255
    truth = np.stack([_largest(cv2.imread(str(WORM / "masks" / f"WT{i:04d}.png"), 0) > 127)
                      for i in range(frames)])
    clicks = []
    for t in range(frames):
        dt = ndimage.distance_transform_edt(truth[t])
        y, x = np.unravel_index(np.argmax(dt), dt.shape)
        clicks.append((float(x), float(y), t))
    return [(fr, truth, np.array(clicks))]


def _synthetic(difficulty, frames, seed):
    sc = make_scene("reach", difficulty, frames=frames, seed=seed)
    views = []
    for v in range(sc.videos.shape[0]):
        mid = sc.backbone2d[v, :, sc.backbone2d.shape[2] // 2]
        clicks = np.concatenate([mid, np.arange(frames)[:, None]], axis=1)
        views.append((sc.videos[v], sc.masks[v], clicks))
    return views


def accuracy(args):
    datasets = [(f"synthetic {d}", _synthetic(d, args.frames, args.seed))
                for d in ("easy", "medium", "hard")]
    if WORM.is_dir():
        datasets.append(("worm (real)", _worm(args.frames)))
    print(f"\nmean IoU with the true masks; {args.frames} frames, pyramid at scale "
          f"{args.scale} (worm: scale 1); seconds per view in brackets")
    methods = {k: v for k, v in METHODS.items() if args.methods is None or k in args.methods}
    print("data | " + " | ".join(methods))
    for name, views in datasets:
        cells = []
        for fn in methods.values():
            ious, secs = [], []
            for video, truth, clicks in views:
                scale = 1.0 if name.startswith("worm") else args.scale
                t0 = time.perf_counter()
                masks = fn(video, clicks, scale)
                secs.append(time.perf_counter() - t0)
                ious += [_iou(masks[t], truth[t]) for t in range(len(video))]
            cells.append(f"{np.mean(ious):.3f} ({np.mean(secs):.0f} s)")
        print(f"{name} | " + " | ".join(cells), flush=True)


def worm(args):
    if not WORM.is_dir():
        sys.exit(f"{WORM} is missing: the worm benchmark needs ../shared beside the checkout.")
    (video, truth, clicks), = _worm(args.frames)
    t0 = time.perf_counter()
    masks = segment_video(video, clicks[:1], "auto",
                          SegmentationParams(scale=1.0, window=args.window, overlap=4)).masks
    took = time.perf_counter() - t0
    iou = np.array([_iou(m, t) for m, t in zip(masks, truth, strict=True)])
    area = truth.sum()
    print(f"\nworm_wormtracer, frames 0–{args.frames - 1}, one click at frame 0, windows of "
          f"{args.window} frames (overlap 4), level auto, scale 1: {took:.0f} s")
    print(f"mean IoU {iou.mean():.3f} (target ≥ 0.85); median {np.median(iou):.3f}; lowest "
          f"{iou.min():.3f}; missed area {(~masks & truth).sum() / area:.3f}, extra area "
          f"{(masks & ~truth).sum() / area:.3f} of the true area")
    print("mean IoU per 50 frames: " + " ".join(f"{iou[a:a + 50].mean():.2f}"
                                               for a in range(0, len(iou), 50)))


def _cost_one(T, H, W, window):
    """In this process: segment a (T, H, W) volume twice; print JSON."""
    sc = make_scene("reach", "medium", frames=T, size=(W, H), seed=0)
    click = [np.r_[sc.backbone2d[0, 0, sc.backbone2d.shape[2] // 2], 0]]
    video = sc.videos[0].copy()
    del sc  # the peak measured is the segmentation's (with Python and JAX loaded)
    params = SegmentationParams(scale=1.0, window=0 if T <= window else window,
                                swa=SWAParams())
    times, peaks = [], []
    for _ in range(2):
        t0 = time.perf_counter()
        segment_video(video, click, "auto", params)
        times.append(time.perf_counter() - t0)
        peaks.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)  # GiB
    print(json.dumps({"cold_s": times[0], "warm_s": times[1], "first_gib": peaks[0],
                      "peak_gib": peaks[1]}))


def cost(args):
    print("\nSWA pyramid + silhouette, scale 1 (medium scene, view 0)")
    print("T×H×W | windows | voxels | cold s | warm s | warm µs/voxel | peak GiB, first run "
          "| peak GiB, both runs")
    for size in args.sizes:
        T, H, W = (int(v) for v in size.split("x"))
        run = subprocess.run([sys.executable, __file__, "_cost_one", size, str(args.window)],
                             capture_output=True, text=True)
        if run.returncode:
            print(f"{size} | failed: {run.stderr.strip().splitlines()[-1]}", flush=True)
            continue
        r = json.loads(run.stdout.strip().splitlines()[-1])
        n = T * H * W
        spans = f"{T} frames" if T <= args.window else f"{args.window} frames, overlap 4"
        print(f"{size} | {spans} | {n:,} | {r['cold_s']:.1f} | {r['warm_s']:.1f} | "
              f"{r['warm_s'] / n * 1e6:.1f} | {r['first_gib']:.2f} | {r['peak_gib']:.2f}",
              flush=True)


def galerkin(args):
    """Levels 1–4 of the cost scene's pyramid (view 0, scale 1, first size): the Galerkin sums
    by the jitted hash table and by scipy's sparse products (ours, threaded; and one thread,
    as a user would write it, ``P.T @ (W @ P)`` on W and P already on the host), each warm
    (run twice, the second timed), on the same graph and P; their largest difference."""
    from scipy import sparse

    from octojax.segment import coarsen
    from octojax.segment.graph import voxel_graph
    from octojax.segment.pyramid import _FINE_NODES

    T, H, W = (int(v) for v in args.sizes[0].split("x"))
    sc = make_scene("reach", "medium", frames=T, size=(W, H), seed=0)
    p = SWAParams()
    g = voxel_graph(sc.videos[0], p.alpha)
    del sc
    print(f"\nGalerkin sums Pᵀ W P, {T}×{H}×{W} (medium scene, view 0), warm seconds")
    print("level | fine nodes | aggregates | coarse pairs | table (jitted) | scipy, threaded "
          "(ours) | scipy, one thread | largest relative difference")
    n = g.n_nodes
    for s in range(1, 5):
        seeds = coarsen.select_seeds(g, p.beta)
        nc, capacity = coarsen.seed_counts(g, seeds)
        if nc <= 1 or nc > p.min_shrink * n:
            break
        P = coarsen.interpolation(g, seeds, coarsen.bucket(capacity, 8, fine=True))
        n_coarse = coarsen.bucket(nc, 1 << 10, fine=nc > _FINE_NODES)
        P_host = coarsen.interpolation_matrix(P, n_coarse)
        secs, sums = {}, {}
        for method in ("table", "scipy"):
            for _ in range(2):
                t0 = time.perf_counter()
                sums[method] = jax.block_until_ready(
                    coarsen.galerkin_sums(g, P, n_coarse, method=method, P_host=P_host))
                secs[method] = time.perf_counter() - t0
        N = g.n_nodes
        src, dst, w = (np.asarray(x) for x in (g.src, g.dst, g.plain))
        Wm = sparse.csr_array((np.r_[w, np.asarray(g.internal)],
                               (np.r_[src, np.arange(N)], np.r_[dst, np.arange(N)])),
                              shape=(N, N))
        t0 = time.perf_counter()
        C = P_host.T @ (Wm @ P_host)
        one = time.perf_counter() - t0
        del Wm, C
        pairs = [_pairs(sums[m], n_coarse) for m in ("table", "scipy")]
        if not np.array_equal(pairs[0][0], pairs[1][0]):
            sys.exit(f"level {s}: the table's and scipy's coarse pairs differ")
        a, b = pairs[0][1], pairs[1][1]
        da, db = np.asarray(sums["table"].diag)[:nc], np.asarray(sums["scipy"].diag)[:nc]
        diff = max(np.max(np.abs(a - b) / a), np.max(np.abs(da - db) / np.maximum(da, 1e-30)))
        print(f"{s} | {n:,} | {nc:,} | {len(a):,} | {secs['table']:.2f} | {secs['scipy']:.2f} "
              f"| {one:.2f} | {diff:.1e}", flush=True)
        g, _ = coarsen.coarse_graph(sums["scipy"], p.alpha_intensity, p.drop)
        n = nc


def _pairs(sums, n_coarse):
    """The coarse pairs of Galerkin sums as sorted keys and their summed couplings."""
    lo, hi, w = (np.asarray(x) for x in (sums.lo, sums.hi, sums.weight))
    used = lo >= 0
    key = lo[used].astype(np.int64) * n_coarse + hi[used]
    order = np.argsort(key)
    return key[order], w[used][order]


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "_cost_one":
        _cost_one(*(int(v) for v in sys.argv[2].split("x")), int(sys.argv[3]))
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["accuracy", "cost", "worm", "galerkin"])
    ap.add_argument("--frames", type=int, default=None,
                    help="frames per clip (default: accuracy 20, worm 500)")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--methods", nargs="+", choices=list(METHODS), default=None,
                    help="accuracy: only these methods (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sizes", nargs="+", default=None,
                    help="cost: the volumes (default 20x240x320 20x480x640 100x480x640); "
                         "galerkin: the first (default 20x480x640)")
    ap.add_argument("--window", type=int, default=20,
                    help="cost and worm: frames per window (default 20)")
    args = ap.parse_args()
    if args.frames is None:
        args.frames = 500 if args.what == "worm" else 20
    if args.sizes is None:
        args.sizes = (["20x480x640"] if args.what == "galerkin" else
                      ["20x240x320", "20x480x640", "100x480x640"])
    {"accuracy": accuracy, "cost": cost, "worm": worm, "galerkin": galerkin}[args.what](args)


if __name__ == "__main__":
    main()
