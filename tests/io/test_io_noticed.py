"""Defects noticed in reviews of octojax.io: odd-sized colour videos, EXIF orientation, the
shared frame reading, camera names in figures, wild 2D points in the overlays."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

from octojax import viz
from octojax.errors import InputError
from octojax.io import read_video, video_info, write_image_folder, write_video
from octojax.io.masks import read_masks
from octojax.io.report import write_report
from octojax.io.results import write_result
from octojax.io.video import colour_video_writer, iter_frames
from octojax.pipeline import Result

N = 20


def _result(out, names, T, H=48, W=64, points2d=None, valid2d=None):
    """A result folder of len(names) views × T frames: a straight arm, its silhouette a bar
    across the middle of every view (as in test_report_edge.py)."""
    V = len(names)
    u = np.linspace(0.0, 1.0, N)
    points3d = np.stack([np.stack([60 * u, 10 * u + t, 5 * np.sin(3 * u)], 1)
                         for t in range(T)])
    if points2d is None:
        points2d = np.zeros((V, T, N, 2))
        points2d[..., 0], points2d[..., 1] = 8 + (W - 16) * u, H / 2
    masks = np.zeros((V, T, H, W), bool)
    masks[:, :, H // 2 - 3:H // 2 + 3, 8:W - 8] = True
    valid3d = np.ones((T, N), bool)
    result = Result(points3d=points3d, valid3d=valid3d,
                    reprojection_error=np.full((T, N), 0.3), time=np.arange(T) / 10.0,
                    frame=np.arange(T), points2d=points2d,
                    valid2d=np.ones((V, T, N), bool) if valid2d is None else valid2d,
                    masks=masks, flags2d=np.zeros((V, T), np.int32),
                    flags3d=np.zeros(T, np.int32), reasons=[[] for _ in range(T)],
                    names=tuple(names))
    write_result(result, out, {"videos": [], "frames": None})
    return out


def test_colour_video_of_odd_size_keeps_every_pixel(tmp_path):
    """Defect: MPEG-4 needs even sizes, and OpenCV's writer silently cropped an odd frame's
    last row and column (a 41×31 overlay came back 40×30, its right and bottom edge lost).
    The frame is padded instead, by repeating its last row and column."""
    H, W = 31, 41
    frame = np.zeros((H, W, 3), np.uint8)
    frame[:, -1] = 255  # the last column
    frame[-1, :] = 255  # the last row
    path = tmp_path / "odd.mp4"
    with colour_video_writer(path, 10.0) as write:
        write(frame)
        write(frame)
        with pytest.raises(InputError, match="frame of"):
            write(frame[:-2])  # the size is still the first frame's
    cap = cv2.VideoCapture(str(path))
    ok, back = cap.read()
    cap.release()
    assert ok and back.shape == (H + 1, W + 1, 3)
    gray = back.mean(axis=-1)
    assert gray[:H - 1, W - 1].mean() > 200 and gray[H - 1, :W - 1].mean() > 200  # kept
    assert gray[:H - 1, W].mean() > 200 and gray[H, :W - 1].mean() > 200  # repeated
    assert gray[:H - 2, :W - 2].mean() < 20


def _with_orientation(path, pixels: np.ndarray, orientation: int) -> None:
    img = Image.fromarray(pixels)
    exif = img.getexif()
    exif[0x0112] = orientation  # EXIF Orientation
    img.save(path, exif=exif, **({"quality": 95} if path.suffix == ".jpg" else {}))


def test_exif_orientation_is_the_same_for_frames_and_masks(tmp_path):
    """Defect: masks were read turned upright by their EXIF orientation (OpenCV's default),
    video frames from a folder of images (phone JPEGs) as stored: a portrait camera's frames
    came out 24×32 and its masks 32×24. Both now follow the tag, as image viewers do."""
    raw = np.zeros((24, 32), np.uint8)  # as stored: 32 wide, 24 high
    raw[:8, :8] = 255  # a bright block at the stored top-left
    upright = np.rot90(raw, k=-1)  # orientation 6: turn 90° clockwise to display
    (tmp_path / "frames").mkdir()
    (tmp_path / "masks").mkdir()
    for k in range(2):
        _with_orientation(tmp_path / "frames" / f"img{k}.jpg", raw, 6)
        _with_orientation(tmp_path / "masks" / f"img{k}.png", raw, 6)
    frames = read_video(tmp_path / "frames")
    masks = read_masks(tmp_path / "masks")
    assert masks.shape == frames.shape == (2, 32, 24)
    np.testing.assert_array_equal(masks[0], upright > 0)
    np.testing.assert_array_equal(frames[0] > 0.5, upright > 0)
    assert video_info(tmp_path / "frames")[:3] == (2, 24, 32)
    np.testing.assert_array_equal(next(iter_frames(tmp_path / "frames", [1])), frames[1])


def test_iter_frames_reads_as_read_video(tmp_path):
    """Refactor guard: iter_frames and read_video share their frame reading (they held two
    copies of it); the frames they give, and their errors, stay those of read_video."""
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, (7, 16, 24), dtype=np.uint8)
    video = write_video(tmp_path / "v.avi", data, 10.0)
    folder = write_image_folder(tmp_path / "f", data)
    wanted = [0, 2, 3, 6]
    for path in (video, folder):
        full = read_video(path)
        np.testing.assert_array_equal(full, data / np.float32(255.0))
        np.testing.assert_array_equal(np.stack(list(iter_frames(path, wanted))), full[wanted])
        np.testing.assert_array_equal(read_video(path, (2, 5)), full[2:5])
    with pytest.raises(InputError, match="no frame 7"):
        list(iter_frames(folder, [1, 7]))
    with pytest.raises(InputError, match=r"v\.avi: frame 7 could not be decoded"):
        list(iter_frames(video, [1, 7]))


def test_dollar_in_camera_names_is_not_maths_text(tmp_path, monkeypatch):
    """Defect: camera names went into the quality figure's legend as matplotlib text, where
    two `$` start maths: "a$^$" raised a ParseException (no report at all), "$x$" drew an
    italic x. They are escaped now and drawn as written."""
    names = ("a$^$", "$x$", "cam$1")
    figures = []

    def quality_figure(*args, **kwargs):
        figures.append(real(*args, **kwargs))
        return figures[-1]

    real = viz.quality_figure
    monkeypatch.setattr(viz, "quality_figure", quality_figure)
    out = _result(tmp_path / "r", names, T=3)
    write_report(out, overlays=False, turn_frames=2)
    texts = figures[0].axes[1].get_legend().get_texts()
    drawn = [t._preprocess_math(t.get_text()) for t in texts]  # what matplotlib renders
    assert drawn == [("3D", False)] + [(name, False) for name in names]


def test_overlay_of_wild_2d_points_does_not_crash(tmp_path):
    """Defect: a wild 2D point (1e12 px, a valid one in the backbone or an invalid one drawn
    as a cross) crashed the report: OpenCV's drawing takes int32 coordinates. Points far
    outside the image are not drawn; the rest of the overlay is."""
    V, T, H, W = 1, 2, 48, 64
    u = np.linspace(0.0, 1.0, N)
    points2d = np.zeros((V, T, N, 2))
    points2d[..., 0], points2d[..., 1] = 8 + (W - 16) * u, H / 2
    points2d[0, :, 5] = 1e12
    points2d[0, :, 6] = (-3e9, 2e30)
    valid2d = np.ones((V, T, N), bool)
    valid2d[0, 1, 5:7] = False  # frame 1: the wild points are the invalid ones (crosses)
    out = _result(tmp_path / "r", ("cam0",), T, H, W, points2d, valid2d)
    files = write_report(out, turn_frames=2)
    cap = cv2.VideoCapture(str(files["overlay_cam0"]))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    cap.release()
    assert len(frames) == T
    for f in frames:  # the backbone still drawn: blue at its base, red at its tip
        base, tip = f[H // 2 - 1:H // 2 + 2, 8:14], f[H // 2 - 1:H // 2 + 2, W - 14:W - 8]
        assert base[..., 0].mean() > base[..., 2].mean() + 40
        assert tip[..., 2].mean() > tip[..., 0].mean() + 40


_ASCII_LOCALE_SCRIPT = r"""
import locale, sys
from pathlib import Path
sys.path.insert(0, sys.argv[2])
from test_io_noticed import _result
from octojax.batch import BatchRecord, _write_summary
from octojax.io.report import write_report
from octojax.io.results import read_run

print(locale.getpreferredencoding(False))
out = _result(Path(sys.argv[1]) / "result", ["kamera_\u00fc", "cam_\u00df"], 3)
assert read_run(out)["cameras"] == ["kamera_\u00fc", "cam_\u00df"]
write_report(out, overlays=False, turn_frames=4, sheet_frames=1)
_write_summary(Path(sys.argv[1]) / "summary.csv",
               [BatchRecord("rec", Path("rec/config.toml"), "failed", error="kamera_\u00fc: x")])
"""


def test_text_files_are_utf8_whatever_the_locale(tmp_path):
    """Defect: run.json, the CSV tables and the batch summary were written in the locale's
    encoding: under an ASCII locale (LC_ALL=C without Python's UTF-8 mode, as on some cluster
    nodes) a camera named "kamera_ü" raised UnicodeEncodeError, and on Windows (cp1252) the
    files were not the UTF-8 that the readers expect. Every text file is UTF-8 now."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if not k.startswith(("LC_", "LANG"))}
    env.update(LC_ALL="C", PYTHONUTF8="0", PYTHONIOENCODING="utf-8")
    run = subprocess.run([sys.executable, "-c", _ASCII_LOCALE_SCRIPT, str(tmp_path),
                          str(Path(__file__).parent)], env=env, capture_output=True, text=True,
                         encoding="utf-8", timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split()[0].lower() in ("ansi_x3.4-1968", "ascii", "us-ascii"), run.stdout
    assert "kamera_ü: x" in (tmp_path / "summary.csv").read_text(encoding="utf-8")
    assert "kamera_ü" in (tmp_path / "result" / "report.html").read_text(encoding="utf-8")
