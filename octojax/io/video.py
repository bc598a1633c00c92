"""Grayscale videos and image folders: read as (T, H, W) float32 in [0, 1], write losslessly.

Videos are written as FFV1 in an ``.avi`` container (lossless, byte-deterministic for
identical input); image folders as zero-padded PNGs. Reading accepts any video OpenCV can
decode, or a folder of images sorted by name (numbers by value: ``img2`` before ``img10``).
"""

from __future__ import annotations

import itertools
import math
import numbers
import re
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from octojax.errors import InputError
from octojax.io.images import IMAGE_SUFFIXES, expand_image_list, read_image

#: suffixes of raw elementary streams (a Raspberry Pi camera's .h264): no container, so no
#: frame rate or count; FFmpeg reports 25 fps for them whatever they were recorded at
RAW_STREAMS = (".h264", ".264", ".avc", ".h265", ".265", ".hevc", ".mjpeg", ".mjpg")


def frame_files(folder: Path) -> list[Path]:
    """The images of a frame folder in frame order: by name, the numbers in names by value
    (``img2.png`` before ``img10.png``, as camera software that does not zero-pad names
    them). Multi-page TIFFs, whose pages past the first would be dropped, are refused, and so
    is a folder of numbered images with others beside them (``frame_0001.png`` … and a stray
    ``background.png``, which would be read as a frame)."""
    paths = sorted(expand_image_list(folder), key=lambda p: [  # digit runs at odd places
        int(t) if k % 2 else t for k, t in enumerate(re.split(r"(\d+)", p.name))])
    patterns: dict[str, list[Path]] = {}
    for p in paths:  # the name with its numbers as #: frame_#.png
        patterns.setdefault(re.sub(r"\d+", "#", p.name.lower()), []).append(p)
    groups = sorted(patterns.values(), key=len, reverse=True)
    if len(groups) > 1 and re.search(r"\d", groups[0][0].name):  # numbered frames, and others
        listing = "; ".join(f"{len(g)} like {g[0].name}" for g in groups[:4])
        raise InputError(f"{folder}: the images are named in {len(groups)} patterns ({listing}"
                         f"{'; …' if len(groups) > 4 else ''}); a frame folder must hold its "
                         "frames only, one name pattern numbered by frame: move the others out.")
    for p in paths:
        if p.suffix.lower() in {".tif", ".tiff"}:
            _refuse_tiff_stack(p)
    return paths


def _refuse_tiff_stack(path: Path) -> None:
    pages = cv2.imcount(str(path))
    if pages > 1:
        raise InputError(
            f"{path}: a multi-page TIFF ({pages} pages); octojax reads one frame per image "
            "file, so save the stack as an image sequence (Fiji: File > Save As > Image "
            "Sequence) and give that folder."
        )


def _refuse_image_file(path: Path) -> None:
    """FFmpeg opens a lone image as a 1-frame video at an invented 25 fps."""
    if path.suffix.lower() in IMAGE_SUFFIXES:
        if path.suffix.lower() in {".tif", ".tiff"}:
            _refuse_tiff_stack(path)
        raise InputError(
            f"{path}: an image file, not a video; give the folder that holds the frames "
            "(one image per frame)."
        )


