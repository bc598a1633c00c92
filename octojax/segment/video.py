"""Silhouettes of a whole video from one user choice (paper §3.1, user action 1).

:func:`segment_video` builds the SWA pyramid of a (T, H, W) video — at a reduced spatial
``scale``, and in overlapping time windows so memory does not grow with T — and returns the
union of the segments containing the user's clicks, resized back to the video's pixels.

Windows are segmented one after another, starting from the window holding the first click and
moving away from it in both directions. Labels stay consistent across windows *(ours)*: in a
window, the chosen segments are those containing a click of that window plus those lying at
least half inside the neighbouring window's silhouette over the frames the two share.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import cv2
import numpy as np

from octojax.errors import InputError
from octojax.params import is_int
from octojax.segment.pyramid import (
    Pyramid,
    SWAParams,
    auto_level,
    build_pyramid,
    check_intensities,
    click_array,
    clicked_segments,
    labels,
    level_labels,
)


@dataclass(frozen=True)
class SegmentationParams:
    """scale : the pyramid is built on frames resized by this factor (0 < scale ≤ 1; the
    cost grows as scale²); window : frames per pyramid (0: the whole video in one);
    overlap : frames shared by consecutive windows; swa : the coarsening parameters."""

    scale: float = 0.5
    window: int = 20
    overlap: int = 4
    swa: SWAParams = field(default_factory=SWAParams)

    def __post_init__(self):
        _check_scale(self.scale)
        for name in ("window", "overlap"):
            value = getattr(self, name)
            if not is_int(value) or value < 0:
                raise InputError(f"segmentation {name} must be a whole number of frames ≥ 0; "
                                 f"got {value!r}.")
        if not isinstance(self.swa, SWAParams):
            raise InputError(f"segmentation `swa` must be SWAParams; got "
                             f"{type(self.swa).__name__} (from a table: "
                             "segmentation_params(table)).")
        if self.window == 1:
            raise InputError("segmentation window must be 0 (the whole video in one) or at "
                             "least 2 frames (windows overlap by at least one frame); got 1.")
        # a window without clicks continues its neighbour's silhouette over shared frames
        if self.window and not 1 <= self.overlap < self.window:
            raise InputError(f"segmentation overlap must be in [1, window = {self.window}) "
                             f"frames (windows continue each other over the frames they "
                             f"share); got {self.overlap}.")


def _check_scale(scale) -> None:
    try:
        good = 0 < scale <= 1
    except TypeError:  # e.g. a string
        good = False
    if not good:
        raise InputError(f"segmentation scale must be in (0, 1]; got {scale}.")


def segmentation_params(table: dict) -> SegmentationParams:
    """SegmentationParams from a flat table (the config's [segmentation]: scale, window,
    overlap and any SWAParams field)."""
    own = {k: v for k, v in table.items() if k in ("scale", "window", "overlap")}
    swa = {k: v for k, v in table.items() if k not in own}
    unknown = sorted(set(swa) - {f.name for f in fields(SWAParams)})
    if unknown:
        raise InputError(f"unknown segmentation parameter(s) {unknown}; known: scale, window, "
                         f"overlap, {', '.join(f.name for f in fields(SWAParams))}.")
    return SegmentationParams(**own, swa=SWAParams(**swa))


@dataclass
class VideoSegmentation:
    """masks (T, H, W) bool; windows : the [start, stop) frames of each pyramid; levels :
    the pyramid level used in each; n_segments : the segments chosen in each; pyramid : the
    pyramid of the first window segmented (the one holding the first click), at the reduced
    scale, and ``clicks`` in its pixels and frames — for :func:`octojax.viz.pyramid_figure`."""

    masks: np.ndarray
    levels: list[int]
    windows: list[tuple[int, int]]
    n_segments: list[int]
    first: int
    pyramid: Pyramid
    clicks: np.ndarray


def windows(T: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """The [start, stop) frames of each pyramid over T frames (one window when ``window`` is
    0 or at least T; else 1 ≤ overlap < window)."""
    if window and not 1 <= overlap < window:
        raise InputError(f"window overlap must be in [1, window = {window}); got {overlap}.")
    if not window or window >= T:
        return [(0, T)]
    step = window - overlap
    starts = list(range(0, max(T - window, 0) + 1, step))
    if starts[-1] + window < T:
        starts.append(T - window)
    return [(a, a + window) for a in starts]


def downscale(video: np.ndarray, scale: float) -> tuple[np.ndarray, float, float]:
    """The (T, h, w) video the pyramid is built on (each frame resized by ``scale``) and the
    factors (sx, sy) that take video pixels to its pixels (x_small = sx · x)."""
    _check_scale(scale)
    T, H, W = video.shape
    w, h = max(round(W * scale), 2), max(round(H * scale), 2)
    small = _resize(video, (w, h), cv2.INTER_AREA) if (w, h) != (W, H) else video
    return small, (w - 1) / max(W - 1, 1), (h - 1) / max(H - 1, 1)


def upscale(masks: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Silhouettes (T, h, w) bool at the pyramid's size → (T, H, W) bool, size = (W, H)."""
    if masks.shape[1:] == (size[1], size[0]):
        return np.asarray(masks, bool)
    return _resize(np.asarray(masks, np.float32), size, cv2.INTER_LINEAR) > 0.5


