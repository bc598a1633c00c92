"""Edge cases of the report: odd camera names, frame ranges, long recordings."""

from __future__ import annotations

import html
import re
import tracemalloc
from urllib.parse import unquote, urlsplit

import cv2
import numpy as np
import pytest

from octojax.io import write_video
from octojax.io.report import write_report
from octojax.io.results import write_result
from octojax.pipeline import Result
from octojax.viz import backbones_3d, figure_png, quality_figure

N = 20


def _result(out, names, T, H=48, W=64, start=0, config=None, failed=()):
    """A result folder of len(names) views × T frames (frame indices start, start + 1, …):
    a straight arm, its silhouette a bar across the middle of every view."""
    V = len(names)
    u = np.linspace(0.0, 1.0, N)
    points3d = np.stack([np.stack([60 * u, 10 * u + t, 5 * np.sin(3 * u)], 1)
                         for t in range(T)])
    valid3d = np.ones((T, N), bool)
    valid3d[list(failed)] = False
    points3d[list(failed)] = np.nan
    points2d = np.zeros((V, T, N, 2))
    points2d[..., 0], points2d[..., 1] = 8 + (W - 16) * u, H / 2
    masks = np.zeros((V, T, H, W), bool)
    masks[:, :, H // 2 - 3:H // 2 + 3, 8:W - 8] = True
    result = Result(points3d=points3d, valid3d=valid3d,
                    reprojection_error=np.where(valid3d, 0.3, np.nan),
                    time=(start + np.arange(T)) / 10.0, frame=start + np.arange(T),
                    points2d=points2d, valid2d=np.ones((V, T, N), bool), masks=masks,
                    flags2d=np.zeros((V, T), np.int32), flags3d=np.zeros(T, np.int32),
                    reasons=[[] for _ in range(T)], names=tuple(names))
    write_result(result, out, config or {"videos": [], "frames": None})
    return out


def test_file_links_survive_odd_camera_names(tmp_path):
    """A camera named "cam#1" writes overlay_cam#1.mp4: its link must not end at the '#'."""
    out = _result(tmp_path / "r", ("cam#1", "a b?", "50%", "<é&'>"), T=2)
    write_report(out, turn_frames=2)
    page = (out / "report.html").read_text(encoding="utf-8")
    files = page.split("<h2>Files</h2>")[1]
    hrefs = [html.unescape(h) for h in re.findall(r'href="([^"]*)"', files)]
    assert len(hrefs) == len([p for p in out.iterdir() if p.is_file()])
    for href in hrefs:
        assert (out / unquote(urlsplit(href).path)).is_file(), href


def test_figures_of_a_long_recording_stay_small():
    """Every frame's backbone in one 3D figure: one artist for all curves, not one per frame
    (3000 frames took 42 s to draw, and 18 s for each of the turning GIF's 36 views)."""
    T = 400
    u = np.linspace(0.0, 1.0, N)
    points = np.stack([np.stack([60 * u, 10 * u, 5 * np.sin(3 * u + t / 50)], 1)
                       for t in range(T)])
    points[::7] = np.nan  # failed frames are left out
    time = np.arange(T) / 30.0
    fig = backbones_3d(points, time, truth=points[:, ::2] + 1.0)
    figure_png(fig)
    ax = fig.axes[0]
    assert len(ax.lines) + len(ax.collections) <= 4
    truth, curves = (c for c in ax.collections if hasattr(c, "get_segments"))
    assert len(truth.get_segments()) == T
    assert len(curves.get_segments()) == T - len(range(0, T, 7))
    ok = np.isfinite(points).all(-1)
    fig = quality_figure(time, np.where(ok, 0.3, np.nan), ok, ok[None], ("cam0",))
    assert len(fig.axes[0].lines) + len(fig.axes[0].collections) <= 3  # failed frames marked


def _videos(out, V, n, H, W):
    """Videos of n frames whose frame k is uniformly grey at level 4 k (of 255)."""
    levels = ((4 * np.arange(n)) % 256).astype(np.uint8)
    frames = np.broadcast_to(levels[:, None, None], (n, H, W))
    return [str(write_video(out / "videos" / f"cam{v}.avi", frames, 10.0)) for v in range(V)]


def _read_mp4(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    return np.stack(frames)


def test_overlays_of_a_frame_range_show_its_frames(tmp_path):
    """recording.frames = [5, 9): overlay t is video frame 5 + t, in every view's video."""
    out = tmp_path / "r"
    paths = _videos(out, 2, 12, 48, 64)
    _result(out, ("cam0", "cam1"), T=4, start=5, config={"videos": paths, "frames": [5, 9]})
    write_report(out, turn_frames=2)
    for name in ("cam0", "cam1"):
        frames = _read_mp4(out / f"overlay_{name}.mp4")
        assert len(frames) == 4
        level = frames[:, 30:44, 2:6].mean(axis=(1, 2, 3))  # background, below the text
        assert np.allclose(level, 4 * (5 + np.arange(4)), atol=3), level
    assert "video frames not available" not in (out / "report.html").read_text()


@pytest.mark.parametrize("overlays", [True, False])
def test_report_reads_the_videos_frame_by_frame(tmp_path, overlays):
    """A long recording's frames never sit in memory at once while the overlays are drawn
    (as float32 they are four times the silhouettes), nor to draw the page's few frames."""
    V, T, H, W = 2, 240, 96, 128
    out = tmp_path / "r"
    paths = _videos(out, V, T, H, W)
    _result(out, ("cam0", "cam1"), T=T, H=H, W=W, config={"videos": paths, "frames": None})
    peaks = {}

    def progress(stage, done, total):  # step 0 → 1: the overlays (the videos read)
        now, peak = tracemalloc.get_traced_memory()
        peaks[done] = peak - peaks.get("base", now)  # what the step added at its most
        peaks["base"] = now
        tracemalloc.reset_peak()

    tracemalloc.start()
    try:
        write_report(out, overlays=overlays, turn_frames=2, progress=progress)
    finally:
        tracemalloc.stop()
    assert "video frames not available" not in (out / "report.html").read_text()
    assert peaks[1] < 0.25 * V * T * H * W * 4, peaks[1] / 2**20


def test_undefined_accuracy_reads_as_a_dash_from_null_or_nan():
    """evaluation.json holds null where a figure is undefined (every frame failed): the
    tables show "-", as for NaN in memory, instead of failing to format it."""
    import json

    from octojax.io.arrays import json_text
    from octojax.metrics import accuracy_tables

    undefined = {"median": float("nan"), "p95": float("nan"), "median_percent": float("nan"),
                 "p95_percent": float("nan")}
    report = {k: dict(undefined) for k in ("backbone3d", "tip", "base", "length")}
    report |= {"backbone2d": [{"median": 1.5, "p95": float("nan")}], "iou": [float("nan")]}
    for r in (report, json.loads(json_text(report))):
        rows3d, rows2d = accuracy_tables(r, ["cam0"])
        assert all(cell == "-" for row in rows3d for cell in row[1:])
        assert rows2d == [("cam0", "1.50", "-", "-")]
