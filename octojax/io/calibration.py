"""Reading and writing multi-camera calibrations (a :class:`~octojax.geometry.Rig`) as files.

Four formats, chosen by ``format=`` or inferred from the suffix (``.csv`` → ``"dlt"``;
``.yml``/``.yaml``/``.xml`` → ``"opencv"``; ``.toml`` → ``"octojax"`` or ``"anipose"`` by
content when reading, ``"octojax"`` when writing). Every camera model here is the one of
:class:`~octojax.geometry.Camera`: ``x_cam = R x_world + t``, pinhole, OpenCV distortion
``(k1, k2, p1, p2, k3)``, pixels ``(x, y)`` = (column, row) with origin at the top-left.

``"octojax"`` (TOML; lossless)
    Top level ``format = "octojax-calibration"``, ``version = 1``, ``units = "mm"`` (the
    world unit, read into :attr:`Rig.units <octojax.geometry.Rig>` and written from it,
    omitted when the rig's is unknown; values are never rescaled), then one ``[[camera]]``
    table per camera in calibration order with ``name`` (string), ``size = [width, height]``
    (pixels; omitted when unknown), ``matrix`` (3×3 K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]],
    pixels), ``distortion`` ([k1, k2, p1, p2, k3]), ``rotation`` (Rodrigues vector world →
    camera, radians) and ``translation`` (world units). Floats are written with ``repr``
    precision, so a rig round-trips bit for bit.

``"dlt"`` (CSV; DLTdv, easyWand, Argus)
    11 rows, one column per camera, comma separated, no header: the coefficients L1…L11 of
    ``P / P[2, 3]`` read row-major without the final 1
    (:func:`~octojax.geometry.dlt_coefficients`). Names (cam0, cam1, …), image sizes and lens
    distortion are not stored; writing a rig with nonzero distortion raises. With
    ``dlt_origin="bottom-left"`` (DLTdv's convention) the coefficients map to image coordinates
    ``(x, v)`` with ``v = height - y``, i.e. ``P_file = A P`` with
    ``A = [[1, 0, 0], [0, -1, height], [0, 0, 1]]`` (``A`` is its own inverse), which needs
    every camera's image height.

``"anipose"`` (TOML; aniposelib's ``calibration.toml``)
    Tables ``[cam_0]``, ``[cam_1]``, … (read in the numeric order of N) with ``name``,
    ``size = [width, height]``, ``matrix`` (3×3), ``distortions`` (5 values, or a 1×5 nested
    list), ``rotation`` (Rodrigues 3-vector, world → camera) and ``translation`` (3-vector);
    plus ``[metadata]`` with ``adjusted = false`` and ``error = 0.0`` on write. Lossless.
    aniposelib needs ``size``: it is omitted for cameras whose size is unknown.

``"opencv"`` (FileStorage YAML or XML; a stereo pair as ``cv2.stereoCalibrate`` gives it)
    Exactly two cameras: ``K1``, ``D1``, ``K2``, ``D2`` (``M1``/``M2`` accepted for
    ``K1``/``K2`` on read), ``R`` (3×3) and ``T`` (3×1) with ``x_cam2 = R x_cam1 + T``.
    Camera 1 is the world frame (R = I, t = 0): writing a rig whose first camera is elsewhere
    stores the relative pose ``R = R2 R1ᵀ``, ``T = t2 - R t1``, so the rig read back has its
    world frame at camera 1 (same pixels for every point expressed in camera 1's frame).
    ``D`` is written 1×5; on read 4, 5, 8, 12 or 14 coefficients are accepted, keeping
    (k1, k2, p1, p2, k3) and refusing nonzero higher-order terms. Image sizes are written as
    ``image_width``/``image_height`` when both are known and equal, otherwise as
    ``image_size_1``/``image_size_2`` = [width, height] for the known ones; names as
    ``name_1``/``name_2``. The stereo_calib sample's ``R1``/``R2``/``P1``/``P2``/``Q``
    (rectification) are ignored.

Errors in a file raise :class:`~octojax.errors.CalibrationFileError` naming the file, the
camera and the field; bad arguments raise :class:`~octojax.errors.InputError`.
"""

from __future__ import annotations

import logging
import os
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import tomlkit

from octojax.errors import CalibrationFileError, InputError
from octojax.geometry.camera import Camera, rotation_matrix, rotation_vector
from octojax.geometry.dlt import dlt_coefficients
from octojax.geometry.rig import Rig

CALIBRATION_FORMATS: tuple[str, ...] = ("octojax", "dlt", "anipose", "opencv")
"""Names accepted by ``format=`` in :func:`read_calibration` and :func:`write_calibration`."""

DLT_ORIGINS: tuple[str, ...] = ("top-left", "bottom-left")

SUFFIX_FORMATS = {".csv": "dlt", ".yml": "opencv", ".yaml": "opencv", ".xml": "opencv",
                  ".toml": "toml"}  # file suffix → calibration format (.toml: read by content)
