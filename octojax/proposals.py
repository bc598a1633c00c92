"""Automatic proposals for the user's two actions, for the annotator (paper §3.1, §3.2.2).

The method needs, per video, clicks inside the arm (they pick the SWA segments) and a proximal
and a distal polygon (where the base and where the tip move). This module proposes both from the
video and the silhouettes alone, so that the common case is one look and "save":

- :func:`background` — what the change is measured against (pass it to the next three to
  compute it once per video);
- :func:`composite` — several frames in one image over a plain background (the paper's Fig. 8),
  to check or draw the polygons on;
- :func:`motion_masks` — where each frame differs from the background;
- :func:`propose_clicks` — points deep inside the moving region, where motion is rare;
- :func:`propose_polygons` — around the tracks of the silhouettes' two geodesic extremities.

Background and change *(ours)*: the background is the per-pixel temporal median. A frame's
change is its log-ratio to the background less a smooth illumination change (caustics,
flicker: see ``_score``), in units of the frame's robust noise level, so that a change of light
is not taken for motion and an arm darker or brighter than the background is found alike.

Host-side numpy / OpenCV / scikit-image code, like :mod:`octojax.segment.video`.
"""

from __future__ import annotations

import cv2
import numpy as np
from skimage.graph import MCP_Geometric

from octojax.errors import InputError
from octojax.segment.pyramid import RANGE_SLACK, check_intensities

_BACKGROUND_FRAMES = 64  # frames sampled to estimate the background
_CANDIDATE_FRAMES = 8  # frames tried per click
_LOG_EPS = 0.02  # log(I + ε): dark pixels do not blow up the ratio
_LOG_STEP = 1 / 256  # quantisation of the log-ratio for OpenCV's (8-bit) large median filter
_MEDIAN_SIZE = 15  # px, window of the first illumination estimate
_LIGHT_SIGMA = 5.0  # px, the second illumination estimate (Gaussian, changed pixels left out)
_SMOOTH_SIGMA = 1.0  # px, smoothing of the change before thresholding
_CLICK_DEPTH = 2.5  # px, the least depth of a click in the core (but see propose_clicks)
_THRESHOLD = 3.0  # noise σ: the weak hysteresis threshold (the strong one is twice it)


# ----------------------------------------------------------------------------- checks
def _check_video(video) -> np.ndarray:
    return check_intensities(video, "video").astype(np.float32, copy=False)


def _check_silhouettes(silhouettes) -> np.ndarray:
    try:
        silhouettes = np.asarray(silhouettes)
    except ValueError:  # ragged frames
        raise InputError("`silhouettes` must be one (T, H, W) array (frames of one size); got "
                         "frames of different sizes.") from None
    if silhouettes.ndim != 3 or min(silhouettes.shape) < 1:
        raise InputError("`silhouettes` must have shape (T, H, W) with T, H, W ≥ 1; got"
                         f" {silhouettes.shape}.")
    if np.issubdtype(silhouettes.dtype, np.floating) and \
            not np.isin(silhouettes, (0.0, 1.0)).all():
        raise InputError(f"`silhouettes` holds values other than 0 and 1 ({silhouettes.dtype},"
                         " e.g. a network's probabilities, or NaN), which would all count as"
                         " inside; threshold them first (e.g. silhouettes > 0.5).")
    return silhouettes.astype(bool, copy=False)


def _scalar(value):
    """``value`` as a Python int or float when it is one real number (Python, numpy or JAX
    scalar, 0-d array; not a bool or a string), else None."""
    if isinstance(value, (str, bytes)) or np.ndim(value) != 0:
        return None
    try:
        item = np.asarray(value).item()
    except (TypeError, ValueError):
        return None
    return item if isinstance(item, (int, float)) and not isinstance(item, bool) else None


def _whole(value):
    """``value`` as an int when it is a whole number (3, numpy/JAX integers, 3.0), else None."""
    x = _scalar(value)
    return int(x) if x is not None and np.isfinite(x) and x == int(x) else None


