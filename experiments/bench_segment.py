"""SWA segmentation (paper §3.1, issue 6): accuracy against the truth, beside frame-by-frame
SWA and OpenCV's MOG2 background subtraction, and cost against volume size.

Run from the repository root::

    python experiments/bench_segment.py accuracy [--frames 20] [--scale 0.5] [--seed 0]
    python experiments/bench_segment.py cost [--sizes 20x240x320 20x480x640]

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

``cost``: each size (T, H, W) of the reach scene's view 0, segmented at scale 1 in one
window, in a fresh process: wall seconds (compile included, then warm), peak resident memory,
µs per voxel.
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
    print("data | " + " | ".join(METHODS))
    for name, views in datasets:
        cells = []
        for fn in METHODS.values():
            ious, secs = [], []
            for video, truth, clicks in views:
                scale = 1.0 if name.startswith("worm") else args.scale
                t0 = time.perf_counter()
                masks = fn(video, clicks, scale)
                secs.append(time.perf_counter() - t0)
                ious += [_iou(masks[t], truth[t]) for t in range(len(video))]
            cells.append(f"{np.mean(ious):.3f} ({np.mean(secs):.0f} s)")
        print(f"{name} | " + " | ".join(cells), flush=True)


def _cost_one(T, H, W):
    """In this process: segment a (T, H, W) volume twice; print JSON."""
    sc = make_scene("reach", "medium", frames=T, size=(W, H), seed=0)
    click = [np.r_[sc.backbone2d[0, 0, sc.backbone2d.shape[2] // 2], 0]]
    params = SegmentationParams(scale=1.0, window=0, swa=SWAParams())
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        segment_video(sc.videos[0], click, "auto", params)
        times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # GiB (Linux: KiB)
    print(json.dumps({"cold_s": times[0], "warm_s": times[1], "peak_gib": peak}))


def cost(args):
    print("\nSWA pyramid + silhouette, one window, scale 1 (medium scene, view 0)")
    print("T×H×W | voxels | cold s | warm s | warm µs/voxel | peak GiB")
    for size in args.sizes:
        T, H, W = (int(v) for v in size.split("x"))
        run = subprocess.run([sys.executable, __file__, "_cost_one", size],
                             capture_output=True, text=True)
        if run.returncode:
            print(f"{size} | failed: {run.stderr.strip().splitlines()[-1]}", flush=True)
            continue
        r = json.loads(run.stdout.strip().splitlines()[-1])
        n = T * H * W
        print(f"{size} | {n:,} | {r['cold_s']:.1f} | {r['warm_s']:.1f} | "
              f"{r['warm_s'] / n * 1e6:.1f} | {r['peak_gib']:.2f}", flush=True)


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "_cost_one":
        _cost_one(*(int(v) for v in sys.argv[2].split("x")))
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["accuracy", "cost"])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sizes", nargs="+", default=["20x240x320", "20x480x640"])
    args = ap.parse_args()
    accuracy(args) if args.what == "accuracy" else cost(args)


if __name__ == "__main__":
    main()
