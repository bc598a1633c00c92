"""Writing and reading a run's results (``octojax track --out DIR``).

Files in ``DIR``::

    backbone3d.npz   points (T, N, 3) world units, valid (T, N), reprojection_error (T, N) px,
                     time (T,) s, frame (T,) video frame indices, flags (T,)
    backbone2d.npz   points (V, T, N, 2) px, valid (V, T, N), flags (V, T)
    silhouettes.npz  masks (V, T, H, W) bool, frame (T,) video frame indices
    backbone3d.csv   long format: frame, time, s (arc length from the base), x, y, z, valid,
                     error
    run.json         config, versions, camera names, units (the calibration's world unit of
                     the 3D points, null when unknown), timings per stage (compile apart),
                     per-frame flags
"""

from __future__ import annotations

import csv
import json
import os
import platform
import uuid
from pathlib import Path

import numpy as np

from octojax.errors import InputError
from octojax.io.arrays import json_text, read_npz, write_npz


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


def _check_writable_below(out: Path, start: Path, hint: str) -> None:
    """``start`` or its nearest existing parent must be a writable folder, so that ``out``
    can be written there; an InputError naming ``out`` otherwise, ending "give " + ``hint``
    (with "{}" before "folder", filled with "writable " when the folder is not)."""
    parent = start.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{out}: cannot be made, {parent} is not a folder; give "
                         f"{hint.format('')}.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{out}: cannot write results there ({parent} is not writable); "
                         f"give {hint.format('writable ')}.")


def check_output_folder(out_dir: str | Path) -> Path:
    """``out_dir`` checked, before any work whose results would go there: an existing folder
    or one that can be made (its nearest existing parent a writable folder); an InputError
    naming it otherwise. Nothing is created."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; give --out a folder.")
    _check_writable_below(out, out, "--out a {}folder")
    return out


def check_output_files(paths: dict[str, str | Path | None]) -> dict[str, Path]:
    """Output files ({option: path}; None ones skipped) checked before any work: none a
    folder, each in a folder that exists or can be made, no two the same file. Returns
    {option: Path}; nothing is created."""
    out = {k: Path(p) for k, p in paths.items() if p is not None}
    seen = {}
    for option, path in out.items():
        if path.is_dir():
            raise InputError(f"{path}: is a folder; give {option} a file path.")
        _check_writable_below(path, path.parent, f"{option} a file in a {{}}folder")
        same = seen.setdefault(path.resolve(), option)
        if same != option:
            raise InputError(f"{same} and {option} name the same file {path}; give each its "
                             "own file.")
    return out


def write_replacing(path: Path, write) -> Path:
    """``write(file)`` into a temporary file beside ``path`` (parent folders created), then
    moved over ``path``: an earlier file there stays whole until the new one is (a failed
    write leaves it as it was) and may still be open elsewhere. Returns ``path``."""
    target = Path(path).resolve()  # through a link, to the file it names
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.stem}.{uuid.uuid4().hex[:8]}.tmp{target.suffix}")
    try:
        write(tmp)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return Path(path)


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
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "time", "s", "x", "y", "z", "valid", "error"])
        for t in range(result.points3d.shape[0]):
            P = result.points3d[t]
            seg = np.linalg.norm(np.diff(P, axis=0), axis=-1)
            s = np.concatenate([[0.0], np.cumsum(seg)])
            s = np.where(np.isfinite(P).all(axis=-1), s, np.nan)
            for k in range(P.shape[0]):
                w.writerow([int(result.frame[t]), f"{result.time[t]:.6f}", f"{s[k]:.4f}",
                            *(f"{c:.4f}" for c in P[k]), int(result.valid3d[t, k]),
                            f"{result.reprojection_error[t, k]:.4f}"])
    files["csv"] = path
    run = {
        "config": config or {},
        "versions": _versions(),
        "cameras": list(result.names),
        "units": result.units,
        "timings": result.timings,
        "frames": [{"frame": int(result.frame[t]), "valid": bool(result.valid_frames[t]),
                    "reasons": result.reasons[t]} for t in range(len(result.frame))],
        "valid_frames": int(result.valid_frames.sum()),
        "n_frames": int(len(result.frame)),
    }
    path = out / "run.json"
    path.write_text(json_text(run) + "\n", encoding="utf-8")
    files["run"] = path
    return files


# read_result's names of the backbone arrays: (file, array in it, shape)
_BACKBONES = {
    "points3d": ("backbone3d.npz", "points", "(T, N, 3)"),
    "valid3d": ("backbone3d.npz", "valid", "(T, N)"),
    "reprojection_error": ("backbone3d.npz", "reprojection_error", "(T, N)"),
    "time": ("backbone3d.npz", "time", "(T,)"), "frame": ("backbone3d.npz", "frame", "(T,)"),
    "flags3d": ("backbone3d.npz", "flags", "(T,)"),
    "points2d": ("backbone2d.npz", "points", "(V, T, N, 2)"),
    "valid2d": ("backbone2d.npz", "valid", "(V, T, N)"),
    "flags2d": ("backbone2d.npz", "flags", "(V, T)"),
}


def _read_backbone_files(out: Path) -> dict[str, np.ndarray]:
    """backbone3d.npz and backbone2d.npz of a result folder, under read_result's names."""
    if not (out / "backbone3d.npz").is_file():
        raise InputError(f"{out}: no backbone3d.npz here; is this an `octojax track --out` "
                         "folder?")
    files = {"backbone3d.npz": read_npz(out / "backbone3d.npz",
                                        required=("points", "valid", "time", "frame")),
             "backbone2d.npz": read_npz(out / "backbone2d.npz", required=("points", "valid"))}
    return {key: files[file].get(name) for key, (file, name, _) in _BACKBONES.items()}


