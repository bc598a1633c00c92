"""A tracking result as a ``movement`` poses dataset (xarray; netCDF on disk).

Optional: ``pip install "octojax[movement]"``. The datasets are built by movement's own
``movement.io.load_poses.from_numpy``, so they are valid movement datasets by construction:

- :func:`to_movement_dataset`: the 3D backbone. ``position`` (time, space, keypoints,
  individuals) with space = x, y, z in world units, NaN where invalid; ``confidence`` (time,
  keypoints, individuals) 1 valid / 0 invalid; ``reprojection_error`` (time, keypoints,
  individuals) px. Coordinates: time = the result's time in seconds (from the start of the
  video files), ``frame`` (time,) video frame indices, keypoints "p000".."pNNN" base → tip,
  individuals = ["arm"]. Attributes: source_software "octojax", ds_type "poses", fps,
  time_unit "seconds", space_unit.
- :func:`to_movement_views`: the 2D backbones, the same with space = x, y in pixels and a
  ``view`` dimension (camera names), as ``movement.io.load_multiview_dataset`` builds it.

On disk (:func:`write_movement`) they are netCDF files, as movement saves its datasets;
:func:`read_movement` (``xarray.load_dataset`` + movement's dataset validator) reads them back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from octojax.errors import InputError
from octojax.io.nwb import node_names
from octojax.io.results import (
    check_output_files,
    points_unit,
    read_backbones,
    write_replacing,
)

_INSTALL = 'pip install "octojax[movement]"'


def require_modules():
    """The optional packages this export needs; an InputError saying how to install them."""
    try:
        import xarray as xr
        from movement.io import load_poses
        from movement.validators.datasets import ValidPosesInputs
    except ImportError as e:
        raise InputError(f"movement export needs movement ({e.name} is missing): "
                         f"{_INSTALL}") from None
    return xr, load_poses, ValidPosesInputs


def _fps(arrays: dict, fps: float | None) -> float | None:
    """The given fps, else the run config's, else the frame rate of the result's frames and
    times (the median of Δframe / Δtime, so that missing frames do not count); None for T < 2.
    An InputError when the fps is not a positive number."""
    who = "`fps`"
    if fps is None:
        fps, who = arrays["run"].get("config", {}).get("fps"), "run.json's config fps"
    if fps is None and len(arrays["time"]) > 1:
        dt = np.diff(np.asarray(arrays["time"], np.float64))
        df = np.diff(np.asarray(arrays["frame"], np.float64))
        ok = (dt > 0) & (df > 0)
        return round(float(np.median(df[ok] / dt[ok])), 6) if ok.any() else None
    if fps is None:
        return None
    if (isinstance(fps, bool) or not isinstance(fps, int | float | np.integer | np.floating)
            or not np.isfinite(fps) or fps <= 0):
        raise InputError(f"{who} must be a positive number (frames per second); got {fps!r}.")
    return float(fps)


def _poses(load_poses, points, valid, arrays, nodes, individual, fps, unit):
    """One movement poses dataset from points (T, N, D) and validity (T, N)."""
    import octojax

    ok = np.asarray(valid, bool) & np.all(np.isfinite(points), axis=-1)
    position = np.where(ok[..., None], points, np.nan).astype(np.float64)
    ds = load_poses.from_numpy(
        position_array=np.transpose(position, (0, 2, 1))[..., None],
        confidence_array=ok.astype(np.float64)[..., None], individual_names=[individual],
        keypoint_names=nodes, fps=fps, source_software="octojax")
    frame = np.asarray(arrays["frame"], np.int64)
    ds = ds.assign_coords(time=np.asarray(arrays["time"], np.float64) if fps else frame)
    ds = ds.assign_coords(frame=("time", frame))
    ds.attrs.update(source_software_version=octojax.__version__, space_unit=unit,
                    confidence_definition="1 valid, 0 invalid (position NaN)")
    return ds


def to_movement_dataset(source, *, individual: str = "arm", fps: float | None = None,
                        world_unit: str | None = None):
    """The 3D backbone of a result as a movement poses dataset (module docstring).

    ``source``: a result folder, a :class:`~octojax.pipeline.Result` or read_result's dict.
    ``fps``: defaults to the run's, else 1 / the median time step; ``world_unit`` (the
    dataset's ``space_unit``) to the calibration's, "unknown" when it does not say. Returns an
    ``xarray.Dataset`` with ``position`` (T, 3, N, 1).
    """
    _, load_poses, _ = require_modules()
    arrays = read_backbones(source)
    T, N = arrays["points3d"].shape[:2]
    ds = _poses(load_poses, arrays["points3d"], arrays["valid3d"], arrays, node_names(N),
                individual, _fps(arrays, fps), points_unit(arrays, world_unit))
    err = np.asarray(arrays["reprojection_error"], np.float64)[..., None]
    ds["reprojection_error"] = (("time", "keypoints", "individuals"), err,
                                {"units": "pixels"})
    ds.attrs["cameras"] = ", ".join(arrays["names"])
    return ds


def to_movement_views(source, *, individual: str = "arm", fps: float | None = None):
    """The 2D backbones of a result as one movement poses dataset with a ``view`` dimension
    (camera names): ``position`` (V, T, 2, N, 1) px, ``confidence`` (V, T, N, 1)."""
    xr, load_poses, _ = require_modules()
    arrays = read_backbones(source)
    N = arrays["points3d"].shape[1]
    fps = _fps(arrays, fps)
    views = [_poses(load_poses, arrays["points2d"][v], arrays["valid2d"][v], arrays,
                    node_names(N), individual, fps, "pixels")
             for v in range(len(arrays["names"]))]
    return xr.concat(views, dim=xr.DataArray(list(arrays["names"]), dims="view"))


def write_movement(source, path: str | Path | None = None, *,
                   views_path: str | Path | None = None, individual: str = "arm",
                   fps: float | None = None, world_unit: str | None = None
                   ) -> dict[str, Path]:
    """Write the 3D backbone to ``path`` and/or the 2D backbones to ``views_path`` as movement
    netCDF files. Returns {"movement": path, "movement_views": views_path}, those given."""
    files = check_output_files({"`path`": path, "`views_path`": views_path})
    if not files:
        raise InputError("write_movement: give `path` (3D backbone) and/or `views_path` (2D).")
    datasets = {}
    if path is not None:
        datasets["movement"] = files["`path`"], to_movement_dataset(
            source, individual=individual, fps=fps, world_unit=world_unit)
    if views_path is not None:
        datasets["movement_views"] = files["`views_path`"], to_movement_views(
            source, individual=individual, fps=fps)
    for file, ds in datasets.values():
        write_replacing(file, ds.to_netcdf)
    return {key: file for key, (file, _) in datasets.items()}


def read_movement(path: str | Path):
    """Load a movement netCDF file into memory and check it with movement's poses validator
    (required variables ``position``, ``confidence`` and dimensions)."""
    xr, _, ValidPosesInputs = require_modules()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: netCDF file not found.")
    try:
        ds = xr.load_dataset(path)
    except (OSError, ValueError) as e:  # ValueError: no backend reads it
        raise InputError(f"{path}: not a netCDF file xarray can read ({type(e).__name__}); "
                         "give a file written by write_movement (octojax export --movement)."
                         ) from None
    try:
        ValidPosesInputs.validate(ds)
    except (TypeError, ValueError) as e:
        raise InputError(f"{path}: not a movement poses dataset ({e}).") from None
    return ds
