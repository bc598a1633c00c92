"""The ``octojax track`` config (TOML): one file describes a whole run, validated on load.

A config holds the recording, the user's two actions per view, and the parameters of every
stage (defaults: the method's documented values). Paths are relative to the config file::

    [recording]
    videos = ["cam0.avi", "cam1.avi"]   # one per camera, in calibration order; or image folders
    calibration = "calibration.toml"    # any format `read_calibration` reads
    fps = 30.0                          # optional when the videos carry it
    frames = [0, 20]                    # optional [start, stop)

    [[annotation]]                      # one table per view, same order
    level = "auto"                      # or an integer pyramid level (SWA segmentation)
    clicks = [[412.0, 233.5, 10]]       # (x, y, frame) points inside the arm
    proximal_polygon = [[x, y], ...]    # where the base moves
    distal_polygon = [[x, y], ...]      # where the tip moves

    [segmentation]   # SWA on the videos (§3.1), from each view's level and clicks:
    scale = 0.5      # frames resized by this for the pyramid; window, overlap (frames);
                     # alpha, beta, alpha_intensity, drop, … (any SWAParams field)
    # or silhouettes from another tool, one per view (then no SWA):
    # masks = ["masks_cam0/", "masks_cam1.npz"]

    [skeleton]       threshold, rtol, levels        (Poisson measure, §3.2.1)
    [backbone]       BackboneParams fields, temporal (ordered curves, §3.2.2)
    [reconstruction] ReconstructionParams fields     (3D curves, §3.3)

Unknown keys are errors (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from octojax.errors import InputError


@dataclass(frozen=True)
class ViewAnnotation:
    """The user's actions for one view: segment choice (level, clicks) and the polygons.

    clicks : (K, 3) (x, y, frame) with frame counted in the whole video; proximal, distal :
    (P, 2) pixel polygons.
    """

    level: int | str
    clicks: np.ndarray
    proximal_polygon: np.ndarray
    distal_polygon: np.ndarray


@dataclass(frozen=True)
class Config:
    """A validated run description (see the module docstring for the file format)."""

    videos: tuple[Path, ...]
    calibration: Path
    fps: float | None
    frames: tuple[int, int] | None
    annotations: tuple[ViewAnnotation, ...]
    masks: tuple[Path, ...] | None = None
    segmentation: dict[str, Any] = field(default_factory=dict)
    skeleton: dict[str, Any] = field(default_factory=dict)
    backbone: dict[str, Any] = field(default_factory=dict)
    temporal: bool = False
    reconstruction: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    def to_dict(self) -> dict:
        """A JSON-friendly copy (paths as absolute strings, so the commands reading run.json
        find the files from any folder), as stored in run.json."""

        def plain(v):
            if isinstance(v, Path):
                return str(v.absolute())
            if isinstance(v, np.ndarray):
                return v.tolist()
            if isinstance(v, tuple | list):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            if dataclasses.is_dataclass(v):
                return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
            return v

        return plain(self)


SEGMENTATION_KEYS = {"scale": float, "window": int, "overlap": int}
SKELETON_KEYS = {"threshold": float, "rtol": float, "levels": int, "max_steps": int}
TOP_KEYS = {"recording", "annotation", "segmentation", "skeleton", "backbone", "reconstruction"}


def point_rows(a, nd: int = 2) -> list[list[float]]:
    """Points (n, k) as TOML-ready rows of floats rounded to ``nd`` decimals (clicks,
    polygons: a hundredth of a pixel is below any annotation's precision)."""
    return [[round(float(v), nd) for v in row] for row in np.asarray(a, float)]


def check_clicks(who: str, clicks, size: tuple[int, int], start: int, T: int) -> None:
    """One view's clicks (K, 3) = (x, y, frame) → an InputError naming ``who`` unless each
    lies on the W×H image's pixel centres' span, 0 ≤ x ≤ W − 1 and 0 ≤ y ≤ H − 1 (as the
    segmentation takes them), in a frame of [start, start + T) once rounded."""
    W, H = size
    for x, y, f in np.asarray(clicks, float).reshape(-1, 3):
        if not (0 <= x <= W - 1 and 0 <= y <= H - 1):  # NaN fails too
            raise InputError(f"{who}: click ({x:g}, {y:g}) lies outside the {W}×{H} image "
                             f"(x in 0–{W - 1}, y in 0–{H - 1}).")
        if not start <= np.round(f) <= start + T - 1:  # a click is in one frame
            raise InputError(f"{who}: click frame {f:g} lies outside the frames "
                             f"[{start}, {start + T}).")


def _stage_keys(cls) -> dict[str, type]:
    """Field name → Python type of a stage's parameter class (equinox module)."""
    out = {}
    for f in dataclasses.fields(cls):
        default = f.default
        out[f.name] = bool if isinstance(default, bool) else type(default)
    return out


def _check_keys(table: dict, allowed, where: str, path: Path) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise InputError(f"{path}: unknown key(s) {unknown} in {where}; allowed: "
                         f"{sorted(allowed)}.")


def _typed(table: dict, types: dict[str, type], where: str, path: Path) -> dict:
    out = {}
    for k, v in table.items():
        want = types[k]
        if want is bool:
            ok = isinstance(v, bool)
        elif want is float:
            ok = isinstance(v, int | float) and not isinstance(v, bool)
            v = float(v)
        elif want is int:
            ok = isinstance(v, int) and not isinstance(v, bool)
        else:
            ok = isinstance(v, want)
        if not ok:
            raise InputError(f"{path}: {where}.{k} must be a {want.__name__}; got {v!r}.")
        out[k] = v
    return out


def _points(value, where: str, path: Path, ncols: int, min_rows: int) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an int beyond float
        a = None
    if a is None or a.ndim != 2 or a.shape[1] != ncols or len(a) < min_rows:
        form = "[x, y]" if ncols == 2 else "[x, y, frame]"
        raise InputError(f"{path}: {where} must be a list of at least {min_rows} {form} "
                         f"points; got {str(value)[:80]}.")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: {where} holds a non-finite number.")
    return a


def _path_list(value, where: str, path: Path, base: Path) -> tuple[Path, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise InputError(f"{path}: {where} must be a list of paths (strings); got {value!r}.")
    return tuple((base / v) for v in value)


def load_config(path: str | Path, annotations: bool = True) -> Config:
    """Read and validate a run config (TOML). Raises :class:`InputError` naming the key.

    ``annotations=False`` skips the [[annotation]] tables (``Config.annotations`` is empty):
    for ``octojax annotate``, which writes them."""
    from octojax.pipeline import PipelineParams
    from octojax.reconstruct import ReconstructionParams
    from octojax.segment import SWAParams, segmentation_params
    from octojax.skeleton import BackboneParams

    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give the run's config file (e.g. "
                         f"{path / 'config.toml'}).")
    if not path.is_file():
        raise InputError(f"{path}: config file not found.")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file; give the run's TOML config.") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML ({e}).") from None
    base = path.parent
    _check_keys(doc, TOP_KEYS, "the top level", path)
    rec = doc.get("recording")
    if not isinstance(rec, dict):
        raise InputError(f"{path}: a [recording] table with `videos` and `calibration` is "
                         "required.")
    _check_keys(rec, {"videos", "calibration", "fps", "frames"}, "[recording]", path)
    for key in ("videos", "calibration"):
        if key not in rec:
            raise InputError(f"{path}: [recording] needs `{key}`.")
    videos = _path_list(rec["videos"], "recording.videos", path, base)
    if not isinstance(rec["calibration"], str):
        raise InputError(f"{path}: recording.calibration must be a path; got "
                         f"{rec['calibration']!r}.")
    fps = rec.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, int | float)
                            or fps <= 0):
        raise InputError(f"{path}: recording.fps must be a positive number; got {fps!r}.")
    frames = rec.get("frames")
    if frames is not None:
        if (not isinstance(frames, list) or len(frames) != 2
                or not all(isinstance(f, int) and not isinstance(f, bool) for f in frames)
                or frames[0] < 0 or frames[1] <= frames[0]):
            raise InputError(f"{path}: recording.frames must be [start, stop) with 0 ≤ start"
                             f" < stop; got {frames!r}.")
        frames = (frames[0], frames[1])

    annotations = (read_annotations(doc, len(videos), path) if annotations
                   else ())

    seg = dict(doc.get("segmentation", {}))
    seg_types = SEGMENTATION_KEYS | _stage_keys(SWAParams)
    _check_keys(seg, seg_types | {"masks": list}, "[segmentation]", path)
    masks = None
    if "masks" in seg:
        masks = _path_list(seg.pop("masks"), "segmentation.masks", path, base)
        if len(masks) != len(videos):
            raise InputError(f"{path}: segmentation.masks has {len(masks)} entries for "
                             f"{len(videos)} videos; give one mask folder or npz per view.")

    skel = doc.get("skeleton", {})
    _check_keys(skel, SKELETON_KEYS, "[skeleton]", path)
    skeleton = _typed(skel, SKELETON_KEYS, "skeleton", path)
    bb_types = _stage_keys(BackboneParams) | {"temporal": bool}
    bb = doc.get("backbone", {})
    _check_keys(bb, bb_types, "[backbone]", path)
    backbone = _typed(bb, bb_types, "backbone", path)
    temporal = backbone.pop("temporal", False)
    rc_types = _stage_keys(ReconstructionParams)
    rc = doc.get("reconstruction", {})
    _check_keys(rc, rc_types, "[reconstruction]", path)
    reconstruction = _typed(rc, rc_types, "reconstruction", path)
    segmentation = _typed(seg, seg_types, "segmentation", path)
    config = Config(videos, base / rec["calibration"], None if fps is None else float(fps),
                    frames, annotations, masks, segmentation, skeleton, backbone, temporal,
                    reconstruction, path)
    try:  # the parameter classes check ranges, before any work
        segmentation_params(segmentation)
        PipelineParams.from_config(config)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    return config