_OPENCV_WRITE_SUFFIXES = (".yml", ".yaml", ".xml", ".json")
_OCTOJAX_TAG = "octojax-calibration"
_OCTOJAX_VERSION = 1
_ANIPOSE_KEY = re.compile(r"cam_(\d+)")
_OPENCV_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4",
                      "tau_x", "tau_y")

# Jitted (per camera, so one compilation serves every rig size): eager op-by-op dispatch of
# these costs seconds on first use.
_camera_from_projection = jax.jit(Camera.from_projection)
_projections = jax.jit(lambda cameras: cameras.P)

_K_WHAT = "3×3 intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
_D_WHAT = "5 distortion coefficients [k1, k2, p1, p2, k3]"
_R_WHAT = "Rodrigues rotation vector world → camera, 3 values in radians"
_T_WHAT = "translation world → camera, 3 values in world units"
_MAX_PIXELS = 1_000_000  # image sides beyond this are a typo, not a camera
_SIZE_WHAT = f"[width, height] in pixels, two positive integers up to {_MAX_PIXELS}"

_OCTOJAX_HEADER = """\
octojax camera calibration, one [[camera]] table per camera in calibration order.
  name         camera name
  size         [width, height] of the image in pixels (omitted when unknown)
  matrix       3x3 intrinsic matrix K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels
  distortion   OpenCV lens distortion [k1, k2, p1, p2, k3]
  rotation     Rodrigues rotation vector world -> camera (radians)
  translation  t in world units (see `units`): x_cam = R(rotation) x_world + t
Pixels are (x, y) = (column, row), origin at the top-left corner."""

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------ public API
def read_calibration(
    path: str | os.PathLike,
    format: str | None = None,
    *,
    dlt_origin: str = "top-left",
    image_sizes: Sequence[tuple[int, int] | None] | None = None,
) -> Rig:
    """Read a calibration file into a :class:`~octojax.geometry.Rig`.

    Parameters
    ----------
    path : str or path-like
        The file.
    format : {"octojax", "dlt", "anipose", "opencv"}, optional
        Inferred when None: ``.csv`` → dlt, ``.yml``/``.yaml``/``.xml`` → opencv, ``.toml`` →
        octojax (a top-level ``[[camera]]`` array) or anipose (``[cam_N]`` tables).
    dlt_origin : {"top-left", "bottom-left"}
        Image origin the DLT coefficients refer to (``"dlt"`` only; ignored otherwise).
        ``"bottom-left"`` means ``v = height - y`` and needs ``image_sizes``.
    image_sizes : sequence of V (width, height) pairs or None, optional
        Image sizes in pixels, one per camera in file order (None where unknown). Used where
        the file stores none (always for ``"dlt"``); one that contradicts the file raises.

    Returns
    -------
    Rig
        V cameras in file order, float64 arrays (float32 when JAX runs without x64).

    Raises
    ------
    CalibrationFileError
        Missing or unreadable file, a missing field, a wrong shape or value.
    InputError
        Unknown ``format``/``dlt_origin``, bad ``image_sizes``.
    """
    path = Path(path)
    fmt = _check_format(format)
    origin = _check_origin(dlt_origin)
    if not path.exists():
        raise CalibrationFileError(f"{path}: calibration file not found.")
    if not path.is_file():
        raise CalibrationFileError(f"{path}: is not a file (expected a calibration file).")
    if fmt is None:
        fmt = _infer_format(path)
    if fmt in ("octojax", "anipose", "toml"):
        doc = _load_toml(path)
        if fmt == "toml":
            fmt = _toml_kind(doc, path)
        rig = _read_octojax(path, doc) if fmt == "octojax" else _read_anipose(path, doc)
    elif fmt == "dlt":
        return _read_dlt(path, origin, image_sizes)
    else:
        rig = _read_opencv(path)
    return _merge_image_sizes(rig, image_sizes, path)


def write_calibration(
    rig: Rig,
    path: str | os.PathLike,
    format: str | None = None,
    *,
    dlt_origin: str = "top-left",
) -> Path:
    """Write a :class:`~octojax.geometry.Rig` to a calibration file (overwriting it).

    Parameters
    ----------
    rig : Rig
        The cameras; V = 2 for ``"opencv"``, zero distortion for ``"dlt"``.
    path : str or path-like
        Output file; its folder must exist.
    format : {"octojax", "dlt", "anipose", "opencv"}, optional
        Inferred from the suffix when None (``.toml`` → octojax).
    dlt_origin : {"top-left", "bottom-left"}
        Image origin of the written DLT coefficients (``"dlt"`` only); ``"bottom-left"``
        (``v = height - y``) needs every camera's image size in ``rig.image_sizes``.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    InputError
        Unknown format, a rig the format cannot hold (distortion in ``"dlt"``, V ≠ 2 in
        ``"opencv"``), missing image sizes for ``"bottom-left"``, non-finite values.
    CalibrationFileError
        The file cannot be written.
    """
    if not isinstance(rig, Rig):
        raise InputError(f"`rig` must be an octojax.geometry.Rig; got {type(rig).__name__}.")
    path = Path(path)
    fmt = _check_format(format)
    origin = _check_origin(dlt_origin)
    if fmt is None:
        fmt = _infer_format(path)
        if fmt == "toml":
            fmt = "octojax"
    data = rig_arrays(rig)
    if fmt == "octojax":
        _write_text(path, tomlkit.dumps(_octojax_document(data)))
    elif fmt == "anipose":
        _write_text(path, tomlkit.dumps(_anipose_document(data)))
    elif fmt == "dlt":
        _write_text(path, _dlt_text(rig, data, origin, path))
    else:
        _write_opencv(data, path)
    return path