def _count(value, name: str) -> int:
    """A count ≥ 1 (``n``, ``n_frames``), or an InputError naming it."""
    n = _whole(value)
    if n is None or n < 1:
        raise InputError(f"`{name}` must be a whole number ≥ 1; got {value!r}.")
    return n


def _frame_range(frames, T: int) -> tuple[int, int]:
    """``frames`` (start, stop) checked against T frames; None: all of them."""
    if frames is None:
        return 0, T
    bounds = None
    if not isinstance(frames, (str, bytes)):
        try:
            bounds = [_whole(f) for f in frames]
        except TypeError:  # not a sequence
            pass
    if bounds is None or len(bounds) != 2 or None in bounds \
            or not 0 <= bounds[0] < bounds[1] <= T:
        raise InputError(f"`frames` must be (start, stop), two whole numbers with 0 ≤ start <"
                         f" stop ≤ {T}; got {frames!r}.")
    return bounds[0], bounds[1]


def _sample(T: int, n: int) -> np.ndarray:
    """Up to n frame indices evenly spaced over [0, T), first and last included."""
    return np.unique(np.round(np.linspace(0, T - 1, max(min(n, T), 1))).astype(int))


# ----------------------------------------------------------------------------- change
def _background(video) -> np.ndarray:
    """Per-pixel temporal median (H, W) float32 over up to 64 evenly sampled frames."""
    return np.median(video[_sample(len(video), _BACKGROUND_FRAMES)], axis=0).astype(np.float32)


def _given_background(background, video) -> np.ndarray:
    """The caller's background (from :func:`background`) checked against the video, or the
    video's own when None."""
    if background is None:
        return _background(video)
    try:
        background = np.asarray(background, np.float32)
    except (TypeError, ValueError):
        raise InputError(f"`background` must be an (H, W) image of intensities; got "
                         f"{type(background).__name__} (make it with background(video)).") \
            from None
    if background.shape != video.shape[1:]:
        raise InputError(f"`background` must have the frames' shape {video.shape[1:]}; got "
                         f"{background.shape} (make it with background(video)).")
    if not np.isfinite(background).all():
        raise InputError("`background` must hold finite intensities in [0, 1] (make it with "
                         "background(video)).")
    lo, hi = float(background.min()), float(background.max())
    if lo < -RANGE_SLACK or hi > 1 + RANGE_SLACK:
        raise InputError(f"`background` must hold intensities in [0, 1], as the video's; its "
                         f"values span [{lo:.4g}, {hi:.4g}] (make it with background(video)).")
    return background


def _in_noise_units(change):
    """change / the frame's robust noise level (median absolute value / 0.6745, over every
    other row and column: the change is smooth at that scale)."""
    return change / max(float(np.median(np.abs(change[::2, ::2]))) / 0.6745, 1e-4)


def _hysteresis(score, low: float, high: float):
    """Pixels above ``low`` connected (8-neighbours) to a pixel above ``high``: (H, W) bool."""
    n, lab = cv2.connectedComponents((score > low).astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(lab[score > high])] = True
    keep[0] = False
    return keep[lab]


def _dilate(mask, size: int):
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def _normalized_blur(values, weight, sigma: float):
    """Gaussian average (H, W) of values over the pixels of weight 1, and its support."""
    support = cv2.GaussianBlur(weight, (0, 0), sigma)
    blurred = cv2.GaussianBlur(values * weight, (0, 0), sigma)
    return blurred / np.maximum(support, 1e-6), support


