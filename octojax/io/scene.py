"""Writing a synthetic scene (``octojax.synth.Scene``) to a folder, ready for ``octojax track``.

Layout of ``OUTDIR``::

    cam0.avi, cam1.avi, …      lossless FFV1 grayscale videos (or cam0/, … PNG folders)
    calibration.toml           the cameras, octojax TOML
    calibration_dlt.csv        the same as 11 DLT coefficients per camera (rigs without distortion)
    truth.npz                  backbone3d (T, n, 3) mm, backbone2d (V, T, n, 2) px,
                               masks (V, T, H, W) bool, radius (n,) mm, time (T,) s, length (T,) mm
    config.toml                a ready-to-run config: recording + the two user annotations
    calibration_object/        points_world.csv, points_cam<v>.csv, cam<v>.png
    scene.json                 the parameters that made the scene
    preview.png                (with preview=True) start/middle/end frame per view + true backbone

Every file is byte-identical for the same scene parameters and seed.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import tomlkit

from octojax.errors import InputError
from octojax.io.arrays import write_npz
from octojax.io.calibration import write_calibration
from octojax.io.config import point_rows
from octojax.io.points import write_points_csv
from octojax.io.video import write_image_folder, write_video

log = logging.getLogger(__name__)


def scene_config(scene, videos: list[str], calibration: str = "calibration.toml"):
    """The ``octojax track`` config document (tomlkit) for a scene: recording + annotations."""
    doc = tomlkit.document()
    doc.add(tomlkit.comment("octojax track config, written by `octojax synth` from the truth."))
    doc.add(tomlkit.comment("Ground truth for `octojax evaluate`: truth.npz beside this file."))
    rec = tomlkit.table()
    rec.add("videos", videos)
    rec["videos"].comment("one per camera, in calibration order")
    rec.add("calibration", calibration)
    rec.add("fps", float(scene.fps))
    rec.add("frames", [0, int(scene.videos.shape[1])])
    rec["frames"].comment("[start, stop)")
    doc.add("recording", rec)
    annotations = tomlkit.aot()
    for note in scene.annotations:
        t = tomlkit.table()
        t.add("level", "auto")
        t.add("clicks", [[note.click[0], note.click[1], note.click[2]]])
        t["clicks"].comment("(x, y, frame) inside the arm")
        t.add("proximal_polygon", point_rows(note.proximal_polygon))
        t.add("distal_polygon", point_rows(note.distal_polygon))
        annotations.append(t)
    doc.add("annotation", annotations)
    recon = tomlkit.table()
    recon.add("n_points", int(scene.movement.backbone.shape[1]))
    doc.add("reconstruction", recon)
    return doc


def write_scene(scene, outdir, *, video_format: str = "avi", preview: bool = False) -> dict:
    """Write every file of a scene into ``outdir``; returns {name: Path}. Over an earlier
    scene (``scene.json`` there), the scene files this one does not write — another camera's
    video, a DLT CSV beside a distorted rig, an old preview — are removed: they would not
    match the new scene."""
    from octojax.viz import contact_sheet

    out = Path(outdir)
    earlier = _scene_files(out) if (out / "scene.json").is_file() else set()
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    V = scene.videos.shape[0]
    names = list(scene.rig.names)
    videos = []
    for v in range(V):
        if video_format == "avi":
            p = write_video(out / f"{names[v]}.avi", scene.videos[v], scene.fps)
        elif video_format == "images":
            p = write_image_folder(out / names[v], scene.videos[v])
        else:
            raise InputError(f"`video_format` must be 'avi' or 'images'; got {video_format!r}.")
        videos.append(p.name)
        files[f"video_{names[v]}"] = p
    files["calibration"] = write_calibration(scene.rig, out / "calibration.toml",
                                             format="octojax")
    if not np.any(np.asarray(scene.rig.cameras.distortion)):
        files["calibration_dlt"] = write_calibration(scene.rig, out / "calibration_dlt.csv",
                                                     format="dlt")
    else:
        log.info("lens distortion: the DLT CSV (no distortion model) is not written")
    m = scene.movement
    files["truth"] = write_npz(out / "truth.npz", backbone3d=m.backbone,
                               backbone2d=scene.backbone2d, masks=scene.masks, radius=m.radius,
                               time=m.time, length=m.length)
    cfg = out / "config.toml"
    cfg.write_text(tomlkit.dumps(scene_config(scene, videos)), encoding="utf-8")
    files["config"] = cfg
    obj = out / "calibration_object"
    co = scene.calibration_object
    files["points_world"] = write_points_csv(obj / "points_world.csv", co.points_world,
                                             ["x_mm", "y_mm", "z_mm"])
    for v in range(V):
        write_points_csv(obj / f"points_{names[v]}.csv", co.points_image[v], ["x_px", "y_px"])
        cv2.imwrite(str(obj / f"{names[v]}.png"),
                    (np.clip(co.images[v], 0, 1) * 255 + 0.5).astype(np.uint8))
    meta = out / "scene.json"
    meta.write_text(json.dumps(scene.params, indent=2, sort_keys=True) + "\n",
                    encoding="utf-8")
    files["scene"] = meta
    if preview:
        sheet = contact_sheet(scene.videos, scene.backbone2d, labels=names)
        p = out / "preview.png"
        cv2.imwrite(str(p), sheet)
        files["preview"] = p
    written = set(files.values()) | {obj / f for n in names for f in (f"{n}.png",
                                                                      f"points_{n}.csv")}
    for stale in earlier - written:
        if stale.is_dir():
            shutil.rmtree(stale)
        else:
            stale.unlink(missing_ok=True)
    return files


_CAMERA = re.compile(r"cam\d+")


def scene_files(out: Path) -> set[Path]:
    """Every file in ``out`` that :func:`write_scene` writes (or an earlier scene left)."""
    fixed = ("config.toml", "calibration.toml", "truth.npz", "scene.json",
             "calibration_object/points_world.csv")
    return _scene_files(out) | {out / f for f in fixed if (out / f).exists()}


def _scene_files(out: Path) -> set[Path]:
    """The files an ``octojax synth`` scene in ``out`` may hold per camera or option: camera
    videos (``cam<v>.avi`` or ``cam<v>/``), the calibration object's per-camera files, the DLT
    CSV and the preview."""
    found = {p for p in out.glob("cam*") if _CAMERA.fullmatch(p.stem)
             and (p.suffix == ".avi" or p.is_dir())}
    found |= {p for p in (out / "calibration_object").glob("*")
              if _CAMERA.fullmatch(p.stem.removeprefix("points_"))}
    return found | {p for p in (out / "calibration_dlt.csv", out / "preview.png") if p.exists()}
