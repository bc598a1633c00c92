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


# --- overlays (issue 9): what the tracker saw and found, frame by frame ----------------------

def overlay_frame(image: np.ndarray, mask: np.ndarray | None, points: np.ndarray,
                  valid: np.ndarray, label: str = "", flagged: str = "") -> np.ndarray:
    """One frame with its silhouette outline (green), its 2D backbone coloured base (blue) →
    tip (red), and flagged points (invalid ones) as red crosses.

    image (H, W) in [0, 1]; mask (H, W) bool or None; points (N, 2) px; valid (N,) bool;
    ``flagged``: the frame's reasons, printed in red when not empty; points farther than the
    image's size outside it are not drawn. Returns (H, W, 3) BGR uint8.
    """
    out = _to_bgr(image)
    if mask is not None and np.any(mask):
        contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, (80, 220, 80), 1, cv2.LINE_AA)
    # points more than the image's size beyond an edge (a wild 1e12 px) are not drawn: OpenCV
    # draws in int32; nearer ones are, so that lines run to the edge
    points = np.array(points, float)
    H, W = out.shape[:2]
    far = (np.abs(points[:, 0] - W / 2) > 1.5 * W) | (np.abs(points[:, 1] - H / 2) > 1.5 * H)
    points[far] = np.nan
    valid = np.asarray(valid, bool) & np.all(np.isfinite(points), axis=-1)
    if valid.sum() >= 2:
        out = draw_backbone(out, points[valid])
    for x, y in points[~valid & np.all(np.isfinite(points), axis=-1)]:
        c = (int(round(x)), int(round(y)))
        cv2.drawMarker(out, c, (0, 0, 255), cv2.MARKER_TILTED_CROSS, 7, 1, cv2.LINE_AA)
    cv2.putText(out, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 255, 255), 1,
                cv2.LINE_AA)
    if flagged:
        cv2.putText(out, flagged[:80], (8, out.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 255), 1, cv2.LINE_AA)
    return out


def side_by_side(videos: list[np.ndarray]) -> np.ndarray:
    """Views next to each other: a list of (T, H, W, 3) → (T, H, ΣW, 3); views of another
    height are scaled to the first's."""
    H = videos[0].shape[1]
    rows = []
    for v in videos:
        if v.shape[1] != H:
            w = int(round(v.shape[2] * H / v.shape[1]))
            v = np.stack([cv2.resize(f, (w, H), interpolation=cv2.INTER_AREA) for f in v])
        rows.append(v)
    return np.concatenate(rows, axis=2)


# --- figures (matplotlib's object API on an Agg canvas: no display, no global state) --------

def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig) -> bytes:
    """A matplotlib figure as PNG bytes."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def figure_rgb(fig) -> np.ndarray:
    """A matplotlib figure rendered to an (h, w, 3) RGB uint8 array."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _equal_box(ax, points: np.ndarray) -> None:
    lo, hi = np.nanmin(points, axis=(0, 1)), np.nanmax(points, axis=(0, 1))
    centre, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-6)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))


