"""Backbones of the WormTracer worm (paper §3.2.2; issue 5's real-data acceptance).

Run from the repository root::

    python experiments/eval_worm.py [--frames 500]

The hand-made masks of ../shared/data/worm_wormtracer (largest component of each: the masks
carry debris blobs) get the Poisson skeletal points and :func:`track_backbones` without
polygons and with the temporal prior (one animal, oriented by the previous frame). Reported:
the share of curve points inside their silhouette, the frames flagged ``coiled`` (the worm
touches itself: a hole in the silhouette), for the other frames the distance from the curve's
ends to the silhouette's ends (``octojax.metrics.end_to_end_error``), and the mean
point motion from one frame to the next (both frames not coiled).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import skimage.measure

from octojax.metrics import end_to_end_error
from octojax.skeleton import FLAGS, skeletal_points_from_masks, track_backbones

WORM = Path(__file__).resolve().parents[2] / "shared" / "data" / "worm_wormtracer" / "masks"


def load_masks(frames: int) -> np.ndarray:
    """(T, H, W) bool: the largest component of each of the first ``frames`` masks."""
    out = []
    for path in sorted(WORM.glob("WT*.png"))[:frames]:
        label = skimage.measure.label(cv2.imread(str(path), 0) > 127)
        out.append(label == np.argmax(np.bincount(label.ravel())[1:]) + 1)
    if not out:
        raise SystemExit(f"no masks found in {WORM}; put ../shared beside the checkout")
    return np.array(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=500)
    args = ap.parse_args()
    masks = load_masks(args.frames)
    bb = track_backbones(skeletal_points_from_masks(masks), masks, temporal=True)
    curves, valid = np.asarray(bb.curve), np.asarray(bb.valid).all(-1)
    coiled = np.array([bool(int(f) & FLAGS["coiled"]) for f in bb.flags])
    T, H, W = masks.shape
    inside = []
    for f in np.nonzero(valid)[0]:
        ix = np.clip(np.round(curves[f, :, 0]).astype(int), 0, W - 1)
        iy = np.clip(np.round(curves[f, :, 1]).astype(int), 0, H - 1)
        inside.append(masks[f][iy, ix])
    ends = [end_to_end_error(curves[f], masks[f]) for f in np.nonzero(valid & ~coiled)[0]]
    ok = valid[1:] & valid[:-1] & ~coiled[1:] & ~coiled[:-1]
    change = np.linalg.norm(curves[1:] - curves[:-1], axis=-1).mean(-1)[ok]
    print(f"frames {T} ({H}×{W}), valid {valid.sum()}, coiled {coiled.sum()}:"
          f" {np.nonzero(coiled)[0].tolist()}")
    print(f"curve points inside the silhouette: {np.mean(np.concatenate(inside)) * 100:.2f} %")
    print(f"ends to the silhouette's ends (not coiled, {len(ends)} frames): median"
          f" {np.median(ends):.1f} px, max {np.max(ends):.1f} px")
    print(f"frame-to-frame motion ({ok.sum()} pairs): median {np.median(change):.2f} px, p95"
          f" {np.percentile(change, 95):.2f} px, max {np.max(change):.2f} px")


if __name__ == "__main__":
    main()
