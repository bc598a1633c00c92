"""Calibration refinement through the reconstruction on synthetic scenes (issue 8's acceptance).

Run from the repository root::

    python experiments/refine_calibration.py [--views 2 3] [--frames 12] [--seed 0]
                                             [--methods reconstruction curves]
                                             [--markers 6 12] [--calibration-weight 10]

Per scene (``octojax.synth.make_scene``: reach, medium difficulty, 640×480, V cameras): the
2D backbones are tracked once with the pipeline's defaults (silhouettes: the renderer's; the 2D
stage does not depend on the cameras). Every camera is then perturbed — focal length ×(1 ±
2 %), rotation by 1.5° about a random axis, translation by 5 mm in a random direction — and
``octojax.refine.refine_rig`` refines the perturbed rig from the 2D backbones alone (no
calibration points), by each ``--methods`` (the 3D curves reconstructed inside the fit, or
fitted as free points), once with the true arm length as the known length (the tracked backbone
may be shorter than the arm: that biases the scale) and once keeping the perturbed rig's
baseline as the scale. With ``--markers K``: K of the scene's calibration markers (spread
out; pixels with 0.5 px noise) as a lab's fixed markers in view — fitted alone
(``refine_calibration``, no prior), and with the backbones (``refine_rig(points_world=…)``,
no known length: the markers fix the scale). Printed: the 3D backbone error
(median point distance to the true backbone, mm and % of the arm length) with the true,
perturbed and refined cameras, and the camera-parameter errors before and after.

The world frame itself (where camera 0 stands) cannot be seen from the arm, so the 3D error is
measured after a rigid alignment of each rig's whole recording to the truth (trimmed ICP, see
:func:`backbone_error`: never worse than no alignment); the raw error in the world frame is
printed beside it.
Camera errors are relative to camera 0: focal length (% mean absolute), principal point (px),
relative rotation (°) and camera centre (mm, after the same alignment).
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from octojax.geometry import Rig, refine_calibration, rotation_matrix, rotation_vector
from octojax.io.config import ViewAnnotation
from octojax.metrics import nearest_on_polyline
from octojax.pipeline import Recording, track
from octojax.reconstruct import reconstruct
from octojax.refine import refine_rig
from octojax.synth import make_scene


def perturb(rig: Rig, seed: int, focal=0.02, angle_deg=1.5, shift_mm=5.0) -> Rig:
    """Every camera: focal ×(1 ± focal), rotation by angle_deg about a random axis, centre
    moved by shift_mm in a random direction."""
    rng = np.random.default_rng(seed)
    c = rig.cameras
    V = len(rig)
    f = np.asarray(c.focal) * (1 + focal * rng.choice([-1.0, 1.0], V))[:, None]
    axes = rng.normal(size=(V, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = [np.asarray(rotation_matrix(jnp.asarray(np.deg2rad(angle_deg) * a))) @
         np.asarray(rotation_matrix(c.rotation[v])) for v, a in enumerate(axes)]
    rot = np.stack([_rotation_vector(r) for r in R])
    d = rng.normal(size=(V, 3))
    d = shift_mm * d / np.linalg.norm(d, axis=1, keepdims=True)
    centres = np.asarray(c.center) + d
    t = -np.einsum("vij,vj->vi", np.stack(R), centres)
    cams = eqx.tree_at(lambda k: (k.focal, k.rotation, k.translation), c,
                       (jnp.asarray(f), jnp.asarray(rot), jnp.asarray(t)))
    return Rig(cams, rig.names, rig.image_sizes)


def _rotation_vector(R):
    return np.asarray(rotation_vector(jnp.asarray(R)))


def _kabsch(A, B):
    """R, t with R A + t ≈ B (rows are points)."""
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, mb - R @ ma


def backbone_error(points, truth, align=True):
    """Median distance (mm) of valid reconstructed points (T, N, 3) to the true backbones
    (T, n, 3), after a rigid alignment of the whole recording, and the alignment (R, t).

    The alignment is ICP on closest points: 10 plain rounds (they bring in a rig that is far
    off), then 20 trimmed ones (each fits the pairs within twice the median distance, so a few
    far points — a tip cut short in one view — do not drag the whole recording). The reported
    one is the visited alignment (the identity included) with the lowest median: aligning
    never makes a rig look worse than in the world frame."""
    ok = np.all(np.isfinite(points), -1)
    frames = [t for t in range(len(points)) if ok[t].any()]
    R, tr, best = np.eye(3), np.zeros(3), None
    for k in range(31 if align else 1):
        A = np.concatenate([points[t][ok[t]] @ R.T + tr for t in frames])
        B = np.concatenate([nearest_on_polyline(points[t][ok[t]] @ R.T + tr, truth[t])
                            for t in frames])
        d = np.linalg.norm(A - B, axis=1)  # this alignment's distances to the truth
        if best is None or np.median(d) < best[0]:
            best = (float(np.median(d)), R, tr)
        if k == 30 or not align:
            break
        # plain ICP first (it finds rigs that are far off), then trimmed from there
        near = d <= 2 * np.median(d) + 1e-12 if k >= 10 else np.ones(len(d), bool)
        dR, dt = _kabsch(A[near], B[near])
        R, tr = dR @ R, dR @ tr + dt
    return best[0], (best[1], best[2])


def camera_errors(rig: Rig, truth: Rig, align) -> dict[str, float]:
    """Focal (% mean abs), principal point (px, mean abs), rotation relative to camera 0 (°,
    mean over the others), camera centres after the alignment (mm, mean)."""
    c, g = rig.cameras, truth.cameras
    f = 100 * np.mean(np.abs(np.asarray(c.focal) / np.asarray(g.focal) - 1))
    pp = float(np.mean(np.abs(np.asarray(c.principal) - np.asarray(g.principal))))
    Rc = [np.asarray(rotation_matrix(r)) for r in c.rotation]
    Rg = [np.asarray(rotation_matrix(r)) for r in g.rotation]
    rel = [np.rad2deg(np.linalg.norm(_rotation_vector((Rc[v] @ Rc[0].T) @ (Rg[v] @ Rg[0].T).T)))
           for v in range(1, len(rig))]
    R, t = align
    centres = np.asarray(c.center) @ R.T + t
    pos = float(np.mean(np.linalg.norm(centres - np.asarray(g.center), axis=1)))
    return {"focal_%": f, "principal_px": pp, "rel_rotation_deg": float(np.mean(rel)),
            "centre_mm": pos}


def calibration_markers(scene, k: int, noise_px: float, seed: int):
    """k of the scene's calibration markers, spread out (farthest-point order from the first),
    as fixed markers a lab keeps in view: world points (k, 3) mm, and their pixels (V, k, 2)
    with Gaussian noise of ``noise_px`` (NaN outside an image)."""
    world = np.asarray(scene.calibration_object.points_world)
    pick = [0]
    d = np.linalg.norm(world - world[0], axis=1)
    while len(pick) < k:
        pick.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(world - world[pick[-1]], axis=1))
    image = np.asarray(scene.calibration_object.points_image)[:, pick].astype(float)
    image = image + np.random.default_rng(seed).normal(scale=noise_px, size=image.shape)
    W, H = scene.rig.image_sizes[0]
    inside = np.all((image >= 0) & (image <= [W - 1, H - 1]), axis=-1)
    return world[pick], np.where(inside[..., None], image, np.nan)


def track_scene(scene):
    """2D backbones (V, T, N, 2) and validity of a synthetic scene, the pipeline's way."""
    notes = [ViewAnnotation(1, np.array([a.click], float), a.proximal_polygon,
                            a.distal_polygon) for a in scene.annotations]
    rec = Recording(scene.videos, scene.rig, scene.fps)
    res = track(rec, notes, scene.masks)
    return res.points2d, res.valid2d