# ------------------------------------------------------------------------- shared helpers
def _check_format(format):
    if format is None:
        return None
    if not isinstance(format, str) or format.lower() not in CALIBRATION_FORMATS:
        raise InputError(
            f"unknown calibration format {format!r}; supported formats: "
            + ", ".join(repr(f) for f in CALIBRATION_FORMATS) + "."
        )
    return format.lower()


def _check_origin(origin):
    if origin not in DLT_ORIGINS:
        raise InputError(
            f"`dlt_origin` must be 'top-left' or 'bottom-left'; got {origin!r}."
        )
    return origin


def _infer_format(path: Path) -> str:
    fmt = SUFFIX_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise InputError(
            f"{path}: cannot infer the calibration format from the suffix {path.suffix!r};"
            " pass format= one of " + ", ".join(repr(f) for f in CALIBRATION_FORMATS)
            + " (suffixes: .toml → octojax or anipose, .csv → dlt, .yml/.yaml/.xml → opencv)."
        )
    return fmt


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as e:
        raise CalibrationFileError(f"{path}: cannot write the calibration file ({e}).") from None


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationFileError(f"{path}: cannot read the file as UTF-8 text ({e}).") from None


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _is_pixels(x) -> bool:
    """A whole number of pixels in 1.._MAX_PIXELS (range first: int(inf), int(nan) raise)."""
    return _is_number(x) and 0 < x <= _MAX_PIXELS and x == int(x)


def _all_numbers(value) -> bool:
    if isinstance(value, (list, tuple)):
        return all(_all_numbers(v) for v in value)
    return _is_number(value)


def _float_array(value, ctx: str, key: str, what: str, shapes: tuple[tuple[int, ...], ...]):
    """Parse `value` as finite float64 numbers of one of `shapes`, reshaped to `shapes[0]`."""
    if not _all_numbers(value):
        raise CalibrationFileError(f"{ctx}: field `{key}` must hold numbers ({what}); got "
                                   f"{_short(value)}.")
    try:
        a = np.asarray(value, dtype=np.float64)
    except ValueError:  # ragged nesting
        raise CalibrationFileError(
            f"{ctx}: field `{key}` is a ragged list; expected {what}."
        ) from None
    if a.shape not in shapes:
        raise CalibrationFileError(
            f"{ctx}: field `{key}` has shape {a.shape}; expected {what}, shape "
            + " or ".join(str(s) for s in shapes) + "."
        )
    if not np.all(np.isfinite(a)):
        raise CalibrationFileError(f"{ctx}: field `{key}` contains NaN or inf; expected {what}.")
    return a.reshape(shapes[0])


def _short(value, n: int = 60) -> str:
    s = repr(value)
    return s if len(s) <= n else s[: n - 3] + "..."


def _size(value, ctx: str, key: str):
    ok = isinstance(value, (list, tuple)) and len(value) == 2 and all(map(_is_pixels, value))
    if not ok:
        raise CalibrationFileError(
            f"{ctx}: field `{key}` must be {_SIZE_WHAT}; got {_short(value)}.")
    return int(value[0]), int(value[1])


def _intrinsics(K: np.ndarray, ctx: str, key: str) -> np.ndarray:
    """Check an upper-triangular K with positive focal lengths; scale it to K[2, 2] = 1."""
    tol = 1e-12 * np.abs(K).max()
    if max(abs(K[1, 0]), abs(K[2, 0]), abs(K[2, 1])) > tol or not K[2, 2] > 0:
        raise CalibrationFileError(
            f"{ctx}: field `{key}` is not an upper-triangular {_K_WHAT}; got {K.tolist()}.")
    if K[2, 2] != 1.0:
        K = K / K[2, 2]
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationFileError(
            f"{ctx}: field `{key}` has focal lengths fx = {K[0, 0]}, fy = {K[1, 1]}; both must"
            " be > 0.")
    return K


def _field(table: dict, key: str, ctx: str, what: str):
    if key not in table:
        raise CalibrationFileError(f"{ctx} lacks field `{key}` ({what}).")
    return table[key]


