"""The state behind ``octojax annotate``: one config, its views, their proposals and edits.

:class:`AnnotationSession` reads a config's videos (its [[annotation]] tables may be missing
or incomplete), builds for each view the SWA pyramid of the window :func:`segment_video`
would segment first (same scale, window and SWA parameters, so a click means here what it
means to ``octojax track``), and fills each view with the saved annotation or, without one,
the automatic proposals (:mod:`octojax.proposals`). Edits are validated as they come;
:meth:`AnnotationSession.save` writes the [[annotation]] tables back into the config with
tomlkit, keeping the rest of the file and its comments, and writes nothing when any view's
annotation is incomplete or the result does not load.

Coordinates are the config's: video pixels (x, y), frames counted in the whole video.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import threading
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import tomlkit

from octojax.errors import InputError
from octojax.io.config import check_clicks, point_rows
from octojax.io.results import write_replacing


@dataclass
class ViewState:
    """One view's annotation as it is being edited.

    level : pyramid level (None without SWA); clicks (K, 3) (x, y, frame); proximal (P, 2)
    and distal (Q, 2) polygons (fewer than 3 points while being drawn); auto : the config
    said ``level = "auto"`` and the level was not changed (saving keeps "auto").
    """

    level: int | None
    clicks: np.ndarray
    proximal: np.ndarray
    distal: np.ndarray
    auto: bool = False

    def copy(self) -> ViewState:
        return ViewState(self.level, self.clicks.copy(), self.proximal.copy(),
                         self.distal.copy(), self.auto)


@dataclass
class View:
    """One camera's video and what the page shows of it.

    video (T, H, W) in [0, 1] (the config's frame range; ``start`` is its first frame in the
    file); window [a, b): the frames of the shown pyramid, counted like ``video``; small (t, h,
    w): those frames at the pyramid's scale, (sx, sy) video pixels → its pixels; clickable
    [lo, b): the window's frames that no earlier window holds — clicks go there, so that
    ``segment_video`` starts from this very window; masks (T, H, W) bool when the silhouettes
    come from another tool (then no pyramid).
    """

    name: str
    error: str | None = None
    video: np.ndarray | None = None
    start: int = 0
    window: tuple[int, int] = (0, 0)
    clickable: tuple[int, int] = (0, 0)
    small: np.ndarray | None = None
    sx: float = 1.0
    sy: float = 1.0
    pyramid: object | None = None
    masks: np.ndarray | None = None
    state: ViewState | None = None
    proposal: ViewState | None = None
    note: str = ""
    proposal_note: str = ""
    edited: bool = False
    composite: bytes = b""
    _labels: dict = field(default_factory=dict)  # level → labels, each made once

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) video pixels."""
        return self.video.shape[2], self.video.shape[1]

    @property
    def n_levels(self) -> int:
        return 0 if self.pyramid is None else self.pyramid.n_levels

    def labels(self, level: int) -> np.ndarray:
        """(t, h, w) int32 segment labels of the window at ``level`` (0: the voxel index);
        each level's are made once, when first asked for, and kept."""
        from octojax.segment import labels

        if level not in self._labels:
            # (an InputError for a level out of range)
            self._labels[level] = labels(self.pyramid, level)
        return self._labels[level]

    def local(self, clicks: np.ndarray) -> np.ndarray:
        """Clicks (K, 3) in the config's coordinates → (K', 3) integer (x, y, frame) in the
        pyramid's pixels and frames, only those inside the shown window."""
        c = np.asarray(clicks, float).reshape(-1, 3)
        keep = self.in_window(c)
        f = np.round(c[:, 2]).astype(int) - self.start - self.window[0]
        t, h, w = self.small.shape
        x = np.clip(np.round(c[keep, 0] * self.sx).astype(int), 0, w - 1)
        y = np.clip(np.round(c[keep, 1] * self.sy).astype(int), 0, h - 1)
        return np.stack([x, y, f[keep]], axis=1)

    def in_window(self, clicks: np.ndarray) -> np.ndarray:
        """(K,) bool: the clicks (K, 3) whose frame lies in the shown window."""
        f = np.round(np.asarray(clicks, float).reshape(-1, 3)[:, 2]).astype(int) - self.start
        return (f >= self.window[0]) & (f < self.window[1])

    def chosen(self, level: int, clicks: np.ndarray) -> list[int]:
        """Segment ids at ``level`` that hold a click of the shown window."""
        from octojax.segment import clicked_segments

        loc = self.local(clicks)
        if not len(loc):
            return []
        return clicked_segments(self.labels(level), loc).tolist()


