"""Kinematics on tracked backbones against the truth (issue 9's acceptance).

Run from the repository root::

    python experiments/eval_kinematics.py [--frames 20] [--seed 0] [--out DIR] [--reuse]

1. Helix (radius 40 mm, pitch 2π·15 mm, 200 mm, 100 points): curvature and torsion errors of
   :func:`octojax.analysis.curvature_torsion` over 20–180 mm, noise-free and with Gaussian noise
   per coordinate (8 copies, seeded): max and median of |error| per point, and the error of the
   mean over the interior.
2. The demo (``octojax.demo.run_demo(out, "reach", "medium", seed, frames)``: render, track,
   evaluate; a few minutes on CPU; ``--reuse`` keeps an earlier ``--out``): kinematics of the
   *tracked* 3D backbones (out/result/backbone3d.npz) against the truth. truth.npz holds the
   true backbones but not the bend point, so the movement is made again from scene.json and its
   ``bend_s`` used (checked: the same backbones). Per frame: the true bend (mm, u = share of
   the arm), the tracked one, the error (mm, % of the true length), the error measured along
   the true arm (the tracked bend point projected onto the true backbone: no base offset), the
   flags. Then median / max over frames with a bend.
3. The same reach model with more frames (40), truth and truth + noise (0.3 and 0.5 mm per
   coordinate, 4 seeds): the bend error by where the true bend lies (share u of the arm).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from octojax.analysis import curvature_torsion, describe_flags, kinematics
from octojax.demo import run_demo
from octojax.synth import make_movement


def helix_rows():
    a, b, length, n = 40.0, 15.0, 200.0, 100
    c = np.hypot(a, b)
    s = np.linspace(0.0, length, n)
    pts = np.stack([a * np.cos(s / c), a * np.sin(s / c), b * s / c], -1)
    k0, t0 = a / c**2, b / c**2
    inner = (s >= 20) & (s <= 180)
    print(f"helix a={a:g} b={b:g} mm: κ = {k0:.5f}/mm, τ = {t0:.5f}/mm; interior 20–180 mm")
    print(
        f"{'noise mm':>9} {'κ max %':>8} {'κ med %':>8} {'κ mean %':>9} {'τ max %':>9} "
        f"{'τ med %':>8} {'τ mean %':>9}"
    )
    for sigma in (0.0, 0.05, 0.1, 0.3):
        x = pts + sigma * np.random.default_rng(0).normal(size=(8,) + pts.shape)
        k, t = (np.asarray(v)[:, inner] for v in curvature_torsion(x))
        ek, et = np.abs(k / k0 - 1) * 100, np.abs(t / t0 - 1) * 100
        print(
            f"{sigma:9.2f} {ek.max():8.2f} {np.median(ek):8.2f} "
            f"{abs(k.mean() / k0 - 1) * 100:9.2f} {np.nanmax(et):9.1f} {np.nanmedian(et):8.1f} "
            f"{abs(np.nanmean(t) / t0 - 1) * 100:9.2f}"
        )


def arc_of_nearest(point, polyline):
    """Arc length along polyline (n, 3) of its point nearest to point (3,)."""
    a, ab = polyline[:-1], np.diff(polyline, axis=0)
    ab2 = np.sum(ab * ab, -1)
    t = np.clip(np.sum((point - a) * ab, -1) / ab2, 0.0, 1.0)
    k = np.argmin(np.linalg.norm(a + t[:, None] * ab - point, axis=-1))
    return np.concatenate([[0.0], np.cumsum(np.sqrt(ab2))])[k] + t[k] * np.sqrt(ab2[k])


def movement_of(scene_dir):
    p = json.loads((scene_dir / "scene.json").read_text())
    return make_movement(
        p["preset"],
        length=p["length"],
        base_radius=p["base_radius"],
        taper=p["taper"],
        duration=p["frames"] / p["fps"],
        fps=p["fps"],
        n_points=p["n_points"],
        seed=p["seed"],
    )


def demo_rows(out, frames, seed, reuse):
    if not (reuse and (out / "result" / "backbone3d.npz").is_file()):
        run_demo(out, "reach", "medium", seed=seed, frames=frames)
    truth = np.load(out / "scene" / "truth.npz")
    res = np.load(out / "result" / "backbone3d.npz")
    m = movement_of(out / "scene")
    if not np.allclose(m.backbone, truth["backbone3d"]):
        raise SystemExit("the movement made from scene.json differs from truth.npz")
    rows = {}
    for name, pts, valid in (
        ("truth", truth["backbone3d"], None),
        ("tracked", res["points"], res["valid"]),
    ):
        frame = res["frame"] if name == "tracked" else np.arange(len(m.time))
        kin = kinematics(pts, truth["time"][frame], valid)
        err = np.asarray(kin.bend_s) - m.bend_s[frame]
        along = np.full(len(frame), np.nan)
        for i, f in enumerate(frame):
            if np.all(np.isfinite(kin.bend_point[i])):
                along[i] = (
                    arc_of_nearest(np.asarray(kin.bend_point[i]), m.backbone[f]) - m.bend_s[f]
                )
        rows[name] = (frame, kin, err, along)
    frame, kin, err, along = rows["tracked"]
    L = m.length[frame]
    print(f"\ndemo reach/medium seed {seed}, {frames} frames: tracked 3D backbones vs truth")
    print(
        f"{'frame':>5} {'u':>5} {'true mm':>8} {'tracked':>8} {'err mm':>7} {'err %L':>7} "
        f"{'along %L':>8} {'truth-fed %L':>12}  flags"
    )
    t_err = rows["truth"][2]
    for i, f in enumerate(frame):
        print(
            f"{f:5d} {m.bend_s[f] / m.length[f]:5.2f} {m.bend_s[f]:8.1f} "
            f"{float(kin.bend_s[i]):8.1f} {err[i]:7.1f} {err[i] / L[i] * 100:7.2f} "
            f"{along[i] / L[i] * 100:8.2f} {t_err[f] / m.length[f] * 100:12.2f}  "
            f"{','.join(describe_flags(int(kin.flags[i]))) or '-'}"
        )
    ok = np.isfinite(err)
    for label, e in (("s from the tracked base", err), ("along the true arm", along)):
        a, r = np.abs(e[ok]), np.abs(e[ok] / L[ok]) * 100
        print(
            f"bend error ({label}) over {ok.sum()} frames with a bend: median "
            f"{np.median(a):.2f} mm / {np.median(r):.2f} %, max {a.max():.2f} mm / "
            f"{r.max():.2f} % of L"
        )
    u = m.bend_s[frame] / L
    mid = (u >= 0.3) & (u <= 0.7)
    print(
        f"frames with the true bend in [0.3, 0.7] L: {mid.sum()}, located: {np.sum(ok & mid)};"
        f" located elsewhere: {np.sum(ok & ~mid)} (u = {np.round(u[ok & ~mid], 2)})"
    )
    dl = (np.asarray(kin.length) - L) / L * 100
    print(
        f"arm length error: median {np.median(np.abs(dl)):.2f} %, max {np.abs(dl).max():.2f} %; "
        f"true elongation {(L[-1] / L[0] - 1) * 100:.1f} %, "
        f"tracked {(float(kin.length[-1]) / float(kin.length[0]) - 1) * 100:.1f} %"
    )
    tip = np.linalg.norm(np.gradient(m.backbone[frame, -1], m.time[frame], axis=0), axis=-1)
    dt = np.asarray(kin.tip_speed) - tip
    has = np.isfinite(dt)  # NaN beside a frame without a 3D backbone or its tip point
    print(
        f"tip speed error over {has.sum()} of {len(dt)} frames with a tip speed: median "
        f"{np.median(np.abs(dt[has])):.1f} mm/s, max {np.abs(dt[has]).max():.1f} mm/s (peak "
        f"true {tip.max():.0f} mm/s)"
    )


def noise_rows():
    print("\nreach model, 40 frames, seeds 0–3: bend error |% of L| by where the true bend lies")
    bins = [(0.0, 0.25), (0.25, 0.3), (0.3, 0.7), (0.7, 0.75), (0.75, 1.01)]
    print(
        f"{'noise mm':>9} "
        + " ".join(f"{f'u {lo:.2f}–{min(hi, 1):.2f}':>16}" for lo, hi in bins)
        + "   (located/frames max)"
    )
    for sigma in (0.0, 0.3, 0.5):
        U, E = [], []
        for seed in range(4):
            m = make_movement("reach", n_points=100, fps=40.0, duration=1.0, seed=seed)
            x = m.backbone + sigma * np.random.default_rng(seed).normal(size=m.backbone.shape)
            kin = kinematics(x, m.time)
            U.append(m.bend_s / m.length)
            E.append(np.abs(np.asarray(kin.bend_s) - m.bend_s) / m.length * 100)
        U, E = np.concatenate(U), np.concatenate(E)
        cells = []
        for lo, hi in bins:
            sel = (U >= lo) & (U < hi)
            det = sel & np.isfinite(E)
            mx = f"{E[det].max():.2f}" if det.any() else "-"
            cells.append(f"{det.sum():>3}/{sel.sum():<3} {mx:>7}")
        print(f"{sigma:9.2f} " + " ".join(f"{c:>16}" for c in cells))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="keep the demo here")
    ap.add_argument("--reuse", action="store_true", help="reuse an earlier --out")
    args = ap.parse_args()
    helix_rows()
    if args.out is None:
        with tempfile.TemporaryDirectory() as d:
            demo_rows(Path(d), args.frames, args.seed, False)
    else:
        demo_rows(args.out, args.frames, args.seed, args.reuse)
    noise_rows()


if __name__ == "__main__":
    main()
