"""Pictures of recordings and results (host code: NumPy + OpenCV drawing, no display)."""

from __future__ import annotations

import cv2
import numpy as np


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
