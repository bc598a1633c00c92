"""How far the annotator's automatic proposals go alone ("one look and save"): on rendered
scenes, the proposed silhouette's IoU with the truth, where the true base and tip lie from the
proposed polygons, and `octojax track` on the proposals saved unchanged (frames with a 3D
backbone, 3D error against the truth).

    python experiments/eval_annotate.py [--out DIR] [--scenes reach:10 swing:10 ...]

Float32 throughout, as the CLI runs. Prints one row per scene and view.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import tomlkit


def _inside(polygon, point) -> float:
    return cv2.pointPolygonTest(np.asarray(polygon, np.float32).reshape(-1, 1, 2),
                                (float(point[0]), float(point[1])), True)


def main() -> None:
    from octojax.cli import main as cli
    from octojax.io.annotate import AnnotationSession
    from octojax.io.scene import write_scene
    from octojax.segment.video import upscale
    from octojax.synth import make_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("eval-annotate"))
    ap.add_argument("--scenes", nargs="+", default=["reach:10", "reach:20", "swing:10",
                                                     "curl:10"],
                    help="preset:frames, 320×240, easy, seed 0")
    args = ap.parse_args()
    rows = []
    for spec in args.scenes:
        preset, frames = spec.split(":")
        scene = make_scene(preset, "easy", views=2, frames=int(frames), size=(320, 240), seed=0)
        folder = args.out / spec.replace(":", "_")
        cfg = write_scene(scene, folder)["config"]
        doc = tomlkit.parse(cfg.read_text())
        doc.remove("annotation")
        cfg.write_text(tomlkit.dumps(doc))
        t0 = time.perf_counter()
        session = AnnotationSession(cfg)
        t_session = time.perf_counter() - t0
        for v, view in enumerate(session.views):
            st = session.state(v)
            a, b = view.window
            sil = upscale(np.isin(view.labels(st["level"]), st["chosen"]), view.size)
            truth = scene.masks[v, a:b]
            iou = (sil & truth).sum((1, 2)) / np.maximum((sil | truth).sum((1, 2)), 1)
            base = [_inside(st["proximal_polygon"], p) > -6 for p in scene.backbone2d[v, a:b, 0]]
            tip = [_inside(st["distal_polygon"], p) > -6 for p in scene.backbone2d[v, a:b, -1]]
            rows.append({"scene": spec, "view": v, "level": st["level"],
                         "n_levels": view.n_levels, "clicks": len(st["clicks"]),
                         "iou_median": float(np.median(iou)), "iou_min": float(iou.min()),
                         "base_near": float(np.mean(base)), "tip_near": float(np.mean(tip)),
                         "session_s": t_session})
        session.save()
        out = folder / "result"
        rc = cli(["track", str(cfg), "--out", str(out), "--no-report"])
        run = json.loads((out / "run.json").read_text())
        from octojax.io import read_npz
        from octojax.io.results import read_result
        from octojax.metrics import evaluate

        ev = evaluate(read_result(out), read_npz(folder / "truth.npz"))
        for r in rows:
            if r["scene"] == spec:
                r |= {"track_rc": rc, "valid": f"{run['valid_frames']}/{run['n_frames']}",
                      "err3d_median_pct": ev["backbone3d"]["median_percent"]}
        print(json.dumps([r for r in rows if r["scene"] == spec]), flush=True)
    print()
    keys = ["scene", "view", "level", "n_levels", "clicks", "iou_median", "iou_min",
            "base_near", "tip_near", "valid", "err3d_median_pct", "session_s"]
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(f"{r.get(k):.2f}" if isinstance(r.get(k), float) else str(r.get(k))
                         for k in keys))


if __name__ == "__main__":
    main()