def run(views: int, frames: int, seed: int, methods=("reconstruction",),
        scales=("known", "baseline"), markers=(), marker_noise=0.5,
        **fit_options) -> list[tuple]:
    scene = make_scene("reach", "medium", views=views, frames=frames, seed=seed)
    truth = scene.movement.backbone
    length = float(np.median(scene.movement.length))
    curves, valid = track_scene(scene)
    true_rig = scene.rig
    bad = perturb(true_rig, seed + 17)
    rows, ratios = [], []
    e_true, _ = backbone_error(np.asarray(reconstruct(true_rig, curves, valid).points), truth)

    def score(rig):
        """(3D error aligned, as % of the length, raw error, camera errors) of a rig."""
        P = np.asarray(reconstruct(rig, curves, valid).points)
        e, al = backbone_error(P, truth)
        raw, _ = backbone_error(P, truth, align=False)
        return e, 100 * e / length, raw, camera_errors(rig, true_rig, al)

    for name, rig in (("true", true_rig), ("perturbed", bad)):
        rows.append((views, name, *score(rig), ""))
    # each fit: (label, method, refine_rig's extra arguments, compared with the true rig?)
    fits = [(f"{m}: refined, {lab}", m, {"known_length": known}, known is not None)
            for m in methods
            for key, lab, known in (("known", "known length", length),
                                    ("baseline", "baseline kept", None)) if key in scales]
    for k in markers:
        world, image = calibration_markers(scene, k, marker_noise, seed + 29)
        t0 = time.perf_counter()
        alone = refine_calibration(bad.cameras, image, world, refine_points=False,
                                   max_steps=fit_options.get("max_steps", 50), throw=False)
        took = time.perf_counter() - t0
        rows.append((views, f"{k} markers alone (no prior)",
                     *score(Rig(alone.cameras, bad.names, bad.image_sizes)),
                     f"{int(alone.num_steps)} steps, {took:.0f} s; marker rms "
                     f"{float(np.mean(np.asarray(alone.rms))):.2f} px"))
        fits += [(f"{m}: refined, {k} markers", m,
                  {"points_world": world, "points_image": image}, True) for m in methods]
    for label, method, extra, compared in fits:
        t0 = time.perf_counter()
        fit = refine_rig(bad, curves, valid, method=method, **extra, **fit_options)
        took = time.perf_counter() - t0
        e, *rest = score(fit.rig)
        note = (f"{int(fit.num_steps)} steps, {took:.0f} s; scale ×{fit.scale:.4f}; curve residual"
                f" {fit.before['curve_px']:.2f} → {fit.after['curve_px']:.2f} px, ends "
                f"{fit.before['ends_px']:.2f} → {fit.after['ends_px']:.2f} px")
        if "points_world" in extra:
            note += f"; marker rms {float(np.mean(np.asarray(fit.calibration_rms))):.2f} px"
        rows.append((views, label, e, *rest, note))
        if compared:
            ratios.append((label, e / e_true))
    for label, ratio in ratios:
        rows.append((views, f"{label} / true", ratio, None, None, None,
                     "target ≤ 1.2: " + ("met" if ratio <= 1.2 else "missed")))
    return rows


