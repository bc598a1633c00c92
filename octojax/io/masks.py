"""Silhouettes made by another tool: a folder of mask images or an ``.npz`` per view."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from octojax.errors import InputError
from octojax.io.arrays import read_npz
from octojax.io.images import read_image
from octojax.io.video import frame_files


def read_masks(path: str | Path, frames: tuple[int, int] | None = None) -> np.ndarray:
    """One view's silhouettes → (T, H, W) bool.

    ``path``: a folder of images (one per frame from the video's first, sorted by name with
    numbers by value and turned upright by their EXIF orientation, as video frames are;
    nonzero = inside, all of one size), or an ``.npz``
    holding ``masks`` (T, H, W) (or a single array; bool, integer, or floats that are all 0
    or 1) and optionally ``frame`` (T,), the video frame of each mask (as ``octojax
    segment`` writes them; without it, mask k is video frame k). ``frames``: [start, stop) of
    the video frames to keep, counted like the video's.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: mask folder or file not found.")
    if path.is_dir():
        files = frame_files(path)
        if frames is not None:
            if frames[1] > len(files):
                raise InputError(f"{path}: {len(files)} mask images, but the frame range"
                                 f" [{frames[0]}, {frames[1]}) needs {frames[1]}.")
            files = files[frames[0]:frames[1]]
        out = []
        for f in files:
            img = read_image(f, gray=True)  # 16-bit kept; EXIF orientation as the frames'
            if out and img.shape != out[0].shape:
                raise InputError(f"{f} is {img.shape[1]}×{img.shape[0]} but {files[0].name} "
                                 f"{out[0].shape[1]}×{out[0].shape[0]}; give masks of one "
                                 "size, the video's.")
            out.append(img > 0)
        return np.stack(out)
    if path.suffix.lower() != ".npz":
        raise InputError(f"{path}: masks must be a folder of images or an .npz file.")
    arrays = read_npz(path)
    if "masks" in arrays:
        m = arrays["masks"]
    elif len(arrays) == 1:
        m = next(iter(arrays.values()))
    else:
        raise InputError(f"{path}: holds {sorted(arrays)}; name the silhouettes `masks`.")
    if m.ndim != 3:
        raise InputError(f"{path}: masks must have shape (T, H, W); got {m.shape}.")
    if np.issubdtype(m.dtype, np.floating) and not np.isin(m, (0.0, 1.0)).all():
        raise InputError(f"{path}: `masks` holds values other than 0 and 1 ({m.dtype}, e.g. "
                         "a network's probabilities), which would all count as inside; "
                         "threshold them first (e.g. masks > 0.5).")
    if "frame" in arrays:
        return _by_frame(m, np.asarray(arrays["frame"]), frames, path).astype(bool)
    if frames is not None:
        if frames[1] > len(m):
            raise InputError(f"{path}: {len(m)} mask frames, but the frame range"
                             f" [{frames[0]}, {frames[1]}) needs {frames[1]}.")
        m = m[frames[0]:frames[1]]
    return m.astype(bool)


def _by_frame(masks: np.ndarray, frame: np.ndarray, frames, path: Path) -> np.ndarray:
    """The masks of video frames [start, stop) = ``frames`` (all when None), picked by the
    file's ``frame`` (T,) numbers."""
    if frame.shape != (len(masks),) or not np.issubdtype(frame.dtype, np.integer):
        raise InputError(f"{path}: `frame` must hold one integer video frame per mask "
                         f"({len(masks)}); got {frame.dtype} {frame.shape}.")
    if frames is None:
        return masks
    wanted = np.arange(*frames)
    row = {int(f): k for k, f in enumerate(frame)}
    missing = [int(f) for f in wanted if int(f) not in row]
    if missing:
        held = f"{int(frame.min())}–{int(frame.max())}" if len(frame) else "none"
        raise InputError(f"{path} holds masks of video frames {held}, but the frame range "
                         f"[{frames[0]}, {frames[1]}) "
                         f"needs frame {missing[0]}; segment that range, or set "
                         "recording.frames to the masks' frames.")
    return masks[[row[int(f)] for f in wanted]]