def _resize(frames: np.ndarray, size: tuple[int, int], interpolation) -> np.ndarray:
    """(T, h, w) frames → (T, H, W) with size = (W, H)."""
    return np.stack([cv2.resize(f, size, interpolation=interpolation) for f in frames])


def segment_video(video, clicks, level: int | str = "auto",
                  params: SegmentationParams | None = None, progress=None
                  ) -> VideoSegmentation:
    """The silhouettes of a (T, H, W) grayscale video in [0, 1] from clicks (K, 3) = (x, y,
    frame) inside the arm (a click's frame is rounded to the nearest), at pyramid ``level``
    (an integer ≥ 1, a window's top level when above it, or ``"auto"``:
    :func:`~octojax.segment.auto_level`) in the windows holding clicks; in the others, at the
    level whose segments best continue the neighbouring window's silhouette."""
    params = SegmentationParams() if params is None else params
    if not isinstance(params, SegmentationParams):
        raise InputError(f"segment_video's `params` must be SegmentationParams; got "
                         f"{type(params).__name__} (SWAParams go in SegmentationParams(swa=…);"
                         " from a table: segmentation_params(table)).")
    video = check_intensities(video, "video").astype(np.float32, copy=False)
    T, H, W = video.shape
    clicks = click_array(clicks).copy()
    if np.any((clicks[:, 0] < 0) | (clicks[:, 0] > W - 1) | (clicks[:, 1] < 0)
              | (clicks[:, 1] > H - 1) | (clicks[:, 2] < 0) | (clicks[:, 2] > T - 1)):
        raise InputError(f"a click lies outside the {W}×{H} video of {T} frames: "
                         f"{clicks.tolist()}.")
    clicks[:, 2] = np.round(clicks[:, 2])  # a click is in one frame: its window is that one's
    if not (level == "auto" or (is_int(level) and level >= 1)):
        raise InputError(f"`level` must be \"auto\" or a pyramid level ≥ 1; got {level!r}.")
    small, sx, sy = downscale(video, params.scale)
    h, w = small.shape[1:]
    spans = windows(T, params.window, params.overlap)
    first = int(np.min(clicks[:, 2]))
    k0 = next(k for k, (a, b) in enumerate(spans) if a <= first < b)
    order = list(range(k0, len(spans))) + list(range(k0 - 1, -1, -1))
    soft = np.zeros((T, h, w), bool)  # the chosen segments, per frame, at the small size
    done = np.zeros(T, bool)
    levels, n_segments = [0] * len(spans), [0] * len(spans)
    for step, k in enumerate(order):
        a, b = spans[k]
        pyr = build_pyramid(small[a:b], params.swa)
        if pyr.n_levels == 0:
            raise InputError(f"frames {a}–{b - 1} do not coarsen (too small or without "
                             "structure); segment a larger video or lower the scale less.")
        inside = (clicks[:, 2] >= a) & (clicks[:, 2] < b)
        local = np.stack([clicks[inside, 0] * sx, clicks[inside, 1] * sy,
                          clicks[inside, 2] - a], axis=1)
        known = done[a:b]
        if inside.any():
            s = auto_level(pyr, local) if level == "auto" else min(int(level), pyr.n_levels)
            lab = labels(pyr, s)
            ids = set(clicked_segments(lab, local).tolist())
            if known.any():
                ids |= _carried(lab[known], soft[a:b][known])
        else:
            s, ids, lab = _best_carried(pyr, soft[a:b], known)
        soft[a:b][~known] = np.isin(lab, sorted(ids))[~known]
        done[a:b] = True
        levels[k], n_segments[k] = s, len(ids)
        if step == 0:
            first_pyramid, first_clicks = pyr, local
        del pyr, lab  # before the next window's pyramid is built: memory is one window's
        if progress is not None:
            progress("segmentation windows", step + 1, len(spans))
    return VideoSegmentation(upscale(soft, (W, H)), levels, spans, n_segments, k0, first_pyramid,
                             first_clicks)


