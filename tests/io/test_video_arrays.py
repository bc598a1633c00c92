"""Videos, image folders and .npz archives: exact round trips, determinism, error messages."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.io import (
    read_npz,
    read_video,
    video_info,
    write_image_folder,
    write_npz,
    write_video,
)

T, H, W = 5, 48, 64


@pytest.fixture
def frames_u8() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(T, H, W), dtype=np.uint8)


# ---------------------------------------------------------------- video files


def test_video_round_trip_uint8_exact(tmp_path, frames_u8):
    path = write_video(tmp_path / "sub" / "clip.avi", frames_u8, fps=30)
    assert path == tmp_path / "sub" / "clip.avi" and path.is_file()
    got = read_video(path)
    assert got.dtype == np.float32 and got.shape == (T, H, W)
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), frames_u8)
    np.testing.assert_array_equal(got, frames_u8.astype(np.float32) / np.float32(255))


def test_video_round_trip_float_quantised(tmp_path):
    rng = np.random.default_rng(1)
    f = rng.uniform(-0.2, 1.2, size=(T, H, W))  # out-of-range values are clipped
    got = read_video(write_video(tmp_path / "f.avi", f, fps=25.0))
    expected = np.round(np.clip(f, 0, 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), expected)
    assert got.min() >= 0.0 and got.max() <= 1.0


def test_video_writes_are_byte_identical(tmp_path, frames_u8):
    a = write_video(tmp_path / "a.avi", frames_u8, fps=30)
    b = write_video(tmp_path / "b.avi", frames_u8, fps=30)
    assert a.read_bytes() == b.read_bytes()


def test_video_frame_range_and_info(tmp_path, frames_u8):
    path = write_video(tmp_path / "clip.avi", frames_u8, fps=30)
    got = read_video(path, frames=(1, 3))
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), frames_u8[1:3])
    n, w, h, fps = video_info(path)
    assert (n, w, h) == (T, W, H)
    assert fps == pytest.approx(30.0)


# ---------------------------------------------------------------- image folders


def test_image_folder_round_trip_and_slicing(tmp_path, frames_u8):
    folder = write_image_folder(tmp_path / "imgs", frames_u8)
    names = sorted(p.name for p in folder.iterdir())
    assert names == [f"frame{i:04d}.png" for i in range(T)]
    got = read_video(folder)
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), frames_u8)
    part = read_video(folder, frames=(1, 3))
    np.testing.assert_array_equal(part, got[1:3])
    assert video_info(folder) == (T, W, H, None)


def test_image_folder_colour_is_converted_to_gray(tmp_path):
    rng = np.random.default_rng(2)
    bgr = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), bgr)
    got = read_video(tmp_path)
    expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255
    np.testing.assert_array_equal(got, expected[None])


def test_image_folder_custom_prefix(tmp_path, frames_u8):
    folder = write_image_folder(tmp_path, frames_u8[:2], prefix="cam0_")
    assert sorted(p.name for p in folder.iterdir()) == ["cam0_0000.png", "cam0_0001.png"]


# ---------------------------------------------------------------- video errors


def test_missing_path(tmp_path):
    with pytest.raises(InputError, match="nope.avi"):
        read_video(tmp_path / "nope.avi")
    with pytest.raises(InputError, match="nope.avi"):
        video_info(tmp_path / "nope.avi")


def test_unreadable_video(tmp_path):
    bad = tmp_path / "junk.avi"
    bad.write_bytes(b"not a video at all" * 10)
    with pytest.raises(InputError, match="junk.avi"):
        read_video(bad)


def test_truncated_video(tmp_path, frames_u8):
    data = write_video(tmp_path / "full.avi", frames_u8, fps=30).read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(InputError, match=r"cut\.avi.*frame \d+ could not be decoded"):
        read_video(cut)


def test_bad_suffix_and_bad_frames(tmp_path, frames_u8):
    with pytest.raises(InputError, match=r"clip\.mp4.*\.avi"):
        write_video(tmp_path / "clip.mp4", frames_u8, fps=30)
    with pytest.raises(InputError, match="T, H, W"):
        write_video(tmp_path / "clip.avi", frames_u8[0], fps=30)
    with pytest.raises(InputError, match="dtype"):
        write_video(tmp_path / "clip.avi", frames_u8.astype(np.int32), fps=30)
    with pytest.raises(InputError, match="fps"):
        write_video(tmp_path / "clip.avi", frames_u8, fps=0)


@pytest.mark.parametrize("rng_", [(3, 7), (-1, 2), (2, 2), (4, 2)])
def test_out_of_range_frames(tmp_path, frames_u8, rng_):
    path = write_video(tmp_path / "clip.avi", frames_u8, fps=30)
    with pytest.raises(InputError, match=rf"clip\.avi.*{T} frame"):
        read_video(path, frames=rng_)
    folder = write_image_folder(tmp_path / "imgs", frames_u8)
    with pytest.raises(InputError, match=rf"imgs.*{T} frame"):
        read_video(folder, frames=rng_)


def test_mixed_image_sizes(tmp_path, frames_u8):
    write_image_folder(tmp_path, frames_u8[:2])
    cv2.imwrite(str(tmp_path / "frame0002.png"), np.zeros((H + 1, W), np.uint8))
    with pytest.raises(InputError, match=r"frame0002\.png.*same size"):
        read_video(tmp_path)


def test_undecodable_image_in_folder(tmp_path, frames_u8):
    write_image_folder(tmp_path, frames_u8[:2])
    (tmp_path / "frame0002.png").write_bytes(b"garbage")
    with pytest.raises(InputError, match=r"frame0002\.png"):
        read_video(tmp_path)


# ---------------------------------------------------------------- npz


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {
        "points": rng.normal(size=(10, 3)),
        "mask": rng.uniform(size=(7,)) > 0.5,
        "ids": np.arange(12, dtype=np.int64).reshape(3, 4),
        "img": rng.integers(0, 256, size=(4, 5), dtype=np.uint8),
        "half": np.linspace(0, 1, 6, dtype=np.float32),
        "scalar": np.array(2.5),
    }


def test_npz_round_trip_and_np_load(tmp_path):
    arrays = _arrays()
    path = write_npz(tmp_path / "d" / "out.npz", **arrays)
    got = read_npz(path, required=("points", "mask"))
    assert list(got) == sorted(arrays)
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape
        np.testing.assert_array_equal(got[k], v)
    with np.load(path, allow_pickle=False) as z:
        assert sorted(z.files) == sorted(arrays)
        np.testing.assert_array_equal(z["mask"], arrays["mask"])


def test_npz_byte_identical_across_time(tmp_path, monkeypatch):
    arrays = _arrays()
    a = write_npz(tmp_path / "a.npz", **arrays).read_bytes()
    now = time.time()
    monkeypatch.setattr(time, "time", lambda: now + 86_400 + 3.0)
    b = write_npz(tmp_path / "b.npz", **dict(reversed(list(arrays.items())))).read_bytes()
    assert a == b


def test_npz_errors(tmp_path):
    with pytest.raises(InputError, match="missing.npz"):
        read_npz(tmp_path / "missing.npz")
    path = write_npz(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(InputError, match=r"x\.npz.*'b'.*'c'"):
        read_npz(path, required=("a", "b", "c"))
    with pytest.raises(InputError, match="obj"):
        write_npz(tmp_path / "o.npz", obj=np.array([{}, 1], dtype=object))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"hello")
    with pytest.raises(InputError, match=r"bad\.npz"):
        read_npz(bad)
    toml = tmp_path / "calibration.toml"  # e.g. evaluate --truth given the wrong file
    toml.write_text('format = "octojax-calibration"\n')
    with pytest.raises(InputError, match=r"calibration\.toml: not an \.npz archive \(the zip "
                       r"of arrays np\.savez writes\); give the \.npz file\.$"):
        read_npz(toml)
    whole = write_npz(tmp_path / "whole.npz", a=np.arange(1000.0)).read_bytes()
    bad.write_bytes(whole[: len(whole) // 2])  # a copy cut short
    with pytest.raises(InputError, match=r"bad\.npz: not a readable"):
        read_npz(bad)


def test_masks_by_frame_number_and_of_one_size(tmp_path):
    """Masks from ``octojax segment`` carry their video frames: a frame range picks by them
    (not by position); without ``frame``, mask k is video frame k. Images of another size in
    a mask folder are refused."""
    from octojax.io.masks import read_masks

    masks = np.zeros((3, 8, 9), bool)
    for k in range(3):
        masks[k, k] = True  # mask k marks row k
    write_npz(tmp_path / "seg.npz", masks=masks, frame=np.array([1, 2, 3]))
    assert np.array_equal(read_masks(tmp_path / "seg.npz", (2, 4)), masks[1:])
    assert np.array_equal(read_masks(tmp_path / "seg.npz"), masks)
    with pytest.raises(InputError, match="frames 1–3.*needs frame 0"):
        read_masks(tmp_path / "seg.npz", (0, 2))
    write_npz(tmp_path / "plain.npz", masks=masks)
    assert np.array_equal(read_masks(tmp_path / "plain.npz", (1, 3)), masks[1:])
    folder = tmp_path / "pngs"
    write_image_folder(folder, np.zeros((2, 8, 9), np.uint8))
    cv2.imwrite(str(folder / "frame0002.png"), np.zeros((8, 10), np.uint8))
    with pytest.raises(InputError, match="one size"):
        read_masks(folder)


def test_json_text_is_strict_json():
    import json

    from octojax.io.arrays import json_text

    text = json_text({"rms": np.array([0.2, np.nan]), "n": np.int64(3), "x": [np.inf, 1.5],
                      "t": (np.float32(0.5),)})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} is not JSON")) == {
        "rms": [0.2, None], "n": 3, "x": [None, 1.5], "t": [0.5]}