def _build_rig(records: list[dict], path: Path, units: str | None = None) -> Rig:
    """Rig from per-camera dicts with K (3, 3), dist (5,), rvec (3,), tvec (3,), name, size."""
    K = np.stack([r["K"] for r in records])
    cameras = Camera(
        focal=jnp.asarray(np.stack([K[:, 0, 0], K[:, 1, 1]], axis=-1)),
        principal=jnp.asarray(np.stack([K[:, 0, 2], K[:, 1, 2]], axis=-1)),
        skew=jnp.asarray(K[:, 0, 1]),
        rotation=jnp.asarray(np.stack([r["rvec"] for r in records])),
        translation=jnp.asarray(np.stack([r["tvec"] for r in records])),
        distortion=jnp.asarray(np.stack([r["dist"] for r in records])),
    )
    try:
        return Rig(cameras, [r["name"] for r in records], [r["size"] for r in records], units)
    except InputError as e:
        raise CalibrationFileError(f"{path}: {e}") from None


def rig_arrays(rig: Rig) -> dict:
    """float64 numpy copies of a rig's parameters: K (V,3,3), dist, rvec, tvec; and its names,
    sizes and units."""
    c = rig.cameras
    f, p, s = (np.asarray(x, np.float64) for x in (c.focal, c.principal, c.skew))
    V = len(rig)
    K = np.zeros((V, 3, 3))
    K[:, 0, 0], K[:, 0, 1], K[:, 0, 2] = f[:, 0], s, p[:, 0]
    K[:, 1, 1], K[:, 1, 2], K[:, 2, 2] = f[:, 1], p[:, 1], 1.0
    data = dict(K=K, dist=np.asarray(c.distortion, np.float64),
                rvec=np.asarray(c.rotation, np.float64),
                tvec=np.asarray(c.translation, np.float64),
                names=rig.names, sizes=rig.image_sizes, units=rig.units)
    for key, label in (("K", "intrinsics"), ("dist", "distortion"), ("rvec", "rotation"),
                       ("tvec", "translation")):
        bad = ~np.all(np.isfinite(data[key].reshape(V, -1)), axis=-1)
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(
                f"`rig`: camera {i} ({rig.names[i]!r}) has NaN/inf {label}; cannot write it.")
    return data


def _check_image_sizes(image_sizes, V: int, path: Path):
    if image_sizes is None:
        return (None,) * V
    try:
        sizes = list(image_sizes)
    except TypeError:
        sizes = None
    if sizes is None or len(sizes) != V:
        raise InputError(
            f"`image_sizes` must hold one (width, height) pair or None per camera; {path} has"
            f" {V} camera(s), got {_short(image_sizes)}."
        )
    out = []
    for i, s in enumerate(sizes):
        if s is None:
            out.append(None)
            continue
        s = tuple(s) if isinstance(s, (list, tuple, np.ndarray)) else s
        if not (isinstance(s, tuple) and len(s) == 2 and all(map(_is_pixels, s))):
            raise InputError(
                f"`image_sizes[{i}]` must be (width, height) in pixels, two positive integers"
                f" up to {_MAX_PIXELS}, or None; got {_short(s)}."
            )
        out.append((int(s[0]), int(s[1])))
    return tuple(out)


def _merge_image_sizes(rig: Rig, image_sizes, path: Path) -> Rig:
    if image_sizes is None:
        return rig
    given = _check_image_sizes(image_sizes, len(rig), path)
    merged = []
    for i, (stored, new) in enumerate(zip(rig.image_sizes, given, strict=True)):
        if stored is not None and new is not None and stored != new:
            raise InputError(
                f"`image_sizes[{i}]` = {new} contradicts the size {stored} that {path} stores"
                f" for camera {i} ({rig.names[i]!r})."
            )
        merged.append(stored if stored is not None else new)
    return rig.replace(image_sizes=merged)


def _floats(a) -> list:
    """Nested Python floats (exact repr in TOML)."""
    return np.asarray(a, np.float64).tolist()


# ---------------------------------------------------------------------------------- TOML
def _load_toml(path: Path) -> dict:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise CalibrationFileError(f"{path}: not valid TOML ({e}).") from None
    except OSError as e:
        raise CalibrationFileError(f"{path}: cannot read the file ({e}).") from None


def _anipose_keys(doc: dict) -> list[str]:
    return [k for k, v in doc.items() if _ANIPOSE_KEY.fullmatch(k) and isinstance(v, dict)]


def _toml_kind(doc: dict, path: Path) -> str:
    if isinstance(doc.get("camera"), list):
        return "octojax"
    if _anipose_keys(doc):
        return "anipose"
    raise CalibrationFileError(
        f"{path}: cannot tell the TOML calibration format; expected a top-level `[[camera]]`"
        " array of tables (octojax) or tables `[cam_0]`, `[cam_1]`, ... (anipose)."
    )


