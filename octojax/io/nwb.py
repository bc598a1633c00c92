"""A tracking result as an NWB file (Neurodata Without Borders) through ``ndx-pose`` ≥ 0.4.

Optional: ``pip install "octojax[nwb]"`` (pynwb, ndx-pose). Layout of the file::

    /general/devices/<camera>          ndx_pose.CalibratedCamera per view: intrinsic_matrix K
                                       (3, 3) px, rotation_matrix R (3, 3) and
                                       translation_vector t (3,) world → camera
                                       (x_cam = R x_world + t), distortion_coefficients
                                       (k1, k2, p1, p2, k3); a plain Device without a rig
    /processing/behavior/
        Skeletons/backbone             Skeleton: nodes "p000".."pNNN" base → tip, edges
                                       chaining them
        backbone                       MultiCameraPoseEstimation (skeleton → backbone)
            p000 … pNNN                PoseEstimationSeries (T, 3) world units, NaN where
                                       invalid, confidence 1 valid / 0 invalid, timestamps s
            <camera>                   PoseEstimation per view (device → its camera), holding
                p000 … pNNN            PoseEstimationSeries (T, 2) px, NaN where invalid
        cameras                        DynamicTable: camera order (calibration order), image
                                       width and height (-1 unknown)
        reprojection_error             TimeSeries (T, N) px
        video_frame                    TimeSeries (T,) frame indices in the video files

Every series shares the timestamps of ``p000`` (the result's time, seconds from the start of
the video files). ndx-pose 0.4 stores 3D estimates from several cameras in a
MultiCameraPoseEstimation with one PoseEstimation per camera view (pixels); older ndx-pose
versions have neither type nor CalibratedCamera and are refused.
"""

from __future__ import annotations

import datetime
import logging
import uuid
from pathlib import Path

import numpy as np

from octojax.errors import InputError
from octojax.io.results import (
    check_output_files,
    points_unit,
    read_backbones,
    write_replacing,
)

log = logging.getLogger(__name__)

_INSTALL = 'pip install "octojax[nwb]"'
_PIXEL_FRAME = ("(0, 0) is the centre of the top-left pixel; x to the right (column), y down "
                "(row), in pixels of the camera's image")
_CONFIDENCE = "1 where octojax marked the point valid, 0 where invalid (position NaN)"
_NWB_UNITS = {"mm": "millimeters", "cm": "centimeters", "m": "meters"}
_SKELETON = "backbone"  # the Skeleton's and the MultiCameraPoseEstimation's name
# what the MultiCameraPoseEstimation group holds beside the cameras' PoseEstimations (ndx-pose
# 0.4): the 3D series (named by node), the link to the skeleton and these datasets
_POSE_FIELDS = ("description", "scorer", "source_software")


def require_modules():
    """The optional packages this export needs; an InputError saying how to install them."""
    try:
        import ndx_pose
        import pynwb
    except ImportError as e:
        raise InputError(f"NWB export needs pynwb and ndx-pose ({e.name} is missing): "
                         f"{_INSTALL}") from None
    if not hasattr(ndx_pose, "MultiCameraPoseEstimation"):
        raise InputError("NWB export needs ndx-pose >= 0.4 (MultiCameraPoseEstimation, "
                         f"CalibratedCamera); pip install -U ndx-pose, or {_INSTALL}")
    return pynwb, ndx_pose


def node_names(n: int) -> list[str]:
    """Names of the N backbone points, base → tip: "p000", "p001", …"""
    width = max(3, len(str(n - 1)))
    return [f"p{k:0{width}d}" for k in range(n)]


def _check_camera_names(names: tuple[str, ...], nodes: list[str]) -> None:
    """Camera names an NWB file can hold as the names of the cameras' PoseEstimations (beside
    the 3D series in one group) and Devices; an InputError naming the first that cannot."""
    taken = dict.fromkeys(nodes, "the 3D series of a backbone point")
    taken |= dict.fromkeys(_POSE_FIELDS, "a dataset of ndx-pose's MultiCameraPoseEstimation")
    taken[_SKELETON] = "the link to the skeleton"
    rename = ("rename the camera (in the calibration and in the result's run.json "
              "\"cameras\").")
    for name in names:
        if not name or "/" in name or ":" in name:
            raise InputError(f"camera name {name!r} cannot be stored in an NWB file (names "
                             f"must be non-empty, without '/' or ':'); {rename}")
        if name in taken:
            raise InputError(f"camera name {name!r} is taken in the NWB file by {taken[name]}; "
                             f"{rename}")


