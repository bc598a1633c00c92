"""Spurious skeletal points for robustness tests of the backbone stage (paper §3.2.2).

Real skeletal points come with clutter: debris in the silhouette (its own small strokes),
short branches off the ridge where the outline is bumpy, and isolated speckles. This adds all
three to (T, H, W) skeletal points and silhouettes, on the host (NumPy/OpenCV).
"""

from __future__ import annotations

import cv2
import numpy as np


def add_clutter(points, masks, rng: np.random.Generator, debris: int = 3, branches: int = 4,
                speckle: float = 0.003, debris_gap: tuple[float, float] = (4.0, 14.0)):
    """Return copies of ``points`` and ``masks`` (T, H, W) bool with clutter added per frame.

    debris : capsules (length 8–24 px, radius 2–4 px) with their axis as skeletal points,
        separated from the silhouette by a gap of ``debris_gap`` px (added to the mask too).
    branches : straight spurs of 3–7 px from ridge points, at 45–90° to the ridge, inside the
        silhouette. speckle : the share of silhouette pixels turned into isolated points.
    """
    points = np.array(points, bool, copy=True)
    masks = np.array(masks, bool, copy=True)
    T, H, W = points.shape
    for f in range(T):
        ridge = np.argwhere(points[f])[:, ::-1]  # (n, 2) x, y
        if len(ridge) < 10:
            continue
        canvas_m = masks[f].astype(np.uint8)
        canvas_p = points[f].astype(np.uint8)
        dist_out = cv2.distanceTransform((~masks[f]).astype(np.uint8), cv2.DIST_L2, 5)
        for _ in range(debris):
            for _attempt in range(50):  # a capsule the right distance outside the silhouette
                c = ridge[rng.integers(len(ridge))] + rng.normal(0, 25, 2)
                x, y = int(round(c[0])), int(round(c[1]))
                if not (0 <= x < W and 0 <= y < H and debris_gap[0] <= dist_out[y, x]):
                    continue
                angle = rng.uniform(0, np.pi)
                d = rng.uniform(4, 12) * np.array([np.cos(angle), np.sin(angle)])
                p0 = tuple(int(v) for v in np.round([x, y] - d))
                p1 = tuple(int(v) for v in np.round([x, y] + d))
                r = int(rng.integers(2, 5))
                blob = np.zeros((H, W), np.uint8)
                cv2.line(blob, p0, p1, 1, 2 * r + 1)
                gap = dist_out[blob > 0]
                if gap.min() >= debris_gap[0] and gap.min() <= debris_gap[1]:
                    canvas_m |= blob
                    cv2.line(canvas_p, p0, p1, 1, 1)
                    break
        for _ in range(branches):
            i = rng.integers(2, len(ridge) - 2)
            # the ridge's local direction: principal axis of the nearest ridge points
            near = ridge[np.argsort(np.linalg.norm(ridge - ridge[i], axis=1))[:6]]
            axis = np.linalg.svd(near - near.mean(0))[2][0]
            direction = np.arctan2(axis[1], axis[0])
            turn = rng.choice([-1, 1]) * rng.uniform(np.pi / 4, np.pi / 2)
            length = rng.uniform(3, 7)
            end = ridge[i] + length * np.array([np.cos(direction + turn),
                                                np.sin(direction + turn)])
            cv2.line(canvas_p, tuple(int(v) for v in ridge[i]),
                     tuple(int(v) for v in np.round(end)), 1, 1)
        inside = np.argwhere(masks[f])
        k = int(speckle * len(inside))
        if k:
            pick = inside[rng.choice(len(inside), k, replace=False)]
            canvas_p[pick[:, 0], pick[:, 1]] = 1
        masks[f] = canvas_m > 0
        points[f] = (canvas_p > 0) & masks[f]
    return points, masks