def _to_uint8(frames: np.ndarray, what: str) -> np.ndarray:
    """(T, H, W) float in [0, 1] (rounded to 1/255) or uint8 → (T, H, W) uint8."""
    frames = np.asarray(frames)
    if frames.ndim != 3 or 0 in frames.shape:
        raise InputError(
            f"{what}: frames must be a non-empty (T, H, W) grayscale array, got shape "
            f"{frames.shape}."
        )
    if frames.dtype == np.uint8:
        return np.ascontiguousarray(frames)
    if not np.issubdtype(frames.dtype, np.floating):
        raise InputError(
            f"{what}: frames must be float in [0, 1] or uint8, got dtype {frames.dtype}; "
            "convert them first."
        )
    if not np.all(np.isfinite(frames)):
        raise InputError(f"{what}: frames contain NaN or inf.")
    return np.round(np.clip(frames, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Write grayscale frames as a lossless FFV1 ``.avi`` video.

    Parameters
    ----------
    path : str or Path
        Output file; must end in ``.avi``. Parent folders are created.
    frames : (T, H, W) array
        Float in [0, 1] (quantised with ``round(clip(f, 0, 1) * 255)``) or uint8.
    fps : float
        Frame rate in frames per second (> 0).

    Returns
    -------
    Path
        The written file.
    """
    path = Path(path)
    if path.suffix.lower() != ".avi":
        raise InputError(
            f"{path}: write_video writes FFV1 in an .avi container; use a .avi suffix."
        )
    if not (isinstance(fps, numbers.Real) and math.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: fps must be a positive number, got {fps!r}.")
    data = _to_uint8(frames, str(path))
    _, h, w = data.shape
    if h % 2 or w % 2:  # OpenCV's FFmpeg writer would drop the last column/row
        raise InputError(
            f"{path}: frames of {w}x{h} pixels; OpenCV writes videos of even width and height "
            "only (it would drop the last column or row), so crop or pad the frames by one "
            "pixel, or write an image folder (write_image_folder)."
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), float(fps), (w, h),
                             isColor=False)
    if not writer.isOpened():
        raise InputError(
            f"{path}: OpenCV could not open an FFV1 video writer; check that the folder is "
            "writable and that OpenCV was built with FFmpeg."
        )
    try:
        for frame in data:
            writer.write(frame)
    except BaseException:  # a shorter video would look complete
        writer.release()
        path.unlink(missing_ok=True)
        raise
    writer.release()
    return path


@contextmanager
def colour_video_writer(path: str | Path, fps: float):
    """``with colour_video_writer(path, fps) as write: write(frame)`` — colour frames
    (H, W, 3) BGR uint8, one at a time, into an ``.mp4`` (MPEG-4 Part 2, the codec OpenCV's
    wheels carry; VLC, mpv, QuickTime and Windows players read it). For pictures (overlays),
    not data: it is lossy. The size is the first frame's, made even (the codec's 4:2:0
    colour needs even sizes, and OpenCV would crop the last row or column): an odd-sized
    frame is padded by repeating its last row or column, so every pixel is kept."""
    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise InputError(f"{path}: colour videos are written as .mp4; use a .mp4 suffix.")
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: fps must be a positive number, got {fps!r}.")
    state = {}

    def write(frame: np.ndarray) -> None:
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
            raise InputError(f"{path}: frames must be (H, W, 3) uint8, got {frame.dtype} "
                             f"{frame.shape}.")
        if "writer" not in state:
            path.parent.mkdir(parents=True, exist_ok=True)
            h, w = frame.shape[:2]
            state["writer"] = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"),
                                              float(fps), (w + w % 2, h + h % 2))
            state["size"] = (h, w)
            if not state["writer"].isOpened():
                raise InputError(f"{path}: OpenCV could not open an MPEG-4 video writer; check "
                                 "that the folder is writable.")
        if frame.shape[:2] != state["size"]:
            raise InputError(f"{path}: frame of {frame.shape[:2]} in a video of "
                             f"{state['size']}.")
        h, w = state["size"]
        if h % 2 or w % 2:
            frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        state["writer"].write(np.ascontiguousarray(frame))

    try:
        yield write
    finally:
        if "writer" in state:
            state["writer"].release()


def write_image_folder(folder: str | Path, frames: np.ndarray, prefix: str = "frame") -> Path:
    """Write grayscale frames as PNGs ``{prefix}0000.png``, ``{prefix}0001.png``, ….

    Parameters
    ----------
    folder : str or Path
        Output folder; created if missing.
    frames : (T, H, W) array
        Float in [0, 1] (quantised as in :func:`write_video`) or uint8.
    prefix : str
        File name prefix; the index is zero-padded to at least 4 digits. Images of an
        earlier write (``{prefix}<digits>.png``) that these frames do not replace are removed,
        so that the folder holds these frames only.

    Returns
    -------
    Path
        The folder.
    """
    folder = Path(folder)
    data = _to_uint8(frames, str(folder))
    folder.mkdir(parents=True, exist_ok=True)
    digits = max(4, len(str(len(data) - 1)))
    names = {f"{prefix}{i:0{digits}d}.png" for i in range(len(data))}
    earlier = re.compile(re.escape(prefix) + r"\d+\.png")
    for old in folder.iterdir():
        if old.name not in names and earlier.fullmatch(old.name) and old.is_file():
            old.unlink()
    for i, frame in enumerate(data):
        out = folder / f"{prefix}{i:0{digits}d}.png"
        if not cv2.imwrite(str(out), frame):
            raise InputError(f"{out}: OpenCV could not write the image; check the folder.")
    return folder


def _to_gray_float(img: np.ndarray, where: str) -> np.ndarray:
    """(H, W), (H, W, 3) BGR or (H, W, 4) BGRA image of any integer depth → (H, W) float32."""
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    elif img.ndim != 2:
        raise InputError(f"{where}: unsupported image layout {img.shape}.")
    if img.dtype == np.uint8:
        return img.astype(np.float32) / np.float32(255.0)
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(65535.0)
    if np.issubdtype(img.dtype, np.floating):
        top = float(np.nanmax(img)) if img.size else 0.0
        if top > 1.0 + 1e-6:  # raw counts: clipping would make the frame white
            raise InputError(
                f"{where}: floating-point pixels up to {top:g}; float images must hold "
                "intensities in [0, 1]; rescale them, or save 8- or 16-bit images."
            )
        return np.clip(img.astype(np.float32), 0.0, 1.0)
    raise InputError(f"{where}: unsupported pixel type {img.dtype}; convert to 8 or 16 bit.")


def _check_range(frames: tuple[int, int] | None, n: int, where: str) -> tuple[int, int]:
    if frames is None:
        return 0, n
    try:
        start, stop = (int(v) for v in frames)
    except (TypeError, ValueError):
        raise InputError(f"{where}: frames must be a (start, stop) pair, got {frames!r}.") from None
    if not 0 <= start < stop <= n:
        raise InputError(
            f"{where}: frames=({start}, {stop}) is out of range; it has {n} frame(s), so "
            f"need 0 <= start < stop <= {n}."
        )
    return start, stop


def read_video(path: str | Path, frames: tuple[int, int] | None = None) -> np.ndarray:
    """Read a video file or a folder of images as grayscale frames.

    Parameters
    ----------
    path : str or Path
        A video file OpenCV can decode, or a folder of images (png/jpg/jpeg/bmp/tif/tiff,
        one per frame, sorted by name with numbers by value). Colour frames are converted
        to gray; images are turned upright by their EXIF orientation, as masks are
        (:func:`octojax.io.images.read_image`).
    frames : (start, stop), optional
        Half-open frame range to read; default all frames.

    Returns
    -------
    (T, H, W) float32 array
        Intensities in [0, 1].
    """
    path = Path(path)
    if path.is_dir():
        paths = frame_files(path)
        start, stop = _check_range(frames, len(paths), str(path))
        out = []
        for p in paths[start:stop]:
            gray = _read_frame_image(p)
            if out and gray.shape != out[0].shape:
                raise InputError(
                    f"{p}: image is {gray.shape[1]}x{gray.shape[0]} but {paths[start]} is "
                    f"{out[0].shape[1]}x{out[0].shape[0]}; all images in {path} must have the "
                    "same size."
                )
            out.append(gray)
        return np.stack(out)
    cap = _open_capture(path)
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0 and frames is not None:
            raise InputError(
                f"{path}: the video does not report its frame count, so frames={frames!r} "
                "cannot be checked; read all frames and slice instead."
            )
        if frames is None:  # to the end, not to the reported count (see _decode)
            out = list(_decode(cap, path, itertools.count(), n, to_end=True))
        else:
            out = list(_decode(cap, path, range(*_check_range(frames, n, str(path))), n))
    finally:
        cap.release()
    if not out:
        raise InputError(f"{path}: no frames could be decoded.")
    return np.stack(out)


def iter_frames(path: str | Path, frames: list[int]):
    """The grayscale frames (H, W) float32 in [0, 1] at the increasing indices ``frames`` of
    a video file or a folder of images (as :func:`read_video` reads them), one at a time: the
    frames between are skipped, not kept, so a long video never sits in memory."""
    path = Path(path)
    if path.is_dir():
        files = frame_files(path)
        for f in frames:
            if not 0 <= f < len(files):
                raise InputError(f"{path}: holds {len(files)} images; no frame {f}.")
            yield _read_frame_image(files[f])
        return
    cap = _open_capture(path)
    try:
        yield from _decode(cap, path, frames, int(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
    finally:
        cap.release()


def _read_frame_image(path: Path) -> np.ndarray:
    """One image of a frame folder → (H, W) float32 (EXIF orientation applied, as to masks)."""
    return _to_gray_float(read_image(path), str(path))


def _decode(cap: cv2.VideoCapture, path: Path, frames, n: int, to_end: bool = False):
    """The frames (H, W) float32 at the increasing indices ``frames`` of an open video whose
    file reports ``n`` frames; the frames between are grabbed, not decoded. ``to_end``:
    ``frames`` is unbounded and the first frame at or past ``n`` that does not decode ends
    it (read to the end, not to the reported count, which some containers give too low: an
    OpenDML .avi over 1 GB counts its first part only)."""
    at = 0
    for f in frames:
        while at < f:
            if not cap.grab():
                raise InputError(f"{path}: frame {at} could not be decoded.")
            at += 1
        ok, img = cap.read()
        if not ok:
            if to_end and f >= n:
                return
            reports = f" (the file reports {n} frames)" if n > 0 else ""
            raise InputError(f"{path}: frame {f} could not be decoded{reports}; the video may "
                             "be truncated or damaged.")
        at += 1
        yield _to_gray_float(img, f"{path}, frame {f}")


def _open_capture(path: Path) -> cv2.VideoCapture:
    """An opened OpenCV capture of the video file ``path`` (not a folder), or an InputError."""
    if not path.is_file():
        raise InputError(f"{path}: file or folder not found.")
    _refuse_image_file(path)
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise InputError(
            f"{path}: not a readable video (OpenCV could not open it); check the file and "
            "codec, or pass a folder of images."
        )
    return cap


def video_info(path: str | Path) -> tuple[int, int, int, float | None]:
    """Frame count, size and frame rate without decoding the frames.

    Parameters
    ----------
    path : str or Path
        A video file or a folder of images (as for :func:`read_video`).

    Returns
    -------
    n_frames, width, height : int
        Count as reported by the container (may be approximate for some codecs; 0 when it
        does not say); size in pixels.
    fps : float or None
        Frames per second; None for image folders, raw streams (:data:`RAW_STREAMS`) or when
        the video does not say.
    """
    path = Path(path)
    if path.is_dir():
        paths = frame_files(path)
        img = read_image(paths[0])  # the size as read_video reads it (EXIF orientation)
        return len(paths), int(img.shape[1]), int(img.shape[0]), None
    cap = _open_capture(path)
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
    finally:
        cap.release()
    if path.suffix.lower() in RAW_STREAMS:  # FFmpeg's 25 fps there is a default, not the rate
        fps = math.nan
    return max(n, 0), w, h, (fps if math.isfinite(fps) and fps > 0 else None)