def _rig_of(arrays: dict, rig):
    """The rig to store: ``rig`` (a Rig or a calibration file), else the run.json config's
    calibration file when it still exists, else None (with a warning)."""
    from octojax.geometry import Rig
    from octojax.io.calibration import read_calibration

    if isinstance(rig, Rig):
        return rig
    if rig is not None:
        return read_calibration(rig)
    path = arrays["run"].get("config", {}).get("calibration")
    if path and Path(path).is_file():
        return read_calibration(path)
    where = f"run.json names {path}, which is not there" if path else "the result names none"
    log.warning("NWB export: no calibration (%s); the cameras are written without it. Pass "
                "rig= (a Rig or a calibration file) to include it.", where)
    return None


def _camera_arrays(rig, names: tuple[str, ...], named: bool) -> dict | None:
    """The rig's arrays (rig_arrays, plus R) in the result's camera order: matched by name
    when the result names its cameras (``named``), else by position."""
    import cv2

    from octojax.geometry import Rig
    from octojax.io.calibration import rig_arrays

    if rig is None:
        return None
    if len(rig) != len(names):
        raise InputError(f"the rig has {len(rig)} cameras but the result {len(names)} views; "
                         "give the calibration the result was tracked with.")
    if named and rig.names != names:
        if set(rig.names) != set(names):
            raise InputError(f"the calibration's cameras ({', '.join(rig.names)}) are not the "
                             f"result's ({', '.join(names)}); give the calibration the result "
                             "was tracked with.")
        order = [rig.names.index(n) for n in names]
        rig = Rig.from_cameras([rig[i] for i in order], names,
                               [rig.image_sizes[i] for i in order], rig.units)
    data = rig_arrays(rig)
    data["R"] = np.stack([cv2.Rodrigues(r)[0] for r in data["rvec"]])
    return data


