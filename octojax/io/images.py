"""Reading image lists (calibration images, frame folders) from disk."""

from __future__ import annotations

import glob
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from octojax.errors import InputError

#: the image files a folder of frames or calibration images may hold
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"})


def expand_image_list(spec: str | Path | Sequence[str | Path]) -> list[Path]:
    """A glob pattern, a folder (all images in it, sorted) or an explicit list → paths.

    Patterns expand in sorted order; a list keeps its order.
    """
    if isinstance(spec, (str, Path)):
        p = Path(spec)
        if p.is_dir():
            paths = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif any(ch in str(spec) for ch in "*?["):
            paths = [Path(q) for q in sorted(glob.glob(str(spec)))]
        else:
            paths = [p]
    else:
        paths = [Path(q) for q in spec]
    if not paths:
        raise InputError(f"no images match {str(spec)!r}; check the pattern or folder.")
    missing = [str(q) for q in paths if not q.is_file()]
    if missing:
        raise InputError(f"image file(s) not found: {', '.join(missing[:5])}")
    return paths


def read_gray_images(spec: str | Path | Sequence[str | Path]) -> list[np.ndarray]:
    """Read images as (H, W) uint8 grayscale arrays, in the order of :func:`expand_image_list`."""
    out = []
    for path in expand_image_list(spec):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"{path}: not a readable image (OpenCV could not decode it).")
        out.append(img)
    return out


def read_image(path: str | Path, *, gray: bool = False) -> np.ndarray:
    """One image file at its own bit depth, turned upright by its EXIF orientation tag.

    The orientation rule is OpenCV's default (what ``cv2.imread`` without flags, image viewers
    and most tools show; phone cameras store portrait pictures sideways and tag them): video
    frames in a folder of images, masks and calibration images (:func:`read_gray_images`) all
    follow it, so that the frames, masks and calibration of one camera agree. Alpha is dropped.

    Returns
    -------
    (H, W) or (H, W, 3) BGR array
        uint8, uint16 or float32 as stored; ``gray=True``: always (H, W).
    """
    colour = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_ANYCOLOR
    img = cv2.imread(str(path), colour | cv2.IMREAD_ANYDEPTH)  # not IMREAD_UNCHANGED: no EXIF
    if img is None:
        raise InputError(f"{path}: not a readable image (OpenCV could not decode it).")
    return img
