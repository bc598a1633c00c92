"""Writing and reading a run's results (``octojax track --out DIR``).

Files in ``DIR``::

    backbone3d.npz   points (T, N, 3) world units, valid (T, N), reprojection_error (T, N) px,
                     time (T,) s, frame (T,) video frame indices, flags (T,)
    backbone2d.npz   points (V, T, N, 2) px, valid (V, T, N), flags (V, T)
    silhouettes.npz  masks (V, T, H, W) bool, frame (T,) video frame indices
    backbone3d.csv   long format: frame, time, s (arc length from the base), x, y, z, valid,
                     error
    run.json         config, versions, timings per stage (compile apart), per-frame flags
"""

from __future__ import annotations

import csv
import json
import os
import platform
from pathlib import Path

import numpy as np

from octojax.errors import InputError
from octojax.io.arrays import read_npz, write_npz


def _versions() -> dict:
    import cv2
    import equinox
    import jax
    import skimage

    import octojax

    return {"octojax": octojax.__version__, "jax": jax.__version__,
            "jax_backend": jax.default_backend(), "equinox": equinox.__version__,
            "numpy": np.__version__, "opencv": cv2.__version__, "scikit-image": skimage.__version__,
            "python": platform.python_version()}


def check_output_folder(out_dir: str | Path) -> Path:
    """``out_dir`` checked, before any work whose results would go there: an existing folder
    or one that can be made (its nearest existing parent a writable folder); an InputError
    naming it otherwise. Nothing is created."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; give --out a folder.")
    parent = out.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{out}: cannot be made, {parent} is not a folder; give --out a "
                         "folder.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{out}: cannot write results there ({parent} is not writable); "
                         "give --out a writable folder.")
    return out


def write_result(result, out_dir: str | Path, config: dict | None = None) -> dict[str, Path]:
    """Write every result file into ``out_dir`` (created); returns {name: path}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "backbone3d": write_npz(out / "backbone3d.npz", points=result.points3d,
                                valid=result.valid3d,
                                reprojection_error=result.reprojection_error,
                                time=result.time, frame=result.frame, flags=result.flags3d),
        "backbone2d": write_npz(out / "backbone2d.npz", points=result.points2d,
                                valid=result.valid2d, flags=result.flags2d),
        "silhouettes": write_npz(out / "silhouettes.npz", masks=result.masks,
                                 frame=result.frame),
    }
    path = out / "backbone3d.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "time", "s", "x", "y", "z", "valid", "error"])
        for t in range(result.points3d.shape[0]):
            P = result.points3d[t]
            seg = np.linalg.norm(np.diff(P, axis=0), axis=-1)
            s = np.concatenate([[0.0], np.cumsum(seg)])
            for k in range(P.shape[0]):
                w.writerow([int(result.frame[t]), f"{result.time[t]:.6f}", f"{s[k]:.4f}",
                            *(f"{c:.4f}" for c in P[k]), int(result.valid3d[t, k]),
                            f"{result.reprojection_error[t, k]:.4f}"])
    files["csv"] = path
    run = {
        "config": config or {},
        "versions": _versions(),
        "cameras": list(result.names),
        "timings": result.timings,
        "frames": [{"frame": int(result.frame[t]), "valid": bool(result.valid_frames[t]),
                    "reasons": result.reasons[t]} for t in range(len(result.frame))],
        "valid_frames": int(result.valid_frames.sum()),
        "n_frames": int(len(result.frame)),
    }
    path = out / "run.json"
    path.write_text(json.dumps(run, indent=2) + "\n")
    files["run"] = path
    return files


def _read_backbone_files(out: Path) -> dict[str, np.ndarray]:
    """backbone3d.npz and backbone2d.npz of a result folder, under read_result's names."""
    if not (out / "backbone3d.npz").is_file():
        raise InputError(f"{out}: no backbone3d.npz here; is this an `octojax track --out` "
                         "folder?")
    b3 = read_npz(out / "backbone3d.npz", required=("points", "valid", "time", "frame"))
    b2 = read_npz(out / "backbone2d.npz", required=("points", "valid"))
    return {"points3d": b3["points"], "valid3d": b3["valid"],
            "reprojection_error": b3.get("reprojection_error"), "time": b3["time"],
            "frame": b3["frame"], "flags3d": b3.get("flags"), "points2d": b2["points"],
            "valid2d": b2["valid"], "flags2d": b2.get("flags")}


def read_result(out_dir: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a result folder: points3d, valid3d, reprojection_error, time, frame,
    flags3d, points2d, valid2d, flags2d, masks."""
    out = Path(out_dir)
    arrays = _read_backbone_files(out)
    arrays["masks"] = read_npz(out / "silhouettes.npz", required=("masks",))["masks"]
    return arrays


def read_backbones(source) -> dict:
    """The backbones of a result, without its silhouettes, for exports.

    ``source`` is a result folder (``octojax track --out DIR``), a
    :class:`~octojax.pipeline.Result`, or the dict :func:`read_result` gives. Returns numpy
    arrays points3d (T, N, 3) world units, valid3d (T, N), reprojection_error (T, N) px,
    time (T,) s, frame (T,), points2d (V, T, N, 2) px, valid2d (V, T, N), plus ``names``
    (V camera names, calibration order) and ``run`` (run.json as a dict; {} when absent).
    """
    keys = ("points3d", "valid3d", "reprojection_error", "time", "frame", "points2d", "valid2d")
    if isinstance(source, str | Path):
        out = Path(source)
        arrays = _read_backbone_files(out)
        run_path = out / "run.json"
        run = json.loads(run_path.read_text()) if run_path.is_file() else {}
        names = run.get("cameras")
    elif isinstance(source, dict):
        arrays, names, run = dict(source), source.get("names"), source.get("run", {})
    elif hasattr(source, "points3d"):
        arrays = {k: getattr(source, k) for k in keys}
        names, run = getattr(source, "names", None), {}
    else:
        raise InputError(f"expected a result folder, a Result or read_result's dict; got "
                         f"{type(source).__name__}.")
    missing = [k for k in keys if k != "reprojection_error" and arrays.get(k) is None]
    if missing:
        raise InputError(f"the result lacks {', '.join(missing)}.")
    out = {k: np.asarray(arrays[k]) for k in keys if arrays.get(k) is not None}
    T, N = out["points3d"].shape[:2]
    V = out["points2d"].shape[0]
    if out["points3d"].shape != (T, N, 3) or out["points2d"].shape[1:] != (T, N, 2):
        raise InputError(f"points3d {out['points3d'].shape} and points2d "
                         f"{out['points2d'].shape} do not fit (T, N, 3) and (V, T, N, 2).")
    out.setdefault("reprojection_error", np.full((T, N), np.nan))
    names = tuple(f"cam{v}" for v in range(V)) if names is None else tuple(map(str, names))
    if len(names) != V:
        raise InputError(f"{len(names)} camera names for {V} views in the result.")
    out["names"], out["run"] = names, run or {}
    return out
