"""Readers and writers on inputs researchers really give: unpadded frame names, odd frame
sizes, containers that under-report their length, 16-bit and float images, TIFF stacks,
re-used output folders, points files with a preamble, probability masks."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.io import read_video, video_info, write_image_folder, write_npz, write_video
from octojax.io.masks import read_masks
from octojax.io.points import read_points_csv


def _ramp(t: int, h: int = 4, w: int = 6) -> np.ndarray:
    """(t, h, w) uint8 frames whose value is 20 × their index."""
    return np.broadcast_to((np.arange(t) * 20).astype(np.uint8)[:, None, None], (t, h, w)).copy()


def test_unpadded_frame_numbers_read_in_numeric_order(tmp_path):
    """img2.png comes before img10.png (camera software that does not zero-pad)."""
    frames = _ramp(12)
    (tmp_path / "v").mkdir()
    (tmp_path / "m").mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / "v" / f"img{i}.png"), f)
        mask = np.zeros_like(f)
        mask[0, :i % 6] = 255  # mask i marks i % 6 pixels of row 0
        cv2.imwrite(str(tmp_path / "m" / f"mask_{i}.png"), mask)
    got = read_video(tmp_path / "v")
    np.testing.assert_array_equal(np.round(got[:, 0, 0] * 255), frames[:, 0, 0])
    np.testing.assert_array_equal(read_video(tmp_path / "v", (9, 11)), got[9:11])
    masks = read_masks(tmp_path / "m")
    assert masks[:, 0].sum(axis=1).tolist() == [i % 6 for i in range(12)]
    assert read_masks(tmp_path / "m", (10, 12))[:, 0].sum(axis=1).tolist() == [4, 5]


@pytest.mark.parametrize("shape", [(3, 5, 7), (3, 4, 7), (3, 5, 6)])
def test_write_video_refuses_odd_sizes_it_would_crop(tmp_path, shape):
    """OpenCV's FFmpeg writer drops the last column/row of odd-sized frames."""
    path = tmp_path / "odd.avi"
    with pytest.raises(InputError, match=r"odd\.avi.*even"):
        write_video(path, np.zeros(shape, np.uint8), fps=10)
    assert not path.exists()


def test_write_video_takes_numpy_fps(tmp_path):
    path = write_video(tmp_path / "a.avi", _ramp(2), fps=np.float32(30.0))
    assert video_info(path)[3] == pytest.approx(30.0)
    path = write_video(tmp_path / "b.avi", _ramp(2), fps=np.int64(25))
    assert video_info(path)[3] == pytest.approx(25.0)
    with pytest.raises(InputError, match="fps"):
        write_video(tmp_path / "c.avi", _ramp(2), fps=np.float64("nan"))


def _set_avi_length(data: bytes, n: int) -> bytes:
    """An FFV1 .avi whose headers (avih dwTotalFrames, strh dwLength) say ``n`` frames, as
    an OpenDML file over 1 GB does for its first RIFF chunk only."""
    b = bytearray(data)
    struct.pack_into("<I", b, b.find(b"avih") + 8 + 16, n)
    struct.pack_into("<I", b, b.find(b"strh") + 8 + 32, n)
    return bytes(b)


def test_video_longer_than_its_header_says_is_read_whole(tmp_path):
    frames = _ramp(5)
    full = write_video(tmp_path / "full.avi", frames, fps=10).read_bytes()
    path = tmp_path / "short_header.avi"
    path.write_bytes(_set_avi_length(full, 3))
    assert video_info(path)[0] == 3  # what the container says
    got = read_video(path)
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), frames)
    path.write_bytes(_set_avi_length(full, 8))  # says more than it holds: damaged
    with pytest.raises(InputError, match=r"short_header\.avi.*frame 5.*8 frames"):
        read_video(path)


def test_sixteen_bit_label_masks_are_not_lost(tmp_path):
    """A uint16 label image (object = 1) is nonzero inside; 8-bit conversion made it 0."""
    label = np.zeros((4, 6), np.uint16)
    label[1:3, 2:4] = 1
    cv2.imwrite(str(tmp_path / "m0.png"), label)
    masks = read_masks(tmp_path)
    np.testing.assert_array_equal(masks[0], label > 0)


def test_float_images_beyond_one_are_refused(tmp_path):
    """A float TIFF of raw counts would be clipped to white; [0, 1] floats are read as they
    are."""
    cv2.imwrite(str(tmp_path / "a.tif"), np.linspace(0, 0.5, 24, dtype=np.float32).reshape(4, 6))
    np.testing.assert_allclose(read_video(tmp_path)[0].ravel(), np.linspace(0, 0.5, 24))
    cv2.imwrite(str(tmp_path / "b.tif"), np.linspace(0, 255, 24, dtype=np.float32).reshape(4, 6))
    with pytest.raises(InputError, match=r"b\.tif.*255.*\[0, 1\]"):
        read_video(tmp_path)


@pytest.mark.parametrize("where", ["file", "folder"])
def test_multipage_tiff_is_refused_not_read_as_one_frame(tmp_path, where):
    pages = list(_ramp(4))
    path = tmp_path / "stack.tif"
    assert cv2.imwritemulti(str(path), pages)
    arg = path if where == "file" else tmp_path
    with pytest.raises(InputError, match=r"stack\.tif.*4 pages.*image sequence"):
        read_video(arg)
    if where == "file":
        with pytest.raises(InputError, match=r"stack\.tif"):
            video_info(arg)