def write_nwb(
    source,
    path: str | Path,
    *,
    rig=None,
    session_description: str = "3D backbone of an elongated soft body tracked with octojax",
    identifier: str | None = None,
    session_start_time: datetime.datetime | None = None,
    world_unit: str | None = None,
) -> Path:
    """Write a tracking result as an NWB file (layout in the module docstring).

    Parameters
    ----------
    source : result folder, :class:`~octojax.pipeline.Result` or read_result's dict
        3D backbones (T, N, 3), 2D backbones (V, T, N, 2) px, validity, time (T,) s.
    path : str or Path
        The .nwb file (overwritten; parent folders created).
    rig : Rig, calibration file or None
        The cameras' calibration; None: the calibration file in the folder's run.json. Its
        cameras are matched to the result's by name (by position when the result has none).
    session_description, identifier, session_start_time :
        NWB file metadata; identifier defaults to a random UUID, session_start_time (the start
        of the video files, timezone-aware) to now, with a warning.
    world_unit : str, optional
        Unit of the 3D points; default: the calibration's (run.json's ``units``, else the
        rig's; "mm" is written "millimeters"), "unknown" with a warning when neither says.

    Returns
    -------
    Path
        The written file.
    """
    pynwb, ndx_pose = require_modules()
    from hdmf.common import DynamicTable, VectorData

    import octojax

    path = check_output_files({"`path`": path})["`path`"]
    arrays = read_backbones(source)
    names = arrays["names"]
    T, N = arrays["points3d"].shape[:2]
    V = len(names)
    nodes = node_names(N)
    _check_camera_names(names, nodes)
    rig = _rig_of(arrays, rig)
    cams = _camera_arrays(rig, names, arrays["named"])
    world_unit = points_unit(arrays, world_unit, rig)
    if world_unit == "unknown":
        log.warning("NWB export: the calibration does not say its world unit; the 3D points "
                    "are written in unit \"unknown\". Pass world_unit= to name it.")
    world_unit = _NWB_UNITS.get(world_unit, world_unit)
    if session_start_time is None:
        log.warning("NWB export: session_start_time not given; using the current time.")
        session_start_time = datetime.datetime.now(datetime.UTC)
    nwb = pynwb.NWBFile(session_description=session_description,
                        identifier=identifier or str(uuid.uuid4()),
                        session_start_time=session_start_time,
                        was_generated_by=[["octojax", octojax.__version__]])

    devices = []
    for v, name in enumerate(names):
        if cams is None:
            dev = pynwb.device.Device(name=name, description="camera (calibration not given)")
        else:
            w_h = cams["sizes"][v]
            size = "unknown size" if w_h is None else f"{w_h[0]}x{w_h[1]} px"
            dev = ndx_pose.CalibratedCamera(
                name=name,
                description=(f"camera {v} of {V} ({size}); pinhole with OpenCV distortion "
                             f"(k1, k2, p1, p2, k3); x_cam = R x_world + t, t in {world_unit}"),
                intrinsic_matrix=cams["K"][v], rotation_matrix=cams["R"][v],
                translation_vector=cams["tvec"][v], distortion_coefficients=cams["dist"][v])
        nwb.add_device(dev)
        devices.append(dev)

    edge_dtype = np.uint8 if N <= 256 else np.uint16 if N <= 65536 else np.uint32
    edges = np.stack([np.arange(N - 1), np.arange(1, N)], axis=1).astype(edge_dtype)
    skeleton = ndx_pose.Skeleton(name=_SKELETON, nodes=nodes, edges=edges)
    time = np.asarray(arrays["time"], np.float64)

    def series(points, valid, unit, reference_frame, timestamps):
        ok = np.asarray(valid, bool) & np.all(np.isfinite(points), axis=-1)
        data = np.where(ok[..., None], points, np.nan).astype(np.float64)
        out = []
        for k, node in enumerate(nodes):
            s = ndx_pose.PoseEstimationSeries(
                name=node, data=data[:, k], unit=unit, reference_frame=reference_frame,
                timestamps=timestamps if timestamps is not None else out[0],
                confidence=ok[:, k].astype(np.float32), confidence_definition=_CONFIDENCE,
                description=f"backbone point {k} (0: base, {N - 1}: tip)")
            out.append(s)
            timestamps = None
        return out

    series3d = series(arrays["points3d"], arrays["valid3d"], world_unit,
                      f"the calibration's world frame ({world_unit}), right-handed", time)
    version = octojax.__version__
    views = [ndx_pose.PoseEstimation(
        name=name, pose_estimation_series=series(
            arrays["points2d"][v], arrays["valid2d"][v], "pixels", _PIXEL_FRAME, series3d[0]),
        description=f"2D backbone of view {v} ({name}), base → tip, in pixels",
        device=devices[v], skeleton=skeleton, source_software="octojax",
        source_software_version=version) for v, name in enumerate(names)]
    multi = ndx_pose.MultiCameraPoseEstimation(
        name=_SKELETON, pose_estimation_series=series3d, pose_estimations=views,
        description=(f"3D backbone, {N} points base → tip resampled by arc length, "
                     f"triangulated from {V} calibrated views (octojax)"),
        skeleton=skeleton, source_software="octojax", source_software_version=version)

    sizes = [None] * V if cams is None else list(cams["sizes"])
    table = DynamicTable(name="cameras", description="the cameras in calibration order", columns=[
        VectorData(name="camera", description="camera name", data=list(names)),
        VectorData(name="image_width", description="px; -1 unknown",
                   data=[-1 if s is None else int(s[0]) for s in sizes]),
        VectorData(name="image_height", description="px; -1 unknown",
                   data=[-1 if s is None else int(s[1]) for s in sizes])])
    behavior = nwb.create_processing_module(
        name="behavior", description="3D and 2D backbones tracked with octojax")
    behavior.add(ndx_pose.Skeletons(skeletons=[skeleton]))
    behavior.add(multi)
    behavior.add(table)
    behavior.add(pynwb.TimeSeries(
        name="reprojection_error", data=np.asarray(arrays["reprojection_error"], np.float64),
        unit="pixels", timestamps=series3d[0],
        description="per backbone point (T, N): mean distance between its projections and the "
                    "2D backbones"))
    behavior.add(pynwb.TimeSeries(
        name="video_frame", data=np.asarray(arrays["frame"], np.int64), unit="frames",
        timestamps=series3d[0], description="frame index in the video files"))

    def write(file: Path) -> None:
        with pynwb.NWBHDF5IO(str(file), "w") as io:
            io.write(nwb)

    return write_replacing(path, write)