def _read_camera_table(t: dict, ctx: str, dist_key: str, dist_shapes,
                       known: frozenset = frozenset()) -> dict:
    unknown = sorted(set(t) - {"name", "size", "matrix", dist_key, "rotation", "translation"}
                     - known)
    if unknown:  # a misspelt optional key (`sise`) would otherwise drop what it holds
        log.warning("%s: ignoring unknown field(s) %s", ctx, ", ".join(map(repr, unknown)))
    K = _float_array(_field(t, "matrix", ctx, _K_WHAT), ctx, "matrix", _K_WHAT, ((3, 3),))
    return dict(
        K=_intrinsics(K, ctx, "matrix"),
        dist=_float_array(_field(t, dist_key, ctx, _D_WHAT), ctx, dist_key, _D_WHAT,
                          dist_shapes),
        rvec=_float_array(_field(t, "rotation", ctx, _R_WHAT), ctx, "rotation", _R_WHAT,
                          ((3,),)),
        tvec=_float_array(_field(t, "translation", ctx, _T_WHAT), ctx, "translation", _T_WHAT,
                          ((3,),)),
        size=_size(t["size"], ctx, "size") if "size" in t else None,
    )


def _table_name(t: dict, default: str, ctx: str) -> str:
    name = t.get("name", default)
    if isinstance(name, bool) or not isinstance(name, (str, int)):
        raise CalibrationFileError(f"{ctx}: field `name` must be a string; got {_short(name)}.")
    return str(name)


def _read_octojax(path: Path, doc: dict) -> Rig:
    tag = doc.get("format", _OCTOJAX_TAG)
    if tag != _OCTOJAX_TAG:
        raise CalibrationFileError(
            f"{path}: field `format` is {_short(tag)}; expected {_OCTOJAX_TAG!r}.")
    version = doc.get("version", _OCTOJAX_VERSION)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise CalibrationFileError(
            f"{path}: field `version` must be a positive integer; got {_short(version)}.")
    if version > _OCTOJAX_VERSION:
        raise CalibrationFileError(
            f"{path}: field `version` is {version}, newer than this octojax reads"
            f" ({_OCTOJAX_VERSION}); update octojax.")
    if "units" in doc and (not isinstance(doc["units"], str) or not doc["units"].strip()):
        raise CalibrationFileError(
            f"{path}: field `units` must be a string such as \"mm\"; got {_short(doc['units'])}.")
    cams = doc.get("camera")
    if cams is None:
        hint = " (it has [cam_N] tables: pass format='anipose')" if _anipose_keys(doc) else ""
        raise CalibrationFileError(
            f"{path}: lacks the `[[camera]]` array of tables (one per camera){hint}.")
    if not isinstance(cams, list) or not cams or not all(isinstance(t, dict) for t in cams):
        raise CalibrationFileError(
            f"{path}: field `camera` must be a non-empty array of tables `[[camera]]`.")
    records = []
    for i, t in enumerate(cams):
        name = _table_name(t, f"cam{i}", f"{path}: camera {i}")
        ctx = f"{path}: camera {i} ({name!r})"
        records.append(dict(name=name, **_read_camera_table(t, ctx, "distortion", ((5,),))))
    return _build_rig(records, path, doc.get("units"))


def _read_anipose(path: Path, doc: dict) -> Rig:
    keys = _anipose_keys(doc)
    if not keys:
        hint = " (it has a [[camera]] array: pass format='octojax')" if "camera" in doc else ""
        raise CalibrationFileError(
            f"{path}: lacks anipose camera tables `[cam_0]`, `[cam_1]`, ...{hint}.")
    numbered = sorted((int(_ANIPOSE_KEY.fullmatch(k).group(1)), k) for k in keys)
    for (n0, k0), (n1, k1) in zip(numbered, numbered[1:], strict=False):
        if n0 == n1:
            raise CalibrationFileError(f"{path}: tables [{k0}] and [{k1}] both number camera {n0}.")
    records = []
    for _, key in numbered:
        t = doc[key]
        name = _table_name(t, key, f"{path}: [{key}]")
        ctx = f"{path}: [{key}] ({name!r})"
        fisheye = t.get("fisheye", False)
        if not isinstance(fisheye, bool):
            raise CalibrationFileError(f"{ctx}: field `fisheye` must be true or false; got "
                                       f"{_short(fisheye)}.")
        if fisheye:
            raise CalibrationFileError(
                f"{ctx} is a fisheye camera; octojax supports only the pinhole model with"
                " (k1, k2, p1, p2, k3) distortion.")
        records.append(dict(name=name, **_read_camera_table(t, ctx, "distortions",
                                                            ((5,), (1, 5)),
                                                            frozenset({"fisheye"}))))
    return _build_rig(records, path)