def _score(frame, background, threshold: float):
    """|change| of one frame (H, W) against the background, in noise units (H, W) float32.

    The log-ratio to the background less the illumination change, estimated twice: a 15 px
    median (robust to a thin arm, and leaving no halo around it), then a Gaussian (σ = 5 px)
    over the pixels not found changed with the first (hysteresis at the threshold and twice it,
    grown by 2 px) — where none are near, the Gaussian at 4σ, and where none at all, no
    correction. Smoothed (σ = 1 px) before it is measured in noise units."""
    ratio = np.log(frame + _LOG_EPS) - np.log(background + _LOG_EPS)
    q = np.clip(np.round(128 + ratio / _LOG_STEP), 0, 255).astype(np.uint8)
    median = (cv2.medianBlur(q, _MEDIAN_SIZE).astype(np.float32) - 128) * _LOG_STEP
    first = np.abs(_in_noise_units(cv2.GaussianBlur(ratio - median, (0, 0), _SMOOTH_SIGMA)))
    keep = (~_dilate(_hysteresis(first, threshold, 2 * threshold), 5)).astype(np.float32)
    light, support = _normalized_blur(ratio, keep, _LIGHT_SIGMA)
    if np.any(support <= 0.05):
        wide, wide_support = _normalized_blur(ratio, keep, 4 * _LIGHT_SIGMA)
        light = np.where(support > 0.05, light, np.where(wide_support > 0.01, wide, 0.0))
    change = cv2.GaussianBlur((ratio - light).astype(np.float32), (0, 0), _SMOOTH_SIGMA)
    return np.abs(_in_noise_units(change)).astype(np.float32)