def read_nwb(path: str | Path) -> dict:
    """Read an NWB file written by :func:`write_nwb` into octojax's layout.

    Returns
    -------
    dict
        points3d (T, N, 3) world units (NaN where invalid), valid3d (T, N), time (T,) s,
        points2d (V, T, N, 2) px, valid2d (V, T, N), reprojection_error (T, N) px, frame (T,),
        names (V camera names), image_sizes (V, 2) px (-1 unknown), K (V, 3, 3), R (V, 3, 3),
        t (V, 3), distortion (V, 5) (NaN for cameras stored without calibration), nodes (N,),
        edges (N - 1, 2), unit (of the 3D points).
    """
    pynwb, ndx_pose = require_modules()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: NWB file not found.")
    from hdmf.build.errors import ConstructError

    try:
        io = pynwb.NWBHDF5IO(str(path), "r")
    except OSError as e:  # not HDF5
        raise InputError(f"{path}: not an NWB file ({e}).") from None
    with io:
        try:
            nwb = io.read()
        except (TypeError, ValueError, ConstructError) as e:  # HDF5 but not (readable) NWB
            raise InputError(f"{path}: not an NWB file pynwb can read "
                             f"({type(e).__name__}: {str(e)[:200]}).") from None
        if "behavior" not in nwb.processing:
            raise InputError(f"{path}: no processing module 'behavior'; not an octojax export.")
        behavior = nwb.processing["behavior"]
        multi = [x for x in behavior.data_interfaces.values()
                 if isinstance(x, ndx_pose.MultiCameraPoseEstimation)]
        if len(multi) != 1:
            raise InputError(f"{path}: expected one MultiCameraPoseEstimation in 'behavior', "
                             f"found {len(multi)}.")
        multi = multi[0]
        nodes = [str(n) for n in multi.skeleton.nodes[:]]

        def stack(container):
            s = [container.pose_estimation_series[n] for n in nodes]
            points = np.stack([np.asarray(x.data[:], np.float64) for x in s], axis=1)
            valid = np.stack([np.asarray(x.confidence[:]) > 0.5 for x in s], axis=1)
            return points, valid & np.all(np.isfinite(points), axis=-1), s[0]

        points3d, valid3d, first = stack(multi)
        if "cameras" in behavior.data_interfaces:
            table = behavior["cameras"]
            names = [str(n) for n in table["camera"].data[:]]
            sizes = np.stack([np.asarray(table["image_width"].data[:]),
                              np.asarray(table["image_height"].data[:])], axis=-1)
        else:
            names = list(multi.pose_estimations)
            sizes = np.full((len(names), 2), -1)
        views = [stack(multi.pose_estimations[n]) for n in names]
        out = {"points3d": points3d, "valid3d": valid3d,
               "time": np.asarray(first.timestamps[:], np.float64),
               "points2d": np.stack([p for p, _, _ in views]),
               "valid2d": np.stack([m for _, m, _ in views]),
               "names": names, "image_sizes": sizes.astype(int), "nodes": nodes,
               "edges": np.asarray(multi.skeleton.edges[:], int), "unit": first.unit}
        T, N = points3d.shape[:2]
        out["reprojection_error"] = (np.asarray(behavior["reprojection_error"].data[:])
                                     if "reprojection_error" in behavior.data_interfaces
                                     else np.full((T, N), np.nan))
        out["frame"] = (np.asarray(behavior["video_frame"].data[:])
                        if "video_frame" in behavior.data_interfaces else np.arange(T))
        fields = {"K": ("intrinsic_matrix", (3, 3)), "R": ("rotation_matrix", (3, 3)),
                  "t": ("translation_vector", (3,)), "distortion": ("distortion_coefficients",
                                                                    (5,))}
        for key, (field, shape) in fields.items():
            rows = []
            for n in names:
                value = getattr(nwb.devices[n], field, None)
                rows.append(np.full(shape, np.nan) if value is None
                            else np.asarray(value[:], np.float64).reshape(shape))
            out[key] = np.stack(rows)
    return out