def backbones_3d(points: np.ndarray, time: np.ndarray, *, azimuth: float = -60.0,
                 elevation: float = 20.0, unit: str = "mm", truth: np.ndarray | None = None,
                 title: str = "3D backbones over time", size: float = 6.0):
    """The paper's Fig. 10: every frame's 3D backbone in one plot, colour = time, the base
    marked. points (T, N, 3) (NaN where a frame failed; those are left out), time (T,) s,
    ``truth`` (T, M, 3) drawn thin and grey when given. Returns a matplotlib Figure."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    fig = _figure(size, size * 0.85)
    ax = fig.add_subplot(projection="3d")
    norm = Normalize(float(np.min(time)), float(max(np.max(time), np.min(time) + 1e-9)))
    cmap = colormaps["viridis"]
    if truth is not None:
        ax.add_collection3d(Line3DCollection(list(np.asarray(truth, float)), colors="0.6",
                                             lw=0.6))
    shown = np.all(np.isfinite(points), axis=-1)
    drawn = [t for t in range(len(points)) if shown[t].sum() >= 2]
    if drawn:  # one artist for all curves: one per frame took minutes for long recordings
        ax.add_collection3d(Line3DCollection([points[t][shown[t]] for t in drawn], lw=1.6,
                                             colors=cmap(norm(np.asarray(time)[drawn]))))
        ax.scatter(*np.stack([points[t][shown[t]][0] for t in drawn]).T, color="k", s=6)
    if shown.any():
        _equal_box(ax, np.where(shown[..., None], points, np.nan))
    ax.view_init(elev=elevation, azim=azimuth)
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"y ({unit})")
    ax.set_zlabel(f"z ({unit})")
    ax.set_title(title)
    fig.colorbar(ScalarMappable(norm, cmap), ax=ax, shrink=0.6, label="time (s)")
    return fig


def turning_frames(points: np.ndarray, time: np.ndarray, n_frames: int = 36,
                   size: float = 4.5) -> list[np.ndarray]:
    """The 3D figure seen from ``n_frames`` azimuths round a full turn: a list of (h, w, 3)
    RGB uint8 images, for a GIF or a video."""
    fig = backbones_3d(points, time, size=size)
    ax = fig.axes[0]
    frames = []
    for k in range(n_frames):
        ax.view_init(elev=20.0, azim=-60.0 + 360.0 * k / n_frames)
        frames.append(figure_rgb(fig))
    return frames


def kinematics_figure(kin, time: np.ndarray):
    """Kinematics (:func:`octojax.analysis.kinematics`) as pictures: curvature κ(s, t) and
    torsion τ(s, t) heat maps (s along the arm, t down), and over time the bend point's
    position and speed, the tip speed and the arm length. Returns a matplotlib Figure."""
    fig = _figure(11, 7)
    grid = fig.add_gridspec(2, 4)
    s = np.asarray(kin.s)
    smax = float(np.nanmax(s)) if np.isfinite(s).any() else 1.0
    t0, t1 = float(time[0]), float(time[-1]) if len(time) > 1 else float(time[0]) + 1
    for k, (name, field, cmap) in enumerate((("curvature κ (1/mm)", kin.curvature, "magma"),
                                             ("torsion τ (1/mm)", kin.torsion, "coolwarm"))):
        ax = fig.add_subplot(grid[0, 2 * k:2 * k + 2])
        img = _on_common_s(s, np.asarray(field), smax)
        finite = img[np.isfinite(img)]
        lim = float(np.percentile(np.abs(finite), 98)) if finite.size else 1.0
        vmin = -lim if cmap == "coolwarm" else 0.0
        im = ax.imshow(img, aspect="auto", origin="upper", cmap=cmap, vmin=vmin, vmax=lim,
                       extent=(0, smax, t1, t0), interpolation="nearest")
        if k == 0:
            ax.plot(np.asarray(kin.bend_s), time, "c.-", ms=3, lw=0.8, label="bend point")
            ax.legend(loc="lower right", fontsize=7)
        ax.set_xlabel("arc length s from the base (mm)")
        ax.set_ylabel("time (s)")
        ax.set_title(name)
        fig.colorbar(im, ax=ax)
    panels = (("bend point s_b (mm)", kin.bend_s), ("bend speed (mm/s)", kin.bend_speed),
              ("tip speed (mm/s)", kin.tip_speed), ("arm length (mm)", kin.length))
    for k, (name, y) in enumerate(panels):
        ax = fig.add_subplot(grid[1, k])
        ax.plot(time, np.asarray(y), ".-", lw=1)
        ax.set_xlabel("time (s)")
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
    return fig


def _on_common_s(s: np.ndarray, field: np.ndarray, smax: float, n: int = 200) -> np.ndarray:
    """Resample per-frame profiles field (T, N) at arc lengths s (T, N) onto one grid of n
    arc lengths in [0, smax] (NaN past a frame's tip) for a heat map."""
    grid = np.linspace(0.0, smax, n)
    out = np.full((len(s), n), np.nan)
    for t in range(len(s)):
        ok = np.isfinite(s[t]) & np.isfinite(field[t])
        if ok.sum() >= 2:
            inside = (grid >= s[t][ok][0]) & (grid <= s[t][ok][-1])
            out[t, inside] = np.interp(grid[inside], s[t][ok], field[t][ok])
    return out


def quality_figure(time: np.ndarray, reprojection_error: np.ndarray, valid3d: np.ndarray,
                   valid2d: np.ndarray, names: tuple[str, ...]):
    """Per-frame quality: the median reprojection error (px) of the 3D backbone, and the share
    of valid points in 3D and in each view's 2D backbone; failed frames marked. Returns a
    matplotlib Figure."""
    fig = _figure(10, 3.2)
    ax1, ax2 = fig.subplots(1, 2)
    err = np.where(valid3d, reprojection_error, np.nan)
    has = np.isfinite(err).any(axis=1)
    med = np.full(len(time), np.nan)
    med[has] = np.nanmedian(err[has], axis=1)
    ax1.plot(time, med, "k.-", lw=1)
    failed = ~np.any(valid3d, axis=1)
    if failed.any():  # one artist for all failed frames
        ax1.vlines(time[failed], 0, 1, transform=ax1.get_xaxis_transform(), color="r",
                   alpha=0.3)
    ax1.set_xlabel("time (s)")
    ax1.set_title("median reprojection error (px); red: no 3D backbone", fontsize=10)
    ax1.grid(alpha=0.3)
    ax2.plot(time, 100 * valid3d.mean(axis=1), "k.-", lw=1.5, label="3D")
    for v, name in enumerate(names):
        ax2.plot(time, 100 * valid2d[v].mean(axis=1), ".-", lw=1, label=name)
    ax2.set_ylim(-5, 105)
    ax2.set_xlabel("time (s)")
    ax2.set_title("valid points (%)", fontsize=10)
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    return fig
