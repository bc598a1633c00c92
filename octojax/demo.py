"""The built-in demo: the whole pipeline on a synthetic recording octojax renders itself.

``run_demo`` renders a scene (``octojax.synth``: two 640×480 cameras, 20 frames of a reaching
arm by default, with its ground truth), writes it as a user would have it (videos,
calibration, config with the two user annotations), runs ``octojax track`` on it, and
measures the result against the truth (``octojax evaluate``).

Silhouettes: the demo hands the pipeline the renderer's silhouettes through the config's
``[segmentation] masks`` — the route a lab with its own segmenter takes — so that its figures
measure stages 2–4 (skeleton, 2D and 3D backbones) on exact silhouettes; without ``masks`` the
pipeline runs SWA (§3.1) from the config's clicks (``octojax segment``).

``demo_rig`` and ``calibration_frame`` are a small fixed rig and calibration object for
examples and tests of the geometry stage.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tomlkit

from octojax.geometry import Camera, Rig, look_at


def demo_rig(baseline_deg: float = 80.0, distance_mm: float = 700.0) -> Rig:
    """Two 640×480 cameras on a circle around the workspace, ``baseline_deg`` apart."""
    cams = []
    for az in (-baseline_deg / 2, baseline_deg / 2):
        a = np.deg2rad(az)
        R, t = look_at([distance_mm * np.cos(a), distance_mm * np.sin(a), 150.0], (0, 0, 40))
        K = np.array([[900.0, 0.0, 320.0], [0.0, 900.0, 240.0], [0.0, 0.0, 1.0]])
        cams.append(Camera.from_krt(K, R, t, distortion=[-0.12, 0.08, 0.0, 0.0, 0.0]))
    return Rig.from_cameras(cams, names=("left", "right"), image_sizes=((640, 480),) * 2,
                            units="mm")


def calibration_frame(spacing_mm: float = 50.0, n: int = 4) -> np.ndarray:
    """Marker positions of a cubic calibration frame: an n×n×n lattice, (n³, 3) mm."""
    g = (np.arange(n) - (n - 1) / 2) * spacing_mm
    X, Y, Z = np.meshgrid(g, g, g + 40.0, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)


def run_demo(out_dir: str | Path, preset: str = "reach", difficulty: str = "medium",
             seed: int = 0, frames: int = 20, progress=None, write_pictures: bool = True
             ) -> dict:
    """Render, track and evaluate one synthetic recording; returns the evaluation dict
    (:func:`octojax.metrics.evaluate`) with ``files`` and ``timings`` added.

    Writes ``out_dir/scene/`` (the recording, truth.npz, config.toml, masks_<cam>.npz) and
    ``out_dir/result/`` (what ``octojax track`` writes, plus evaluation.json); with
    ``write_pictures`` also the overlays, the 3D figure, the kinematics and report.html
    (:func:`octojax.io.report.write_report`, with the truth).
    """
    from octojax.io import write_npz
    from octojax.io.arrays import json_text
    from octojax.io.config import load_config
    from octojax.io.report import write_report
    from octojax.io.results import read_result, write_result
    from octojax.io.scene import write_scene
    from octojax.metrics import evaluate
    from octojax.pipeline import run
    from octojax.synth import make_scene

    out = Path(out_dir)
    scene = make_scene(preset, difficulty, views=2, frames=frames, seed=seed)
    scene_dir = out / "scene"
    files = write_scene(scene, scene_dir)
    masks = []
    for v, name in enumerate(scene.rig.names):
        masks.append(write_npz(scene_dir / f"masks_{name}.npz", masks=scene.masks[v]).name)
    cfg_path = files["config"]
    doc = tomlkit.parse(cfg_path.read_text(encoding="utf-8"))
    seg = tomlkit.table()
    seg.add(tomlkit.comment("the renderer's silhouettes, standing in for SWA (without masks, SWA"
                            " runs from the clicks)"))
    seg.add("masks", masks)
    doc.add("segmentation", seg)
    cfg_path.write_text(tomlkit.dumps(doc), encoding="utf-8")

    config = load_config(cfg_path)
    result = run(config, progress)
    result_dir = out / "result"
    written = write_result(result, result_dir, config.to_dict())
    truth = dict(np.load(scene_dir / "truth.npz"))
    report = evaluate(read_result(result_dir), truth)
    (result_dir / "evaluation.json").write_text(json_text(report) + "\n",
                                                  encoding="utf-8")
    if write_pictures:
        written |= write_report(result_dir, truth=scene_dir / "truth.npz", progress=progress)
    report["files"] = [str(p) for p in written.values()] + [str(result_dir / "evaluation.json")]
    report["timings"] = result.timings
    report["config"] = str(cfg_path)
    return report