def read_run(out_dir: str | Path) -> dict:
    """A result folder's run.json as a dict ({} when absent); an InputError naming it when it
    is not a JSON object with an object ``config`` and a list ``cameras``."""
    path = Path(out_dir) / "run.json"
    if not path.is_file():
        return {}
    try:
        run = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:  # ValueError: bad JSON or UTF-8
        raise InputError(f"{path}: not a readable run.json ({e}); run octojax track again or "
                         "delete it.") from None
    if not (isinstance(run, dict) and isinstance(run.get("config", {}), dict)
            and isinstance(run.get("cameras", []), list)):
        raise InputError(f"{path}: not a run.json (a JSON object with a config object and a "
                         "cameras list); run octojax track again or delete it.")
    return run


def _check_shapes(arrays: dict[str, np.ndarray], folder: Path | None) -> None:
    """Every array's shape against the points' (V, T, N); an InputError naming the file and
    array (the key for a result given in memory) that does not fit."""
    shape3, shape2 = arrays["points3d"].shape, arrays["points2d"].shape
    T, N = shape3[:2] if len(shape3) == 3 else (-1, -1)
    sizes = {"T": T, "N": N, "V": shape2[0] if shape2 else -1, "3": 3, "2": 2}
    for key, (file, name, dims) in _BACKBONES.items():
        want = tuple(sizes[d] for d in dims if d.isalnum())
        if key in arrays and arrays[key].shape != want:
            where = f"{folder / file}: {name}" if folder is not None else key
            fits = "" if key == "points3d" else (
                f" = {want} (the points' T = {T}, N = {N}, V = {sizes['V']})")
            raise InputError(f"{where} has shape {arrays[key].shape}, not {dims}{fits}; the "
                             "result's arrays do not fit together, run octojax track again.")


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
    (V camera names, calibration order; "cam0"… when the result has none, then ``named`` is
    False), ``units`` (the world unit of points3d, None when unknown) and ``run`` (run.json as
    a dict; {} when absent).
    """
    keys = ("points3d", "valid3d", "reprojection_error", "time", "frame", "points2d", "valid2d")
    folder = None
    if isinstance(source, str | Path):
        folder = Path(source)
        arrays = _read_backbone_files(folder)
        run = read_run(folder)
        names, units = run.get("cameras"), run.get("units")
    elif isinstance(source, dict):
        arrays, names, run = dict(source), source.get("names"), source.get("run", {})
        units = source.get("units", (run or {}).get("units"))
    elif hasattr(source, "points3d"):
        arrays = {k: getattr(source, k) for k in keys}
        names, run, units = getattr(source, "names", None), {}, getattr(source, "units", None)
    else:
        raise InputError(f"expected a result folder, a Result or read_result's dict; got "
                         f"{type(source).__name__}.")
    missing = [k for k in keys if k != "reprojection_error" and arrays.get(k) is None]
    if missing:
        raise InputError(f"the result lacks {', '.join(missing)}.")
    _check_shapes({k: np.asarray(a) for k, a in arrays.items()
                   if k in _BACKBONES and a is not None}, folder)
    out = {k: np.asarray(arrays[k]) for k in keys if arrays.get(k) is not None}
    T, N = out["points3d"].shape[:2]
    V = out["points2d"].shape[0]
    out.setdefault("reprojection_error", np.full((T, N), np.nan))
    out["named"] = names is not None
    names = tuple(f"cam{v}" for v in range(V)) if names is None else tuple(map(str, names))
    if len(names) != V:
        raise InputError(f"{len(names)} camera names for {V} views in the result.")
    if len(set(names)) != V:
        raise InputError(f"the result's camera names must be unique; got {', '.join(names)} "
                         "(rename the cameras in the calibration and in run.json's "
                         "\"cameras\").")
    out["names"], out["run"] = names, run or {}
    if units is not None and (not isinstance(units, str) or not units.strip()):
        raise InputError(f"the result's units must be a unit such as \"mm\"; got {units!r}.")
    out["units"] = units
    return out


def points_unit(arrays: dict, given: str | None = None, rig=None) -> str:
    """The unit of a result's 3D points for an export: ``given``, else the result's own
    (read_backbones' ``units``: the calibration it was tracked with), else the ``rig``'s;
    "unknown" when none says. An InputError when the result's and the rig's disagree."""
    if given is not None:
        if not isinstance(given, str) or not given.strip():
            raise InputError(f"`world_unit` (export --units) must be a unit such as \"mm\"; got "
                             f"{given!r}.")
        return given.strip()
    ours, theirs = arrays.get("units"), None if rig is None else rig.units
    if ours and theirs and ours != theirs:
        raise InputError(f"the calibration is in {theirs} but the result was tracked with one "
                         f"in {ours}; give the calibration it was tracked with (or the unit).")
    return ours or theirs or "unknown"