def _camera_table(data: dict, i: int, dist_key: str):
    t = tomlkit.table()
    t["name"] = data["names"][i]
    if data["sizes"][i] is not None:
        t["size"] = list(data["sizes"][i])
    t["matrix"] = _floats(data["K"][i])
    t[dist_key] = _floats(data["dist"][i])
    t["rotation"] = _floats(data["rvec"][i])
    t["translation"] = _floats(data["tvec"][i])
    return t


def _octojax_document(data: dict):
    doc = tomlkit.document()
    for line in _OCTOJAX_HEADER.splitlines():
        doc.add(tomlkit.comment(line))
    doc.add(tomlkit.nl())
    doc["format"] = _OCTOJAX_TAG
    doc["version"] = _OCTOJAX_VERSION
    if data["units"] is not None:
        doc["units"] = data["units"]
    cams = tomlkit.aot()
    for i in range(len(data["names"])):
        cams.append(_camera_table(data, i, "distortion"))
    doc["camera"] = cams
    return doc


def _anipose_document(data: dict):
    doc = tomlkit.document()
    for i in range(len(data["names"])):
        doc[f"cam_{i}"] = _camera_table(data, i, "distortions")
    meta = tomlkit.table()
    meta["adjusted"] = False
    meta["error"] = 0.0
    doc["metadata"] = meta
    return doc


# ----------------------------------------------------------------------------------- DLT
def _origin_flip(height: float) -> np.ndarray:
    """A = [[1, 0, 0], [0, -1, H], [0, 0, 1]]: top-left (x, y) ↔ bottom-left (x, H - y)."""
    return np.array([[1.0, 0.0, 0.0], [0.0, -1.0, float(height)], [0.0, 0.0, 1.0]])


def _dlt_text(rig: Rig, data: dict, origin: str, path: Path) -> str:
    names = data["names"]
    for i, d in enumerate(data["dist"]):
        if np.any(d != 0):
            raise InputError(
                f"{path}: camera {i} ({names[i]!r}) has nonzero lens distortion {d.tolist()},"
                " which the 11-coefficient DLT format cannot store; use the 'octojax' or"
                " 'anipose' format, or a rig with zero distortion."
            )
    P = np.asarray(_projections(rig.cameras), np.float64)
    if origin == "bottom-left":
        for i, s in enumerate(data["sizes"]):
            if s is None:
                raise InputError(
                    f"{path}: dlt_origin='bottom-left' needs every camera's image height"
                    f" (v = height - y), but camera {i} ({names[i]!r}) has no image size;"
                    " build the Rig with image_sizes=[(width, height), ...]."
                )
        P = np.stack([_origin_flip(s[1]) @ p for s, p in zip(data["sizes"], P, strict=True)])
    try:
        L = np.asarray(dlt_coefficients(jnp.asarray(P)), np.float64)  # (V, 11)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    rows = (",".join(repr(float(x)) for x in L[:, k]) for k in range(11))
    return "\n".join(rows) + "\n"


def _read_dlt(path: Path, origin: str, image_sizes) -> Rig:
    layout = ("a DLT file holds 11 rows (coefficients L1..L11), one comma-separated column per"
              " camera, no header")
    rows = []
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        if len(cells) > 1 and cells[-1] == "":
            cells = cells[:-1]  # trailing comma
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            raise CalibrationFileError(
                f"{path}: line {lineno} is not comma-separated numbers ({_short(line)}); "
                + layout + ".") from None
    if len(rows) != 11:
        hint = ""
        if rows and all(len(r) == 11 for r in rows):
            hint = " (it has 11 columns: one row per camera? transpose it)"
        raise CalibrationFileError(
            f"{path}: has {len(rows)} non-empty rows; {layout}{hint}.")
    widths = sorted({len(r) for r in rows})
    if len(widths) != 1:
        raise CalibrationFileError(
            f"{path}: rows have different numbers of columns {widths}; {layout}.")
    L = np.asarray(rows, np.float64).T  # (V, 11)
    V = L.shape[0]
    for v in range(V):
        bad = np.flatnonzero(~np.isfinite(L[v]))
        if bad.size:
            raise CalibrationFileError(
                f"{path}: camera {v} (column {v + 1}) coefficient L{bad[0] + 1} is not finite.")
    sizes = _check_image_sizes(image_sizes, V, path)
    P = np.concatenate([L, np.ones((V, 1))], axis=1).reshape(V, 3, 4)
    if origin == "bottom-left":
        missing = [v for v in range(V) if sizes[v] is None]
        if missing:
            raise InputError(
                f"{path}: dlt_origin='bottom-left' needs each camera's image height"
                f" (v = height - y) to convert the coefficients, but no image size is given"
                f" for camera(s) {missing}; pass image_sizes=[(width, height), ...]."
            )
        P = np.stack([_origin_flip(s[1]) @ p for s, p in zip(sizes, P, strict=True)])
    for v in range(V):
        if np.linalg.matrix_rank(P[v, :, :3]) < 3:
            raise CalibrationFileError(
                f"{path}: camera {v} (column {v + 1}): the coefficients give a degenerate"
                " projection (L1..L3, L5..L7, L9..L11 form a singular 3×3 matrix).")
    cameras = [_camera_from_projection(jnp.asarray(p)) for p in P]
    stacked = jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])),
                           *cameras)
    return Rig(stacked, None, sizes)