def test_image_file_given_as_a_video_is_refused(tmp_path):
    """FFmpeg opens a lone image as a 1-frame video at an invented 25 fps."""
    path = tmp_path / "frame0000.png"
    cv2.imwrite(str(path), _ramp(1)[0])
    with pytest.raises(InputError, match=r"frame0000\.png.*image.*folder"):
        read_video(path)
    with pytest.raises(InputError, match=r"frame0000\.png.*image.*folder"):
        video_info(path)


def test_image_folder_rewrite_leaves_no_stale_frames(tmp_path):
    write_image_folder(tmp_path / "cam0", _ramp(5))
    (tmp_path / "cam0" / "notes.txt").write_text("kept")
    write_image_folder(tmp_path / "cam0", _ramp(3)[::-1])
    got = read_video(tmp_path / "cam0")
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), _ramp(3)[::-1])
    assert (tmp_path / "cam0" / "notes.txt").is_file()


def test_write_video_interrupted_leaves_no_file(tmp_path, monkeypatch):
    """A video cut short by Ctrl-C is a valid, shorter .avi that looks complete."""
    real = cv2.VideoWriter

    class Interrupted:
        def __init__(self, *a, **k):
            self.w, self.n = real(*a, **k), 0

        def isOpened(self):
            return self.w.isOpened()

        def write(self, frame):
            self.n += 1
            if self.n == 3:
                raise KeyboardInterrupt
            self.w.write(frame)

        def release(self):
            self.w.release()

    monkeypatch.setattr(cv2, "VideoWriter", Interrupted)
    path = tmp_path / "clip.avi"
    with pytest.raises(KeyboardInterrupt):
        write_video(path, _ramp(5), fps=10)
    assert not path.exists()


def test_points_csv_header_after_comment_lines(tmp_path):
    path = tmp_path / "world.csv"
    path.write_text("# calibration object, mm\n# measured 2024-05-01\nx,y,z\n1,2,3\n4,5,6\n")
    np.testing.assert_array_equal(read_points_csv(path, 3), [[1, 2, 3], [4, 5, 6]])
    path.write_text("# mm\nx,y,z\nX,Y,Z\n1,2,3\n")  # one header only
    with pytest.raises(InputError, match=r"world\.csv, line 3"):
        read_points_csv(path, 3)


@pytest.mark.parametrize("missing", ["NA", "N/A", "#N/A", "nan", ""])
def test_points_csv_missing_points_as_r_and_excel_write_them(tmp_path, missing):
    # R writes NA, Excel #N/A: a first row of them was taken as a header (and #N/A rows as
    # comments), shifting every later point against the other cameras' rows
    path = tmp_path / "cam0.csv"
    path.write_text(f"{missing},{missing}\n1,2\n{missing},{missing}\n3,4\n")
    np.testing.assert_array_equal(read_points_csv(path, 2),
                                  [[np.nan, np.nan], [1, 2], [np.nan, np.nan], [3, 4]])


def test_probability_masks_are_refused(tmp_path):
    """Soft masks (a network's probabilities) would be 'inside' wherever nonzero."""
    prob = np.full((2, 4, 6), 0.01)
    prob[:, 1:3, 2:4] = 0.97
    write_npz(tmp_path / "p.npz", masks=prob)
    with pytest.raises(InputError, match=r"p\.npz.*0 and 1.*> 0\.5"):
        read_masks(tmp_path / "p.npz")
    write_npz(tmp_path / "b.npz", masks=(prob > 0.5).astype(np.float32))  # 0/1 floats are fine
    np.testing.assert_array_equal(read_masks(tmp_path / "b.npz"), prob > 0.5)


def test_a_raw_stream_has_no_frame_rate(tmp_path):
    """A raw MJPEG / H.264 stream (a Raspberry Pi camera's .h264) has no container: FFmpeg
    reported 25 fps for one recorded at 10, which the pipeline took as the rate (every speed
    2.5× off), and a frame count of about -1.9e14. Now the rate is unknown (the config must
    give recording.fps) and the count 0; the frames still read."""
    path = tmp_path / "cam0.mjpeg"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    assert video_info(path) == (0, 64, 48, None)
    assert read_video(path).shape == (5, 48, 64)


def test_a_stray_image_beside_numbered_frames_is_refused(tmp_path):
    """A frame folder of numbered images and one more of the same size (a background picture,
    a snapshot) read the stray one as a frame, shifting every later frame against the other
    cameras'. Now it is named; folders of unnumbered images (a.png, b.png) still read."""
    from octojax.io.masks import read_masks

    write_image_folder(tmp_path / "f", _ramp(3))
    cv2.imwrite(str(tmp_path / "f" / "background.png"), _ramp(1)[0])
    for read in (read_video, read_masks, video_info):
        with pytest.raises(InputError, match=r"3 like frame0000\.png; 1 like background\.png"):
            read(tmp_path / "f")
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), _ramp(1)[0])
    assert read_video(tmp_path).shape[0] == 2