def main():
    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", nargs="+", default=["reconstruction", "curves"],
                    choices=["reconstruction", "curves"], help="refine_rig's method(s)")
    ap.add_argument("--end-weight", type=float, default=3.0, help="refine_rig's end_weight")
    ap.add_argument("--scales", nargs="*", default=["known", "baseline"],
                    choices=["known", "baseline"],
                    help="fit with the known arm length, and/or keeping the baseline")
    ap.add_argument("--max-steps", type=int, default=50, help="refine_rig's max_steps")
    ap.add_argument("--markers", type=int, nargs="*", default=[],
                    help="also fit with this many of the calibration object's markers in view"
                         " (their world points known, pixels with --marker-noise)")
    ap.add_argument("--marker-noise", type=float, default=0.5, help="marker pixel noise (px)")
    ap.add_argument("--calibration-weight", type=float, default=10.0,
                    help="refine_rig's calibration_weight (the markers' weight)")
    args = ap.parse_args()
    options = {"end_weight": args.end_weight, "max_steps": args.max_steps,
               "calibration_weight": args.calibration_weight}
    print(f"reach, medium, 640×480, {args.frames} frames, seed {args.seed}; perturbation: focal"
          " ±2 %, rotation 1.5°, centre 5 mm, every camera; known length: the true one; "
          f"refine_rig options {options}\n")
    print("| views | cameras | 3D error (mm, aligned) | % length | raw (mm) | focal % | "
          "principal px | rel. rotation ° | centre mm | notes |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for V in args.views:
        for views, name, e, pct, raw, cam, note in run(V, args.frames, args.seed, args.methods,
                                                       args.scales, args.markers,
                                                       args.marker_noise, **options):
            if cam is None:
                print(f"| {views} | {name} | ×{e:.2f} | | | | | | | {note} |")
                continue
            print(f"| {views} | {name} | {e:.3f} | {pct:.2f} | {raw:.2f} | {cam['focal_%']:.2f} |"
                  f" {cam['principal_px']:.1f} | {cam['rel_rotation_deg']:.2f} | "
                  f"{cam['centre_mm']:.1f} | {note} |", flush=True)


if __name__ == "__main__":
    main()