# -------------------------------------------------------------------------------- OpenCV
def _cv_seq(node):
    if node.isSeq():
        return [_cv_seq(node.at(i)) for i in range(node.size())]
    if node.isInt() or node.isReal():
        return node.real()
    raise ValueError("not a number")


def _cv_array(fs, key: str, path: Path, what: str):
    """The numbers stored under `key` (an opencv-matrix or a sequence), or None if absent."""
    node = fs.getNode(key)
    if node.isNone():
        return None
    m = None
    if node.isMap():
        try:
            m = node.mat()
        except cv2.error:
            m = None
    elif node.isSeq():
        try:
            m = _cv_seq(node)
        except ValueError:
            m = None
    elif node.isInt() or node.isReal():
        m = [node.real()]
    if m is None:
        raise CalibrationFileError(f"{path}: field `{key}` is not a matrix; expected {what}.")
    try:
        return np.asarray(m, np.float64)
    except ValueError:
        raise CalibrationFileError(f"{path}: field `{key}` is ragged; expected {what}.") from None


def _cv_require(fs, keys: tuple[str, ...], path: Path, what: str, hint: str = ""):
    for key in keys:
        a = _cv_array(fs, key, path, what)
        if a is not None:
            return key, a
    alt = "".join(f" or `{k}`" for k in keys[1:])
    raise CalibrationFileError(f"{path}: lacks field `{keys[0]}`{alt} ({what}){hint}.")


def _cv_shaped(a, key, path, what, shapes):
    if a.shape not in shapes:
        raise CalibrationFileError(
            f"{path}: field `{key}` has shape {a.shape}; expected {what}.")
    if not np.all(np.isfinite(a)):
        raise CalibrationFileError(f"{path}: field `{key}` contains NaN or inf; expected {what}.")
    return a


def _cv_distortion(a, key, path):
    what = "OpenCV distortion coefficients, 1×4, 1×5, 1×8, 1×12 or 1×14 (k1, k2, p1, p2, k3, ...)"
    if a.ndim == 2 and 1 in a.shape:
        a = a.reshape(-1)
    _cv_shaped(a, key, path, what, ((4,), (5,), (8,), (12,), (14,)))
    extra = np.flatnonzero(a[5:] != 0) + 5
    if extra.size:
        names = ", ".join(_OPENCV_DIST_NAMES[i] for i in extra)
        raise CalibrationFileError(
            f"{path}: field `{key}` has nonzero higher-order coefficients ({names}); octojax's"
            " lens model keeps only (k1, k2, p1, p2, k3). Recalibrate without the rational,"
            " thin-prism and tilt models.")
    return np.concatenate([a[:5], np.zeros(5 - min(a.size, 5))])


def _cv_int(fs, key, path):
    node = fs.getNode(key)
    if node.isNone():
        return None
    if (node.isInt() or node.isReal()) and _is_pixels(node.real()):
        return int(node.real())
    raise CalibrationFileError(
        f"{path}: field `{key}` must be a positive integer up to {_MAX_PIXELS} (pixels).")


def _cv_size(fs, i: int, width, height, path):
    a = _cv_array(fs, f"image_size_{i}", path, _SIZE_WHAT)
    if a is not None:
        a = a.reshape(-1)
        if a.shape != (2,) or not all(map(_is_pixels, a.tolist())):
            raise CalibrationFileError(
                f"{path}: field `image_size_{i}` must be {_SIZE_WHAT}; got {a.tolist()}.")
        return int(a[0]), int(a[1])
    if width is not None and height is not None:
        return width, height
    return None


def _cv_name(fs, key, default, path):
    node = fs.getNode(key)
    if node.isNone():
        return default
    if node.isString():
        return node.string()
    if node.isInt():
        return str(int(node.real()))
    raise CalibrationFileError(f"{path}: field `{key}` must be a string (the camera name).")


