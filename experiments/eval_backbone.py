"""Backbone accuracy on the synthetic benchmark (paper §3.2.2; issue 5's acceptance).

Run from the repository root::

    python experiments/eval_backbone.py [--frames 20] [--seeds 0 1] [--clutter]
    python experiments/eval_backbone.py --jit-vs-eager

For each movement preset (reach, curl, swing) and difficulty (easy, hard), ``make_scene``
renders 2 views × F frames at 640×480; each true silhouette gets the Poisson solve, the
skeletal points (κ̃ > 2 on the ridge) and :func:`track_backbones` with the scene's proximal and
distal polygons. Errors against the true 2D backbone (``octojax.metrics.curve_errors``):
per-curve median and 95th-percentile point-to-truth distance, base error, coverage of the true
length; the table gives, over all curves of a row, the median of the per-curve medians, the
95th percentile of all point distances, the worst base error and the smallest coverage.
The silhouettes are the truth, so ``easy`` and ``hard`` give the same masks (difficulty changes
only the images, which matters once segmentation makes the masks).

``--jit-vs-eager`` traces two small bent tubes (with and without polygons, float32, the users'
default) jitted and under ``jax.disable_jit`` and prints the largest difference (about a minute:
every eager operation compiles on first use, which is why the test suite does not run it).

``--clutter`` adds spurious skeletal points to every frame — debris blobs (with their own
silhouette) near the arm and short branches off the ridge — and reports each row per-frame and
with the temporal prior (``temporal=True``).
"""

from __future__ import annotations

import argparse

import cv2
import jax
import numpy as np

from octojax.metrics import curve_distances, curve_errors
from octojax.skeleton import (
    BackboneParams,
    describe_flags,
    skeletal_points_from_masks,
    trace_backbone,
    track_backbones,
)
from octojax.synth.clutter import add_clutter
from octojax.synth.scene import make_scene


def evaluate(preset, difficulty, frames, seed, clutter, temporal, params):
    scene = make_scene(preset, difficulty, views=2, frames=frames, seed=seed)
    rows = []
    for v in range(2):
        masks = scene.masks[v]
        points = np.asarray(skeletal_points_from_masks(masks))
        if clutter:
            points, masks = add_clutter(points, masks, np.random.default_rng(seed * 10 + v))
        ann = scene.annotations[v]
        bb = track_backbones(points, masks, ann.proximal_polygon, ann.distal_polygon, params,
                             temporal=temporal)
        for f in range(frames):
            e = curve_errors(np.asarray(bb.curve[f]), scene.backbone2d[v, f])
            e["flags"] = describe_flags(int(bb.flags[f]))
            e["distances"] = curve_distances(np.asarray(bb.curve[f]), scene.backbone2d[v, f])
            rows.append(e)
    return rows


def jit_vs_eager():
    t = np.linspace(0, 1, 40)
    line = np.stack([8 + 40 * t, 16 + 8 * np.sin(2.5 * t)], -1)
    mask = np.zeros((36, 60), np.uint8)
    cv2.polylines(mask, [np.round(line).astype(np.int32)], False, 1, 7)
    mask = mask > 0
    points = np.asarray(skeletal_points_from_masks(mask[None]))[0]
    box = np.array([[-6, -6], [6, -6], [6, 6], [-6, 6]], np.float32)
    params = BackboneParams(max_points=64, n_starts=2)
    for name, polygons in (("polygons", (box + line[0], box + line[-1])), ("none", (None, None))):
        jitted = trace_backbone(points, mask, *polygons, params)
        with jax.disable_jit():
            eager = trace_backbone(points, mask, *polygons, params)
        diff = np.abs(np.asarray(eager.curve) - np.asarray(jitted.curve)).max()
        valid = bool(np.asarray(jitted.valid).all())
        print(f"{name:8} valid {valid}, flags jit {int(jitted.flags)} eager {int(eager.flags)}"
              f", length {float(jitted.length):.2f} px,"
              f" largest difference {diff:.2e} px")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--clutter", action="store_true")
    ap.add_argument("--jit-vs-eager", action="store_true")
    args = ap.parse_args()
    if args.jit_vs_eager:
        return jit_vs_eager()
    params = BackboneParams()
    modes = [False, True] if args.clutter else [False]
    print(f"{'preset':7} {'difficulty':10} {'prior':5} {'curves':>6} {'median':>7} {'p95':>6}"
          f" {'max base':>8} {'min cover':>9} {'ordered':>7} {'invalid':>7} flagged")
    for preset in ("reach", "curl", "swing"):
        for difficulty in ("easy", "hard"):
            for temporal in modes:
                rows = [r for s in args.seeds
                        for r in evaluate(preset, difficulty, args.frames, s, args.clutter,
                                          temporal, params)]
                ok = [r for r in rows if np.isfinite(r["median"])]
                flagged = {}
                for r in rows:
                    for name in r["flags"]:
                        flagged[name] = flagged.get(name, 0) + 1
                print(f"{preset:7} {difficulty:10} {'on' if temporal else 'off':5}"
                      f" {len(rows):6d} {np.median([r['median'] for r in ok]):7.2f}"
                      f" {np.percentile(np.concatenate([r['distances'] for r in ok]), 95):6.2f}"
                      f" {max(r['base'] for r in ok):8.2f}"
                      f" {min(r['coverage'] for r in ok):9.3f}"
                      f" {sum(r['ordered'] for r in ok):4d}/{len(ok):<3d}"
                      f" {len(rows) - len(ok):5d}   {flagged or '-'}")


if __name__ == "__main__":
    main()