def _carried(lab: np.ndarray, previous: np.ndarray) -> set[int]:
    """Segments lying at least half inside the ``previous`` silhouette, given the labels and
    the silhouette over the frames a neighbouring window already segmented."""
    seen = lab.ravel()
    share = np.bincount(seen, previous.ravel()) / np.maximum(np.bincount(seen), 1)
    return set(np.nonzero(share >= 0.5)[0].tolist())


def _best_carried(pyr: Pyramid, previous: np.ndarray, known: np.ndarray,
                  tolerance: float = 0.8) -> tuple[int, set[int], np.ndarray]:
    """A window without clicks: of the levels whose carried segments continue the
    neighbour's silhouette — IoU with it over the shared frames at least ``tolerance`` × the
    best level's, and a volume ratio r (the segments' volume / the silhouette's mean area in
    the shared frames × the window's frames) within [tolerance, 1/tolerance] (waived when no
    level's is) — the one whose segments are most salient (lowest volume-weighted mean Γ), as
    :func:`~octojax.segment.auto_level` chooses for clicks. Fine levels match the shared
    frames closely but barely reach the new ones (r < 1, Γ high: pieces); coarse ones reach
    them and may take in background (r > 1) *(ours; the volume test assumes the body's
    area changes little within a window. It replaced "the coarsest level within 0.8 × the
    best IoU", which let a fifth of the worm's area leak into a curl's enclosed background
    and carried the leak on for 100 frames — README)*. The levels are compared on the shared
    frames' labels alone (a quarter of a default window's voxels) and the aggregates'
    volumes and Γ; only the chosen level is labelled throughout. Returns the level, the
    segment ids and the level's labels."""
    T, H, W = pyr.shape
    shared = (np.flatnonzero(known)[:, None] * (H * W) + np.arange(H * W)).ravel()
    prev = previous[known].ravel()
    expected = prev.sum() / known.sum() * T
    found = []  # (IoU, r, Γ, level, ids)
    for s, lab in enumerate(level_labels(pyr, shared), 1):
        ids = _carried(lab, prev)
        lv, k = pyr.levels[s - 1], sorted(ids)
        volume = lv.volume[k].sum()
        if volume > 0:
            sil = np.isin(lab, k)
            iou = (sil & prev).sum() / max((sil | prev).sum(), 1)
            found.append((iou, volume / expected, lv.gamma[k] @ lv.volume[k] / volume, s, ids))
    if not found:
        raise InputError("a window without clicks has no segment inside the neighbouring "
                         "window's silhouette; add a click in it, or use longer windows.")
    best = max(f[0] for f in found)
    found = [f for f in found if f[0] >= tolerance * best]
    kept = [f for f in found if tolerance <= f[1] <= 1 / tolerance] or found
    _, _, _, s, ids = min(kept, key=lambda f: f[2])
    return s, ids, labels(pyr, s)