def read_annotations(doc: dict, n_views: int, path: Path) -> tuple[ViewAnnotation, ...]:
    """The [[annotation]] tables of a parsed config ``doc``, one per view, validated."""
    notes = doc.get("annotation")
    if not isinstance(notes, list) or not notes:
        raise InputError(f"{path}: one [[annotation]] table per view is required (clicks and "
                         "the proximal and distal polygons).")
    if len(notes) != n_views:
        raise InputError(f"{path}: {n_views} videos but {len(notes)} [[annotation]] tables;"
                         " give one per view, in the same order.")
    out = []
    for v, t in enumerate(notes):
        where = f"annotation[{v}]"
        _check_keys(t, {"level", "clicks", "proximal_polygon", "distal_polygon"}, where, path)
        for key in ("proximal_polygon", "distal_polygon"):
            if key not in t:
                raise InputError(f"{path}: {where} needs `{key}`.")
        level = t.get("level", "auto")
        if not (level == "auto" or (isinstance(level, int) and not isinstance(level, bool)
                                    and level >= 1)):
            raise InputError(f"{path}: {where}.level must be \"auto\" or a pyramid level ≥ 1; got "
                             f"{level!r}.")
        clicks = (_points(t["clicks"], f"{where}.clicks", path, 3, 1) if "clicks" in t
                  else np.zeros((0, 3)))
        out.append(ViewAnnotation(
            level, clicks,
            _points(t["proximal_polygon"], f"{where}.proximal_polygon", path, 2, 3),
            _points(t["distal_polygon"], f"{where}.distal_polygon", path, 2, 3)))
    return tuple(out)
