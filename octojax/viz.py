"""Pictures of recordings and results (host code: NumPy + OpenCV drawing, no display).

:func:`pyramid_figure` shows the SWA pyramid like the paper's Fig. 4: a few consecutive levels
(rows) for a few frames (columns), each segment in its own colour, for the user to choose the
level and the segments inside the arm.
"""

from __future__ import annotations

import cv2
import numpy as np

from octojax.errors import InputError


def _to_bgr(gray: np.ndarray) -> np.ndarray:
    g = (np.clip(gray, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


def draw_backbone(image_bgr: np.ndarray, points: np.ndarray, thickness: int = 2) -> np.ndarray:
    """Draw a 2D backbone (n, 2) coloured base (blue) → tip (red) onto a BGR uint8 image."""
    out = image_bgr.copy()
    n = len(points)
    shift = 4  # sub-pixel drawing
    p = np.round(np.asarray(points) * (1 << shift)).astype(np.int64)
    for i in range(n - 1):
        a = i / max(n - 2, 1)
        colour = (int(255 * (1 - a)), 60, int(255 * a))
        cv2.line(out, tuple(map(int, p[i])), tuple(map(int, p[i + 1])), colour, thickness,
                 cv2.LINE_AA, shift)
    cv2.circle(out, tuple(map(int, p[0])), 4 << shift, (255, 255, 0), 1, cv2.LINE_AA, shift)
    return out


def contact_sheet(videos: np.ndarray, backbones: np.ndarray | None = None,
                  frames: tuple[int, ...] | None = None, scale: float = 0.5,
                  labels: list[str] | None = None) -> np.ndarray:
    """A grid of frames: one row per view, one column per chosen frame (default: first,
    middle, last), with the 2D backbone drawn when given.

    videos (V, T, H, W) in [0, 1]; backbones (V, T, n, 2) pixels. Returns BGR uint8.
    """
    V, T, H, W = videos.shape
    frames = frames or (0, T // 2, T - 1)
    rows = []
    for v in range(V):
        tiles = []
        for f in frames:
            img = _to_bgr(videos[v, f])
            if backbones is not None:
                img = draw_backbone(img, backbones[v, f])
            text = f"{labels[v] if labels else f'view {v}'}  frame {f}"
            cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 255), 1,
                        cv2.LINE_AA)
            tiles.append(cv2.resize(img, (int(W * scale), int(H * scale)),
                                    interpolation=cv2.INTER_AREA))
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def _palette(n: int) -> np.ndarray:
    """n distinct-looking colours (n, 3) uint8, the same for the same label everywhere."""
    i = np.arange(n, dtype=np.uint64)
    h = (i * np.uint64(2654435761)) % np.uint64(1 << 24)
    rgb = np.stack([(h >> np.uint64(s)) & np.uint64(255) for s in (0, 8, 16)], axis=1)
    return (64 + rgb.astype(np.float64) * 191 / 255).astype(np.uint8)


def pyramid_figure(pyramid, levels, frames, video=None, clicks=None) -> np.ndarray:
    """A BGR image (uint8): one row per level in ``levels``, one column per frame index in
    ``frames`` (of the pyramid's volume), segments in distinct colours; with ``video``
    (T, H, W) in [0, 1] a first row of the frames themselves; ``clicks`` (K, 3) (x, y, frame)
    in the pyramid's pixels are marked as white rings where their frame is shown."""
    from octojax.segment import labels

    T, H, W = pyramid.shape
    frames = [int(f) for f in frames]
    if any(not 0 <= f < T for f in frames):
        raise InputError(f"`frames` must lie in [0, {T}); got {frames}.")
    rows = []
    video = pyramid.volume if video is None else video
    if video is not None:
        v = (np.clip(np.asarray(video, float)[frames], 0, 1) * 255).astype(np.uint8)
        rows.append(("video", np.concatenate([cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in v],
                                             1)))
    for s in levels:
        lab = labels(pyramid, int(s))
        rows.append((f"level {s}", np.concatenate([_palette(lab.max() + 1)[lab[f]]
                                                   for f in frames], 1)))
    out = []
    for name, img in rows:
        img = np.ascontiguousarray(img)
        for x, y, f in np.asarray(clicks if clicks is not None else [], float).reshape(-1, 3):
            if int(round(f)) in frames:
                cx = int(round(x)) + W * frames.index(int(round(f)))
                cv2.circle(img, (cx, int(round(y))), 4, (255, 255, 255), 1)
        cv2.putText(img, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        out.append(img)
    return np.concatenate(out, 0)
