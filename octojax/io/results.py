"""Writing and reading a run's results (``octojax track --out DIR``).

Files in ``DIR``::

    backbone3d.npz   points (T, N, 3) world units, valid (T, N), reprojection_error (T, N) px,
                     time (T,) s, frame (T,) video frame indices, flags (T,)
    backbone2d.npz   points (V, T, N, 2) px, valid (V, T, N), flags (V, T)
    silhouettes.npz  masks (V, T, H, W) bool
    backbone3d.csv   long format: frame, time, s (arc length from the base), x, y, z, valid,
                     error
    run.json         config, versions, timings per stage (compile apart), per-frame flags
"""

from __future__ import annotations

import csv
import json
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
        "silhouettes": write_npz(out / "silhouettes.npz", masks=result.masks),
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


def read_result(out_dir: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a result folder: points3d, valid3d, reprojection_error, time, frame,
    flags3d, points2d, valid2d, flags2d, masks."""
    out = Path(out_dir)
    if not (out / "backbone3d.npz").is_file():
        raise InputError(f"{out}: no backbone3d.npz here; is this an `octojax track --out` "
                         "folder?")
    b3 = read_npz(out / "backbone3d.npz", required=("points", "valid", "time", "frame"))
    b2 = read_npz(out / "backbone2d.npz", required=("points", "valid"))
    m = read_npz(out / "silhouettes.npz", required=("masks",))
    return {"points3d": b3["points"], "valid3d": b3["valid"],
            "reprojection_error": b3["reprojection_error"], "time": b3["time"],
            "frame": b3["frame"], "flags3d": b3["flags"], "points2d": b2["points"],
            "valid2d": b2["valid"], "flags2d": b2["flags"], "masks": m["masks"]}