def _read_opencv(path: Path) -> Rig:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = fs.isOpened()
    except (cv2.error, SystemError) as e:
        raise CalibrationFileError(
            f"{path}: not a readable OpenCV FileStorage file (YAML or XML): {e}") from None
    if not opened:
        raise CalibrationFileError(f"{path}: OpenCV FileStorage cannot open it (YAML or XML).")
    try:
        width = _cv_int(fs, "image_width", path)
        height = _cv_int(fs, "image_height", path)
        records = []
        for i in (1, 2):
            kkey, K = _cv_require(fs, (f"K{i}", f"M{i}"), path, f"camera {i}'s {_K_WHAT}")
            K = _intrinsics(_cv_shaped(K, kkey, path, _K_WHAT, ((3, 3),)), path, kkey)
            dkey, D = _cv_require(fs, (f"D{i}",), path, f"camera {i}'s distortion coefficients,"
                                  " 1×5 (k1, k2, p1, p2, k3)")
            records.append(dict(K=K, dist=_cv_distortion(D, dkey, path),
                                name=_cv_name(fs, f"name_{i}", f"cam{i - 1}", path),
                                size=_cv_size(fs, i, width, height, path)))
        hint = ("; OpenCV's stereo_calib sample writes R and T to extrinsics.yml and K/D to"
                " intrinsics.yml: merge them into one file")
        _, R = _cv_require(fs, ("R",), path, "3×3 rotation camera 1 → camera 2", hint)
        _, T = _cv_require(fs, ("T",), path, "3×1 translation camera 1 → camera 2 (world units)",
                           hint)
    finally:
        fs.release()
    if R.shape in ((3, 1), (1, 3), (3,)):
        rvec = _cv_shaped(R.reshape(3), "R", path, "a rotation", ((3,),))
    else:
        R = _cv_shaped(R, "R", path, "a 3×3 rotation matrix (or a 3×1 Rodrigues vector)",
                       ((3, 3),))
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise CalibrationFileError(
                f"{path}: field `R` is not a rotation matrix (RᵀR = I, det R = +1); got"
                f" {R.tolist()}.")
        rvec = np.asarray(rotation_vector(jnp.asarray(R)), np.float64)
    T = _cv_shaped(T.reshape(-1) if T.ndim == 2 and 1 in T.shape else T, "T", path,
                   "3×1 translation", ((3,),))
    records[0].update(rvec=np.zeros(3), tvec=np.zeros(3))
    records[1].update(rvec=rvec, tvec=T)
    return _build_rig(records, path)


def _cv_name_text(name: str, i: int, path: Path) -> str:
    """`name` as ``fs.write`` must get it to read back unchanged: OpenCV's YAML reads an
    unquoted true/false/null as a number or nothing, and drops trailing spaces."""
    for text in (name, f'"{name}"'):
        fs = cv2.FileStorage(path.suffix, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
        fs.write("name", text)
        try:
            back = cv2.FileStorage(fs.releaseAndGetString(),
                                   cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        except (cv2.error, SystemError):
            continue
        node = back.getNode("name")
        if node.isString() and node.string() == name:
            return text
    raise InputError(
        f"{path}: OpenCV FileStorage cannot store camera {i}'s name {name!r} unchanged; rename"
        " the camera or use the 'octojax' format.")


def _write_opencv(data: dict, path: Path) -> None:
    V = len(data["names"])
    if V != 2:
        raise InputError(
            f"{path}: the 'opencv' format holds exactly 2 cameras (a stereo pair); the rig has"
            f" {V}. Use the 'octojax' or 'anipose' format."
        )
    if path.suffix.lower() not in _OPENCV_WRITE_SUFFIXES:
        raise InputError(
            f"{path}: OpenCV FileStorage picks YAML/XML from the suffix; use one of"
            f" {', '.join(_OPENCV_WRITE_SUFFIXES)}."
        )
    names = [_cv_name_text(n, i, path) for i, n in enumerate(data["names"])]
    Rs = np.asarray(rotation_matrix(jnp.asarray(data["rvec"])), np.float64)
    t = data["tvec"]
    R = Rs[1] @ Rs[0].T
    T = t[1] - R @ t[0]
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        opened = fs.isOpened()
    except (cv2.error, SystemError) as e:
        raise CalibrationFileError(f"{path}: cannot write the calibration file ({e}).") from None
    if not opened:
        raise CalibrationFileError(f"{path}: cannot open the file for writing.")
    try:
        fs.writeComment("octojax stereo calibration. Camera 1 is the world frame (R = I, t = 0);")
        fs.writeComment("camera 2: x2 = R x1 + T. K: 3x3 intrinsics (pixels, origin top-left);")
        fs.writeComment("D: distortion (k1, k2, p1, p2, k3).")
        sizes = data["sizes"]
        if sizes[0] is not None and sizes[0] == sizes[1]:
            fs.write("image_width", int(sizes[0][0]))
            fs.write("image_height", int(sizes[0][1]))
        else:
            for i, s in enumerate(sizes, 1):
                if s is not None:
                    fs.startWriteStruct(f"image_size_{i}", cv2.FileNode_SEQ | cv2.FileNode_FLOW)
                    fs.write("", int(s[0]))
                    fs.write("", int(s[1]))
                    fs.endWriteStruct()
        for i in (0, 1):
            fs.write(f"name_{i + 1}", names[i])
            fs.write(f"K{i + 1}", data["K"][i])
            fs.write(f"D{i + 1}", data["dist"][i].reshape(1, 5))
        fs.write("R", R)
        fs.write("T", T.reshape(3, 1))
    finally:
        fs.release()