def _clean(mask, min_area: int):
    """Close one-pixel gaps and drop components smaller than min_area pixels."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    closed = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, kernel)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= min_area
    big[0] = False
    return big[lab]


def _min_area(H: int, W: int) -> int:
    return max(12, int(round(1e-4 * H * W)))


def _masks(video, background, frames, threshold: float):
    """Motion masks (F, H, W) bool of the given frames, and their cores: the pixels whose
    change is above twice the threshold and at least half the largest within 5 px (a blurred
    edge of high contrast stays above the threshold well outside the arm; its half maximum is
    the edge)."""
    H, W = video.shape[1:]
    masks, cores = [], []
    peak = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (11, 11))
    for f in frames:
        score = _score(video[f], background, threshold)
        masks.append(_clean(_hysteresis(score, threshold, 2 * threshold), _min_area(H, W)))
        cores.append(masks[-1] & (score > 2 * threshold)
                     & (score >= 0.5 * cv2.dilate(score, peak)))
    return np.stack(masks), np.stack(cores)


# ----------------------------------------------------------------------------- public API
def background(video) -> np.ndarray:
    """The background (H, W) float32 of a (T, H, W) video in [0, 1]: the per-pixel temporal
    median over up to 64 evenly spaced frames. :func:`composite`, :func:`motion_masks` and
    :func:`propose_clicks` each compute it when not given it."""
    return _background(_check_video(video))


def composite(video, n_frames: int = 8, background: np.ndarray | None = None) -> np.ndarray:
    """One image showing the arm at several moments over a plain background (paper, Fig. 8).

    video : (T, H, W) float in [0, 1]. n_frames : frames shown, evenly spaced over the video
    (first and last included; at most T). Returns (H, W) float32 in [0, 1]: the background
    (temporal median, see the module docstring), and within 4 px of where a shown frame moved
    (:func:`motion_masks`), the value of the shown frame that changed most there (in noise
    units: the arm shows whether it is darker or brighter than the background; the 4 px take
    in a thin tip of low contrast that the masks miss). background : :func:`background` of
    the video, if already made.
    """
    video = _check_video(video)
    n_frames = _count(n_frames, "n_frames")
    background = _given_background(background, video)
    out = background.copy()
    best = np.zeros_like(background)
    H, W = background.shape
    for f in _sample(len(video), n_frames):
        score = _score(video[f], background, _THRESHOLD)
        found = _dilate(_clean(_hysteresis(score, _THRESHOLD, 2 * _THRESHOLD),
                               _min_area(H, W)), 9)
        better = found & (score > best)
        out[better] = video[f][better]
        best[better] = score[better]
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def motion_masks(video, threshold: float = _THRESHOLD, frames: tuple[int, int] | None = None,
                 background: np.ndarray | None = None) -> np.ndarray:
    """Where each frame differs from the background: (T, H, W) bool, or (stop − start, H, W)
    for the frames [start, stop) of ``frames`` (the background is still the whole video's).

    video : (T, H, W) float in [0, 1]. threshold : the weak hysteresis threshold in noise σ
    (the change of a frame, module docstring); a pixel is kept when its change exceeds it and it
    is connected to a pixel whose change exceeds twice it. Clean-up: a 3 × 3 closing, and
    components smaller than max(12, 10⁻⁴ H W) pixels are dropped. background :
    :func:`background` of the video, if already made.

    Limitation: the background is a median, so a part of the arm that never moves is missed
    (it is background), and where the arm lies in more than about half the frames, the median
    is the arm: there the frames it leaves show a "ghost" (the background seen as change) and
    the frames it is in show nothing. A shadow or a disturbed background moving with the arm
    is change too; a change of light smooth over about 15 px (caustics, flicker) is not.
    """
    video = _check_video(video)
    start, stop = _frame_range(frames, len(video))
    if _scalar(threshold) is None or not 0 < _scalar(threshold) < np.inf:
        raise InputError(f"`threshold` must be a finite number > 0 (noise σ); got {threshold!r}.")
    return _masks(video, _given_background(background, video), range(start, stop),
                  threshold)[0]


def propose_clicks(video, frames: tuple[int, int] | None = None, n: int = 3,
                   background: np.ndarray | None = None) -> np.ndarray:
    """Points surely inside the arm, to pick the SWA segments (user action 1, paper §3.1).

    video : (T, H, W) float in [0, 1]. frames : (start, stop), the frames [start, stop) to
    click in (None: all). n : the most clicks; the range is cut into n equal parts, and each
    part gives at most one click, at its frame and pixel of best score. background :
    :func:`background` of the video, if already made.

    The score of a pixel p is d² times the least of ``max(1 − 2 ν, 0)`` over the disk of radius
    d around p, where

    - d is p's depth (px, distance to the edge) in the core of the moving region: the
      :func:`motion_masks` region less its blurred edges (the pixels changed by at least twice
      the threshold and by at least half the most within 5 px), in its parts at least a tenth
      the size of the largest in the range;
    - ν is the share of frames in which a pixel moves. Rare motion means the median there is
      the background, so the change is the arm and not a ghost; the whole disk must be so, for a
      ghost beside the arm to be left out.

    Pixels less than 2 px deep are never proposed, and a part whose best is less than 2.5 px
    deep gives no click (on a thin part, a one-pixel error of the core's edge puts a click
    beside the arm) unless no part has a deeper one: then the best of all is the one click.
    Work is bounded for long videos: ν is measured on up to 64 frames evenly spaced over the
    video, and up to 8 evenly spaced frames of each part are tried.

    Returns (K, 3) float64 (x, y, frame), 1 ≤ K ≤ n, in frame order; x, y integer pixels.
    Raises InputError when nothing moves in the range.
    """
    video = _check_video(video)
    T = len(video)
    start, stop = _frame_range(frames, T)
    n = _count(n, "n")
    background = _given_background(background, video)
    # ν from up to 64 frames of the whole video; candidates: up to 8 frames of each part.
    chunks = [c[_sample(len(c), _CANDIDATE_FRAMES)]
              for c in np.array_split(np.arange(start, stop), min(n, stop - start))]
    sampled = _sample(T, _BACKGROUND_FRAMES)
    needed = np.union1d(sampled, np.concatenate(chunks))
    masks, cores = _masks(video, background, needed, _THRESHOLD)
    row = {int(f): i for i, f in enumerate(needed)}
    moving = masks[[row[int(f)] for f in sampled]].mean(axis=0)
    weight = np.clip(1.0 - 2.0 * moving, 0.0, 1.0).astype(np.float32)
    candidates = np.concatenate(chunks)
    parts = {int(f): cv2.connectedComponentsWithStats(masks[row[int(f)]].astype(np.uint8),
                                                      connectivity=8) for f in candidates}
    largest = max((int(st[1:, cv2.CC_STAT_AREA].max()) for _, _, st, _ in parts.values()
                   if len(st) > 1), default=0)
    depths = {}
    for f, (_, lab, stats, _) in parts.items():
        big = stats[:, cv2.CC_STAT_AREA] >= 0.1 * largest
        big[0] = False
        # Padded: OpenCV takes the outside of the image as inside the region.
        depths[f] = cv2.distanceTransform(np.pad(big[lab] & cores[row[f]], 1).astype(np.uint8),
                                          cv2.DIST_L2, 5)[1:-1, 1:-1]
    # The least weight over disks of growing radii; a pixel of depth d uses the largest ≤ d.
    deepest = max(float(d.max()) for d in depths.values())
    radii = np.array([r for r in (2, 3, 4, 6, 8, 11, 16, 23, 32, 45, 64, 90, 128)
                      if r <= max(deepest, 2)])
    eroded = np.stack([cv2.erode(weight, cv2.getStructuringElement(
        cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) for r in radii])
    best = []  # per part: (score, depth, (x, y, frame))
    for chunk in chunks:
        best.append((0.0, 0.0, None))
        for f in chunk:
            depth = depths[int(f)]
            k = np.clip(np.searchsorted(radii, depth, side="right") - 1, 0, len(radii) - 1)
            disk = np.take_along_axis(eroded, k[None], 0)[0]
            score = np.where(depth >= 2.0, depth**2 * disk, 0.0)
            i = int(np.argmax(score))
            if score.flat[i] > best[-1][0]:
                y, x = divmod(i, score.shape[1])
                best[-1] = (float(score.flat[i]), float(depth.flat[i]), (x, y, int(f)))
    clicks = [b[2] for b in best if b[2] is not None and b[1] >= _CLICK_DEPTH]
    if not clicks and any(b[2] is not None for b in best):
        clicks = [max(best, key=lambda b: b[0])[2]]
    if not clicks:
        raise InputError(f"nothing moves in frames {start}–{stop - 1} (no change from the"
                         " background 2 px deep or more, where the arm is in fewer than half"
                         " the frames): click inside the arm yourself, or give a range of"
                         " frames in which the arm moves.")
    return np.asarray(clicks, np.float64).reshape(-1, 3)


def propose_polygons(silhouettes, margin: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """Proximal and distal polygons around where the base and the tip move (paper §3.2.2).

    silhouettes : (T, H, W) bool, the arm in each frame (from SWA or another tool; a few frames
    may be empty or wrong). margin : px added around the ends' paths.

    Per frame, the largest component gives its two geodesic extremities (a double sweep of
    shortest paths inside it); each end is moved to the centre of its largest inscribed disk
    near the end (radius r: the local half-width). Frames whose component is less than half or
    more than twice the median area, or less than 0.6 times the median geodesic length, are
    skipped. The ends are linked frame to frame into two tracks (the assignment minimising the
    total displacement); the base is the track that moves less (mean distance to its median
    position) or, when both move about as much, the thicker end. Each polygon outlines the
    region swept by its track, each position grown by ``r + margin`` and consecutive positions
    joined. Where the two regions overlap, each pixel goes to the nearer track, and a strip
    (2 px, widened up to 8 px until the outlines do not overlap) keeps the polygons apart.

    Returns (proximal (P, 2), distal (Q, 2)) float64 pixel polygons (x, y), P, Q ≥ 3, inside
    the image and not overlapping. Raises InputError when no frame has a usable silhouette.
    """
    silhouettes = _check_silhouettes(silhouettes)
    if _scalar(margin) is None or not 0 <= _scalar(margin) < np.inf:
        raise InputError(f"`margin` must be a finite number of px ≥ 0; got {margin}.")
    T, H, W = silhouettes.shape
    found = [_ends(s) for s in silhouettes]
    ok = [f for f in range(T) if found[f] is not None]
    if not ok:
        raise InputError("the silhouettes are empty (or under 3 px) in every frame: segment "
                         "the arm first (check the clicks and the scale), or draw the polygons"
                         " yourself.")
    area = np.array([found[f][2] for f in ok], float)
    length = np.array([found[f][3] for f in ok], float)
    usable = (area >= 0.5 * np.median(area)) & (area <= 2.0 * np.median(area)) \
        & (length >= 0.6 * np.median(length)) & (length > 0)
    ok = [f for f, u in zip(ok, usable, strict=True) if u]
    if not ok:
        raise InputError("no frame has a silhouette with two distinct ends (the arm is a single"
                         " point or blob): check the segmentation, or draw the polygons"
                         " yourself.")
    ends = np.stack([found[f][0] for f in ok])  # (m, 2 ends, 2)
    radii = np.stack([found[f][1] for f in ok])  # (m, 2)
    order = _link(ends)
    idx = np.arange(len(ok))
    tracks = np.stack([ends[idx, order], ends[idx, 1 - order]], 1)  # (m, 2 tracks, 2)
    r = np.stack([radii[idx, order], radii[idx, 1 - order]], 1)
    spread = [float(np.mean(np.linalg.norm(tracks[:, j] - np.median(tracks[:, j], 0), axis=1)))
              for j in range(2)]
    if abs(spread[0] - spread[1]) > 0.2 * max(spread) + 1.0:
        base = int(np.argmin(spread))
    else:  # both ends move about as much (or neither): the base is the thicker end
        base = int(np.argmax(np.median(r, 0)))
    regions = [_swept(tracks[:, j], r[:, j] + margin, (H, W)) for j in (base, 1 - base)]
    return _separate(regions, [tracks[:, base], tracks[:, 1 - base]], (H, W))


# ----------------------------------------------------------------------------- polygons
def _ends(mask):
    """The two ends of the largest component of a silhouette (H, W), or None.

    Returns (ends (2, 2) px (x, y), half-widths (2,) px, area px, geodesic length px): each end
    is the centre of the largest inscribed disk within a geodesic distance 2 r + 2 of an
    extremity, found by growing r from the extremity's own depth.
    """
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x0, y0, w, h, area = (int(v) for v in stats[k])
    if area < 3:
        return None
    inside = np.pad(lab[y0:y0 + h, x0:x0 + w] == k, 1)  # a background frame for the transform
    depth = cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, 5)
    mcp = MCP_Geometric(np.where(inside, 1.0, np.inf))

    def farthest(start):
        dist, _ = mcp.find_costs([start])
        dist = np.where(np.isfinite(dist) & inside, dist, -1.0)
        return np.unravel_index(int(np.argmax(dist)), dist.shape), dist

    a, _ = farthest(np.unravel_index(int(np.argmax(depth)), depth.shape))
    b, dist_a = farthest(a)
    _, dist_b = farthest(b)
    ends, radii = [], []
    for e, dist in ((a, dist_a), (b, dist_b)):
        r = max(float(depth[e]), 1.0)
        for _ in range(8):
            near = (dist >= 0) & (dist <= 2 * r + 2)
            grown = float(depth[near].max())
            if grown <= r:
                break
            r = grown
        near = (dist >= 0) & (dist <= 2 * r + 2)
        i = int(np.argmax(np.where(near, depth, -1.0)))
        yy, xx = np.unravel_index(i, depth.shape)
        ends.append((xx - 1 + x0, yy - 1 + y0))
        radii.append(float(depth.flat[i]))
    return np.asarray(ends, float), np.asarray(radii), area, float(dist_a[b])


def _link(ends):
    """Which end of each frame continues the first track: (m,) int in {0, 1}, the assignment
    minimising the total displacement of both tracks (dynamic programming over frames).

    ends (m, 2, 2): per frame, the two ends (x, y).
    """
    m = len(ends)
    cost = np.zeros(2)
    back = np.zeros((m, 2), int)
    for f in range(1, m):
        step = np.empty((2, 2))  # [previous order, this order]
        for p in range(2):
            for q in range(2):
                step[p, q] = (np.linalg.norm(ends[f, q] - ends[f - 1, p])
                              + np.linalg.norm(ends[f, 1 - q] - ends[f - 1, 1 - p]))
        total = cost[:, None] + step
        back[f] = np.argmin(total, axis=0)
        cost = total.min(axis=0)
    order = np.zeros(m, int)
    order[-1] = int(np.argmin(cost))
    for f in range(m - 1, 0, -1):
        order[f - 1] = back[f, order[f]]
    return order


def _swept(track, radius, shape):
    """The region (H, W) bool swept by disks of the given radii (m,) along a track (m, 2):
    every position as a disk, consecutive positions joined (not a convex hull)."""
    canvas = np.zeros(shape, np.uint8)
    p = np.round(track).astype(int)
    # A disk of radius H + W about a point of the image holds the image (and OpenCV refuses
    # lines thicker than 32767 px): larger radii draw the same.
    radius = np.minimum(radius, shape[0] + shape[1])
    for i in range(len(track)):
        rr = int(np.ceil(radius[i]))
        cv2.circle(canvas, (int(p[i, 0]), int(p[i, 1])), rr, 255, -1)
        if i + 1 < len(track):
            cv2.line(canvas, (int(p[i, 0]), int(p[i, 1])), (int(p[i + 1, 0]), int(p[i + 1, 1])),
                     255, 2 * min(rr, int(np.ceil(radius[i + 1]))))
    return canvas > 0


def _track_distance(track, shape):
    """Distance (H, W) px from every pixel to the polyline of a track (m, 2)."""
    canvas = np.full(shape, 255, np.uint8)
    p = np.round(track).astype(np.int32)
    if len(p) == 1:
        cv2.circle(canvas, (int(p[0, 0]), int(p[0, 1])), 0, 0, -1)
    else:
        cv2.polylines(canvas, [p.reshape(-1, 1, 2)], False, 0, 1)
    return cv2.distanceTransform(canvas, cv2.DIST_L2, 5)


def _outline(region):
    """Polygon (K ≥ 3, 2) float64 around the largest part of a region (H, W) bool, or None."""
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    largest = max(contours, key=cv2.contourArea)
    poly = cv2.approxPolyDP(largest, 1.5, True)[:, 0, :]
    if len(poly) < 3:
        poly = largest[:, 0, :]
    if len(poly) < 3:
        return None
    return poly.astype(np.float64)


def _overlap(p, q, shape) -> bool:
    """Whether two polygons share a pixel or one holds a vertex of the other."""
    a, b = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
    cv2.fillPoly(a, [np.round(p).astype(np.int32)], 1)
    cv2.fillPoly(b, [np.round(q).astype(np.int32)], 1)
    if np.any(a & b):
        return True
    pc, qc = p.astype(np.float32), q.astype(np.float32)
    return any(cv2.pointPolygonTest(qc, (float(x), float(y)), False) >= 0 for x, y in p) or \
        any(cv2.pointPolygonTest(pc, (float(x), float(y)), False) >= 0 for x, y in q)


def _separate(regions, tracks, shape):
    """Outlines of the proximal and distal regions (H, W) bool, made disjoint: a pixel in both
    goes to the nearer track, and a strip of growing width is cleared between them until the
    polygons do not overlap."""
    d_base, d_tip = (_track_distance(t, shape) for t in tracks)
    both = regions[0] & regions[1]
    prox = regions[0] & ~(both & (d_tip < d_base))
    dist = regions[1] & ~(both & (d_base <= d_tip))
    for gap in (2, 3, 4, 6, 8):
        strip = _dilate(prox, 2 * gap + 1) & _dilate(dist, 2 * gap + 1)
        polygons = _outline(prox & ~strip), _outline(dist & ~strip)
        if polygons[0] is None or polygons[1] is None:
            break
        if not _overlap(polygons[0], polygons[1], shape):
            return polygons
    raise InputError("the base and the tip move over the same place in these silhouettes, so"
                     " no two separate polygons can be proposed: draw them yourself.")