def _points(value, ncols: int, what: str) -> np.ndarray:
    """A JSON list of points → (K, ncols) float; InputError naming ``what`` otherwise."""
    form = "[x, y]" if ncols == 2 else "[x, y, frame]"
    try:
        a = np.asarray(value if value is not None else [], float)
    except (TypeError, ValueError, OverflowError):  # (an integer too large for a float)
        a = None
    if a is not None and a.size == 0:
        return np.zeros((0, ncols))
    if a is None or a.ndim != 2 or a.shape[1] != ncols or not np.all(np.isfinite(a)):
        raise InputError(f"{what} must be a list of {form} numbers; got {str(value)[:80]}.")
    return a


class AnnotationSession:
    """The views of one config, their annotations and proposals (see the module docstring).

    ``progress(stage, done, total)`` is told about the pyramids and proposals as they are
    built. A view whose video cannot be read keeps its error (``View.error``) and blocks
    :meth:`save`; the others work.

    Threads: callers hold ``state_lock`` around every call but :meth:`preview`, which takes
    it itself and runs its JAX work under ``compute_lock`` (XLA's CPU client is not driven
    from two threads at once), so a slow preview does not hold up the edits.
    """

    def __init__(self, config_path: str | Path, progress=None):
        from octojax.io.config import load_config
        from octojax.segment import segmentation_params

        self.state_lock = threading.RLock()
        self.compute_lock = threading.Lock()
        self.path = Path(config_path)
        self.config = load_config(self.path, annotations=False)
        self.params = segmentation_params(self.config.segmentation)
        self.warnings: list[str] = []
        saved = self._saved_annotations()
        from octojax.io.calibration import read_calibration

        names = None
        try:
            rig = read_calibration(self.config.calibration)
            if len(rig) == len(self.config.videos):
                names = list(rig.names)
        except (InputError, OSError) as err:
            self.warnings.append(f"the calibration could not be read ({err}); `octojax track` "
                                 "will need it.")
        if names is None:
            names = [Path(p).stem for p in self.config.videos]
        self.views: list[View] = []
        for v, path in enumerate(self.config.videos):
            view = View(names[v])
            try:
                self._load_view(view, path, saved[v] if saved else None, progress, v)
            except InputError as err:
                view.error = str(err)
            self.views.append(view)

    # --- loading ---------------------------------------------------------------------------

    def _saved_annotations(self):
        from octojax.io.config import read_annotations

        doc = tomllib.loads(self.path.read_text(encoding="utf-8"))
        self._basis = _basis(doc)
        if "annotation" not in doc:
            return None
        doc, dropped = _without_nonfinite_clicks(doc)
        for v, k, row in dropped:
            self.warnings.append(f"annotation[{v}].clicks[{k}] = {row} is not a number: that "
                                 "click was dropped; the view's other saved clicks are kept "
                                 "(Save writes them without it).")
        try:
            return read_annotations(doc, len(self.config.videos), self.path)
        except InputError as err:
            self.warnings.append(f"the config's [[annotation]] tables were not used ({err}); "
                                 "the page starts from the proposals.")
            return None

    def _load_view(self, view: View, path: Path, saved, progress, v: int) -> None:
        from octojax.io import read_video
        from octojax.io.masks import read_masks
        from octojax.segment import auto_level, build_pyramid
        from octojax.segment.video import downscale, windows

        if not Path(path).exists():
            raise InputError(f"{path}: video not found (recording.videos in {self.path}); fix "
                             "the path in the config and start `octojax annotate` again.")
        frames = self.config.frames
        view.video = read_video(path, frames)
        view.start = 0 if frames is None else frames[0]
        T = view.video.shape[0]
        if saved is not None:  # a bad saved click is dropped and said; the others are kept
            clicks = np.asarray(saved.clicks, float).reshape(-1, 3)
            good = np.ones(len(clicks), bool)
            for k, click in enumerate(clicks):  # named by their values (k counts without NaN)
                try:
                    self._check_clicks(view, click, f"{view.name}: annotation[{v}].clicks")
                except InputError as err:
                    good[k] = False
                    self.warnings.append(f"{err} That click was dropped; the view's other saved "
                                         "clicks are kept (Save writes them without it).")
            saved = dataclasses.replace(saved, clicks=clicks[good])
        if self.config.masks is not None:
            view.masks = read_masks(self.config.masks[v], (view.start, view.start + T))
            if view.masks.shape != view.video.shape:
                raise InputError(f"{self.config.masks[v]}: masks of shape {view.masks.shape} "
                                 f"for a video of {view.video.shape}.")
            view.window = (0, T)
        else:
            spans = windows(T, self.params.window, self.params.overlap)
            first = None
            if saved is not None and len(saved.clicks):
                first = int(np.min(np.round(saved.clicks[:, 2]))) - view.start
            if first is None or not 0 <= first < T:
                first = T // 2
            k = next(k for k, s in enumerate(spans) if s[0] <= first < s[1])
            view.window = spans[k]
            a, b = view.window
            view.clickable = (spans[k - 1][1] if k > 0 else a, b)
            view.small, view.sx, view.sy = downscale(view.video[a:b], self.params.scale)
            if progress is not None:
                progress(f"{view.name}: SWA pyramid", 0, 1)
            view.pyramid = build_pyramid(view.small, self.params.swa)
            if view.pyramid.n_levels == 0:
                raise InputError(f"{view.name}: frames {view.start + a}–{view.start + b - 1} do"
                                 " not coarsen (too small or without structure); raise "
                                 "[segmentation] scale.")
            if progress is not None:
                progress(f"{view.name}: SWA pyramid", 1, 1)
        from octojax.proposals import background, composite

        still = background(view.video)  # the composite's and the proposals'
        view.composite = _png((np.clip(composite(view.video, background=still), 0, 1) * 255
                               + 0.5).astype(np.uint8))
        try:
            view.proposal, view.proposal_note = self._propose(view, still)
        except InputError as err:  # no proposal: the user annotates from scratch
            view.proposal = ViewState(1 if view.pyramid is not None else None, np.zeros((0, 3)),
                                      np.zeros((0, 2)), np.zeros((0, 2)))
            view.proposal_note = (f"no automatic proposal ({err}); click the arm's segments "
                                  "and draw the two polygons")
        view.note = view.proposal_note
        if saved is None:
            view.state = view.proposal.copy()
            return
        level = None
        if view.pyramid is not None:
            loc = view.local(saved.clicks)
            if saved.level == "auto":
                level = auto_level(view.pyramid, loc) if len(loc) else view.proposal.level
            else:
                level = min(int(saved.level), view.n_levels)
                if level < saved.level:
                    self.warnings.append(f"{view.name}: the saved level {saved.level} is above "
                                         f"this pyramid's {view.n_levels} levels; level "
                                         f"{level} is shown (and saved unless changed).")
        view.state = ViewState(level, saved.clicks, saved.proximal_polygon,
                               saved.distal_polygon,
                               auto=saved.level == "auto" and level is not None)
        view.note = "from the config's saved annotation"

    def _propose(self, view: View, still: np.ndarray) -> tuple[ViewState, str]:
        """The automatic proposal of a view (``still``: the video's background,
        :func:`octojax.proposals.background`): clicks where the video moves, the level whose
        segments best cover the moving region, polygons around the silhouettes' ends."""
        from octojax.proposals import motion_masks, propose_clicks, propose_polygons
        from octojax.segment import propose_level
        from octojax.segment.video import upscale

        a, b = view.window
        if view.pyramid is None:
            prox, dist = propose_polygons(view.masks)
            return (ViewState(None, np.zeros((0, 3)), prox, dist),
                    "polygons proposed around the ends of the given silhouettes")
        moving = motion_masks(view.video, frames=(a, b), background=still)  # the window only
        clicks = propose_clicks(view.video, view.clickable, background=still) \
            + [0.0, 0.0, view.start]
        small_motion = np.stack([cv2.resize(m.astype(np.uint8), view.small.shape[:0:-1],
                                            interpolation=cv2.INTER_NEAREST)
                                 for m in moving]).astype(bool)
        level = propose_level(view.pyramid, small_motion, view.local(clicks))
        clicks = np.round(clicks, 2)
        sil = upscale(np.isin(view.labels(level), view.chosen(level, clicks)), view.size)
        prox, dist = propose_polygons(sil)
        note = (f"proposed from motion: level {level} of {view.n_levels}, {len(clicks)} "
                f"clicks; polygons around the ends of that silhouette in frames "
                f"{view.start + a}–{view.start + b - 1} (check them on the composite of the "
                "whole video)")
        return ViewState(level, clicks, prox, dist), note

    # --- reading ---------------------------------------------------------------------------

    def view(self, v: int) -> View:
        if not 0 <= v < len(self.views):
            raise InputError(f"there is no view {v}; this config has {len(self.views)}.")
        return self.views[v]

    def info(self) -> dict:
        """The page's description of the session (JSON-friendly)."""
        out = []
        for view in self.views:
            d = {"name": view.name, "error": view.error}
            if view.error is None:
                T = view.video.shape[0]
                d |= {"width": view.size[0], "height": view.size[1],
                      "frames": [view.start, view.start + T],
                      "window": [view.start + view.window[0], view.start + view.window[1]],
                      "clickable": [view.start + view.clickable[0],
                                    view.start + view.clickable[1]],
                      "segmentation": "swa" if view.pyramid is not None else "masks",
                      "n_levels": view.n_levels}
                if view.small is not None:
                    d |= {"sx": view.sx, "sy": view.sy}  # video pixels → the pyramid's
            out.append(d)
        return {"config": str(self.path), "views": out, "warnings": self.warnings}

    def state(self, v: int) -> dict:
        """A view's annotation, the segments its clicks choose and how it was made."""
        view = self._usable(v)
        s = view.state
        chosen = view.chosen(s.level, s.clicks) if view.pyramid is not None else []
        return {"level": s.level, "clicks": point_rows(s.clicks),
                "proximal_polygon": point_rows(s.proximal), "distal_polygon": point_rows(s.distal),
                "chosen": chosen,
                "note": f"edited; started from: {view.note}" if view.edited else view.note,
                "clicks_elsewhere": int(np.sum(~view.in_window(s.clicks)))
                if view.pyramid is not None else 0}

    def _usable(self, v: int) -> View:
        view = self.view(v)
        if view.error is not None:
            raise InputError(view.error)
        return view

    # --- editing ---------------------------------------------------------------------------

    FIELDS = ("level", "clicks", "proximal_polygon", "distal_polygon")

    def update(self, v: int, changes: dict) -> dict:
        """Apply ``changes`` (any of level, clicks, proximal_polygon, distal_polygon) to view
        ``v`` after checking them; on a bad value nothing changes and InputError says why."""
        view = self._usable(v)
        unknown = set(changes) - set(self.FIELDS)
        if unknown:
            raise InputError(f"unknown field(s) {sorted(unknown)}; the fields are "
                             f"{', '.join(self.FIELDS)}.")
        new = view.state.copy()
        if "level" in changes:
            if view.pyramid is None:
                raise InputError(f"{view.name}: the silhouettes come from [segmentation] masks;"
                                 " there are no pyramid levels to choose.")
            level = changes["level"]
            if isinstance(level, bool) or not isinstance(level, int | float):
                raise InputError(f"{view.name}: level must be a number, one of this view's "
                                 f"pyramid levels 1–{view.n_levels}; got {level!r}.")
            if not 1 <= level <= view.n_levels or level != int(level):  # NaN fails too
                raise InputError(f"{view.name}: level {level} is out of range; this view's "
                                 f"pyramid has levels 1–{view.n_levels}.")
            new.level, new.auto = int(level), False
        if "clicks" in changes:
            new.clicks = _points(changes["clicks"], 3, f"{view.name}: clicks")
            self._check_clicks(view, new.clicks)
        for key, attr in (("proximal_polygon", "proximal"), ("distal_polygon", "distal")):
            if key in changes:
                poly = _points(changes[key], 2, f"{view.name}: {key}")
                W, H = view.size
                if len(poly) and not np.any((poly[:, 0] >= 0) & (poly[:, 0] < W)
                                            & (poly[:, 1] >= 0) & (poly[:, 1] < H)):
                    raise InputError(f"{view.name}: the {key.replace('_', ' ')} lies outside "
                                     f"the {W}×{H} image.")
                setattr(new, attr, poly)
        view.state = new
        view.edited = True
        return self.state(v)

    def _check_clicks(self, view: View, clicks: np.ndarray, who: str | None = None) -> None:
        check_clicks(view.name if who is None else who, clicks, view.size, view.start,
                     view.video.shape[0])

    def toggle(self, v: int, x: float, y: float, frame: float) -> dict:
        """A click on the segment under (x, y) in ``frame`` (rounded to the nearest) at the
        current level: remove the clicks already in that segment, or add this one when there
        are none. Only the frames ``View.clickable`` take clicks (the others belong to an
        earlier window too)."""
        view = self._usable(v)
        if view.pyramid is None:
            raise InputError(f"{view.name}: the silhouettes come from [segmentation] masks; "
                             "there are no segments to click.")
        lo, hi = (view.start + f for f in view.clickable)
        if not np.isfinite(frame):
            raise InputError(f"{view.name}: click frame {frame} is not a number.")
        frame = round(float(frame))  # the nearest frame, as check_clicks and the segmentation
        if not lo <= frame < hi:
            raise InputError(f"{view.name}: frame {frame} takes no clicks; click in frames "
                             f"{lo}–{hi - 1} (the others are segmented from another window).")
        W, H = view.size
        x, y = float(x), float(y)
        if not (-1 <= x <= W and -1 <= y <= H):  # NaN fails too; the rim's pixel is clamped
            raise InputError(f"{view.name}: click ({x:g}, {y:g}) lies outside the {W}×{H} "
                             "image.")
        point = np.array([[min(max(x, 0.0), W - 1), min(max(y, 0.0), H - 1), float(frame)]])
        loc = view.local(point)
        lab = view.labels(view.state.level)
        target = lab[loc[0, 2], loc[0, 1], loc[0, 0]]
        clicks = view.state.clicks
        inside = np.zeros(len(clicks), bool)
        shown = view.in_window(clicks)
        if shown.any():
            mine = view.local(clicks)
            inside[np.nonzero(shown)[0]] = lab[mine[:, 2], mine[:, 1], mine[:, 0]] == target
        view.state = view.state.copy()
        view.state.clicks = (clicks[~inside] if inside.any()
                             else np.concatenate([clicks, np.round(point, 2)]))
        view.edited = True
        return self.state(v)

    def propose(self, v: int) -> dict:
        """Back to the automatic proposal."""
        view = self._usable(v)
        view.state = view.proposal.copy()
        view.note, view.edited = view.proposal_note, False
        return self.state(v)

    # --- pictures --------------------------------------------------------------------------

    def composite_png(self, v: int) -> bytes:
        """The composite of several frames (paper Fig. 8), full size, PNG (made on loading)."""
        return self._usable(v).composite

    def frame_png(self, v: int, frame: int) -> bytes:
        """A frame of the shown window at the pyramid's scale (``frame`` in the whole video),
        PNG: the background of the segments picture."""
        view = self._usable(v)
        f = int(frame) - view.start - view.window[0]
        if view.small is None or not 0 <= f < len(view.small):
            raise InputError(f"{view.name}: frame {frame} is not in the shown window "
                             f"{view.start + view.window[0]}–{view.start + view.window[1] - 1}.")
        return _png((np.clip(view.small[f], 0, 1) * 255 + 0.5).astype(np.uint8))

    def labels_bytes(self, v: int, level: int, frame: int) -> tuple[bytes, int, int]:
        """Segment ids (h, w) of ``frame`` at ``level`` as little-endian int32, with w, h."""
        view = self._usable(v)
        if view.pyramid is None:
            raise InputError(f"{view.name}: no pyramid (the silhouettes come from masks).")
        if not 1 <= level <= view.n_levels:
            raise InputError(f"{view.name}: level {level} is out of range; this view's pyramid "
                             f"has levels 1–{view.n_levels}.")
        f = int(frame) - view.start - view.window[0]
        if not 0 <= f < len(view.small):
            raise InputError(f"{view.name}: frame {frame} is not in the shown window "
                             f"{view.start + view.window[0]}–{view.start + view.window[1] - 1}.")
        lab = view.labels(level)[f]
        return lab.astype("<i4").tobytes(), lab.shape[1], lab.shape[0]

    def preview_frames(self, v: int, n: int = 3) -> list[int]:
        """The frames (whole-video numbers) the preview shows: spread over the window."""
        view = self._usable(v)
        a, b = view.window
        return sorted({view.start + int(round(f)) for f in np.linspace(a, b - 1, n)})

    def preview(self, v: int, n: int = 3) -> np.ndarray:
        """The silhouette and the initial 2D backbone (the pipeline's own stages, with the
        config's parameters; each frame alone, without ``temporal``'s prior) on ``n`` frames of
        the window, side by side: BGR uint8.

        Only the silhouettes are taken under the state lock; the backbones (JAX, compiled on
        the first call) run under the compute lock, so edits go on meanwhile."""
        from octojax.pipeline import PipelineParams
        from octojax.segment.video import upscale
        from octojax.skeleton import describe_flags, skeletal_points_from_masks, track_backbones
        from octojax.viz import overlay_frame

        with self.state_lock:
            view = self._usable(v)
            s = view.state.copy()
            self._check_complete(view)
            frames = self.preview_frames(v, n)
            local = [f - view.start for f in frames]
            if view.pyramid is None:
                masks = view.masks[local]
            else:
                lab = view.labels(s.level)[[f - view.window[0] for f in local]]
                masks = upscale(np.isin(lab, view.chosen(s.level, s.clicks)), view.size)
        params = PipelineParams.from_config(self.config)
        curves = np.zeros((len(frames), 2, 2))
        valid = np.zeros((len(frames), 2), bool)
        reasons = ["empty silhouette"] * len(frames)
        if masks.any():
            with self.compute_lock:
                points = skeletal_points_from_masks(masks, params.threshold, params.poisson)
                bb = track_backbones(points, masks, s.proximal, s.distal, params.backbone)
                curves, valid = np.asarray(bb.curve), np.asarray(bb.valid)
                reasons = [", ".join(describe_flags(int(f))) for f in np.asarray(bb.flags)]
        tiles = []
        for k, f in enumerate(frames):
            tile = overlay_frame(view.video[local[k]], masks[k], curves[k], valid[k],
                                 f"frame {f}", reasons[k])
            for poly, colour in ((s.proximal, (255, 120, 0)), (s.distal, (0, 0, 255))):
                cv2.polylines(tile, [np.round(poly).astype(np.int32)], True, colour, 1,
                              cv2.LINE_AA)
            tiles.append(tile)
        return np.concatenate(tiles, axis=1)

    def preview_png(self, v: int, n: int = 3) -> bytes:
        return _png(self.preview(v, n))

    # --- saving ----------------------------------------------------------------------------

    def _check_complete(self, view: View) -> None:
        s = view.state
        for kind, poly in (("proximal (base)", s.proximal), ("distal (tip)", s.distal)):
            if len(poly) < 3:
                raise InputError(f"{view.name}: the {kind} polygon has {len(poly)} point"
                                 f"{'' if len(poly) == 1 else 's'}; draw at least 3.")
        if view.pyramid is not None and not len(view.local(s.clicks)):
            raise InputError(f"{view.name}: no segment is chosen in the shown frames; click a "
                             "segment inside the arm.")

    def save(self) -> Path:
        """Write every view's annotation into the config's [[annotation]] tables. Raises
        InputError (and writes nothing) when a view has an error or an incomplete annotation,
        when the config's [recording] or [segmentation] changed on disk since it was read, or
        when the written config would not load (or cannot be written)."""
        from octojax.io.config import load_config

        for view in self.views:
            if view.error is not None:
                raise InputError(f"not saved: {view.error}")
            self._check_complete(view)
        try:  # as it is on disk now: edits made there meanwhile are kept
            text = self.path.read_text(encoding="utf-8")
            if _basis(tomllib.loads(text)) != self._basis:
                raise InputError(f"not saved: {self.path}'s [recording] or [segmentation] "
                                 "changed on disk since `octojax annotate` read it, and the "
                                 "annotations were made for the old ones; undo that change "
                                 "and save again, or start `octojax annotate` again.")
            doc = tomlkit.parse(text)
        except OSError as err:
            raise InputError(f"not saved: {self.path} could not be read ({err}).") from None
        except ValueError as err:  # not UTF-8, not TOML (tomllib's and tomlkit's errors)
            raise InputError(f"not saved: {self.path} is no longer valid TOML ({err}); fix it "
                             "and save again.") from None
        tables = doc.get("annotation")
        if not isinstance(tables, tomlkit.items.AoT) or len(tables) != len(self.views):
            if "annotation" in doc:
                doc.remove("annotation")
            tables = tomlkit.aot()
            for _ in self.views:
                tables.append(tomlkit.table())
            doc.append("annotation", tables)
        for view, table in zip(self.views, tables, strict=True):
            s = view.state
            if view.pyramid is not None:
                table["level"] = "auto" if s.auto else int(s.level)
                table["clicks"] = point_rows(s.clicks)
            table["proximal_polygon"] = point_rows(s.proximal)
            table["distal_polygon"] = point_rows(s.distal)
        text = tomlkit.dumps(doc)

        def write(tmp):  # the temporary file replaces the config once it is whole and loads
            tmp.write_text(text, encoding="utf-8")
            try:
                load_config(tmp)
            except InputError as err:
                raise InputError(f"not saved: {self.path} with these annotations would not load"
                                 f" ({str(err).replace(str(tmp), str(self.path))}).") from None
            shutil.copymode(self.path.resolve(), tmp)

        try:  # a symlinked config: its file is replaced, the link kept
            write_replacing(self.path, write)
        except OSError as err:
            raise InputError(f"not saved: {self.path} could not be written ({err}).") from None
        return self.path


def _without_nonfinite_clicks(doc: dict) -> tuple[dict, list]:
    """A parsed config without the clicks that hold NaN or ±inf (which would make
    :func:`read_annotations` refuse every table), and those clicks as (view, index, row)."""
    notes = doc.get("annotation")
    if not isinstance(notes, list):
        return doc, []
    dropped, tables = [], []
    for v, t in enumerate(notes):
        rows = t.get("clicks") if isinstance(t, dict) else None
        bad = [k for k, row in enumerate(rows if isinstance(rows, list) else [])
               if isinstance(row, list) and any(isinstance(c, float) and not math.isfinite(c)
                                                for c in row)]
        if bad:
            dropped += [(v, k, rows[k]) for k in bad]
            t = {**t, "clicks": [row for k, row in enumerate(rows) if k not in bad]}
        tables.append(t)
    return {**doc, "annotation": tables}, dropped


def _basis(doc: dict) -> tuple:
    """What a parsed config's annotations are relative to: its videos, frames and
    segmentation."""
    rec = doc.get("recording")
    rec = rec if isinstance(rec, dict) else {}
    return rec.get("videos"), rec.get("frames"), doc.get("segmentation")


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
