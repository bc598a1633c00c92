"""Checkerboard calibration of a multi-camera rig (host code around OpenCV).

Corners are found with ``cv2.findChessboardCorners`` and refined to sub-pixel accuracy;
intrinsics per camera come from ``cv2.calibrateCamera`` (OpenCV's 5-coefficient model);
extrinsics of every camera relative to camera 0 come from ``cv2.stereoCalibrate`` on the
boards both cameras saw, with the intrinsics held (``CALIB_FIX_INTRINSIC``). The world frame
is camera 0's frame, in the board's units (``square_size``).

Reprojection errors are recomputed with octojax's own projection of the returned cameras,
so the numbers reported are those of the camera form the rest of octojax uses.

This runs on the host (OpenCV, NumPy); it takes images as arrays — reading files is
``octojax.io``'s job.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import jax.numpy as jnp
import numpy as np

from octojax.errors import InputError
from octojax.geometry.camera import Camera
from octojax.geometry.rig import Rig

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)


def board_points(board: tuple[int, int], square_size: float) -> np.ndarray:
    """3D corner positions of a board with (columns, rows) inner corners, z = 0: (n, 3)."""
    cols, rows = board
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64)
    return np.concatenate([grid * square_size, np.zeros((cols * rows, 1))], axis=1)


def _as_uint8(image: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(a[..., :3].astype(np.uint8) if a.dtype == np.uint8 else
                         (np.clip(a[..., :3], 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if a.ndim != 2:
        raise InputError(f"`{name}` must be a 2-D grayscale image (H, W); got shape {a.shape}.")
    if a.dtype != np.uint8:
        a = (np.clip(a.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return a


def find_checkerboard_corners(image: np.ndarray, board: tuple[int, int] = (9, 6)):
    """Sub-pixel inner corners of a checkerboard.

    Parameters
    ----------
    image : (H, W) array
        Grayscale, uint8 or float in [0, 1].
    board : (columns, rows)
        Inner corners per row and per column (OpenCV's ``patternSize``).

    Returns
    -------
    found : bool
    corners : (columns·rows, 2) float64 array of pixels, or None when not found.
    """
    gray = _as_uint8(image, "image")
    found, corners = cv2.findChessboardCorners(
        gray, tuple(board), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found:
        return False, None
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), _SUBPIX_CRITERIA)
    return True, corners.reshape(-1, 2).astype(np.float64)


@dataclass(frozen=True)
class CheckerboardCalibration:
    """Result of :func:`calibrate_checkerboard`.

    rig : Rig
        Cameras in the order given; camera 0 at the world origin.
    rms : (V,) array
        Per-camera RMS reprojection error (pixels) of the intrinsic calibration, recomputed
        with octojax's projection.
    rms_opencv : (V,) array
        The RMS that ``cv2.calibrateCamera`` reported for the same fit.
    stereo_rms : (V,) array
        RMS of ``cv2.stereoCalibrate`` of camera v with camera 0 (0 for camera 0).
    found : (V, n_images) bool array
        Which boards were detected.
    intrinsics_std : (V, 4) array
        Standard errors of fx, fy, cx, cy (pixels) that ``cv2.calibrateCameraExtended``
        estimates for each camera's fit, as :class:`~octojax.geometry.refine.CameraFit` does
        for a calibration object.
    """

    rig: Rig
    rms: np.ndarray
    rms_opencv: np.ndarray
    stereo_rms: np.ndarray
    found: np.ndarray
    intrinsics_std: np.ndarray


def calibrate_checkerboard(
    images: Sequence[Sequence[np.ndarray]],
    board: tuple[int, int] = (9, 6),
    square_size: float = 1.0,
    names: Sequence[str] | None = None,
) -> CheckerboardCalibration:
    """Calibrate V cameras from synchronised images of a checkerboard.

    Parameters
    ----------
    images : V sequences of (H, W) arrays
        ``images[v][k]``: camera v's image of the k-th board pose; all cameras the same count,
        the k-th images taken at the same moment.
    board : (columns, rows)
        Inner corners of the board.
    square_size : float
        Side of one square in world units (e.g. mm); the rig's units.
    names : camera names (default cam0, cam1, …).
    """
    V = len(images)
    if V < 1:
        raise InputError("`images`: give one image list per camera; got none.")
    n_img = {len(imgs) for imgs in images}
    if len(n_img) != 1:
        raise InputError(
            "`images`: every camera needs the same number of synchronised images; got"
            f" {[len(i) for i in images]}."
        )
    if len(board) != 2 or min(board) < 2:
        raise InputError(f"`board` must be (columns, rows) of inner corners ≥ 2; got {board}.")
    if not (np.isfinite(square_size) and square_size > 0):
        raise InputError(
            f"`square_size` must be a positive finite length (world units); got {square_size}."
        )
    obj = board_points(board, square_size).astype(np.float32)
    found = np.zeros((V, n_img.pop()), dtype=bool)
    corners: list[list[np.ndarray | None]] = []
    sizes = []
    for v, imgs in enumerate(images):
        cv_list = []
        shape = None
        for k, img in enumerate(imgs):
            gray = _as_uint8(img, f"images[{v}][{k}]")
            if shape is not None and gray.shape != shape:
                raise InputError(
                    f"`images[{v}]`: all images of one camera must have one size; image {k} is"
                    f" {gray.shape[::-1]}, earlier ones {shape[::-1]} (width, height)."
                )
            shape = gray.shape
            ok, c = find_checkerboard_corners(gray, board)
            found[v, k] = ok
            cv_list.append(c)
        if found[v].sum() < 3:
            raise InputError(
                f"camera {v}: the board ({board[0]}×{board[1]} inner corners) was found in"
                f" {int(found[v].sum())} of {len(imgs)} images; at least 3 are needed. Check"
                " `board` (inner corners, not squares) and the images."
            )
        corners.append(cv_list)
        sizes.append((shape[1], shape[0]))

    Ks, Ds, rms_cv, rms_ours, stds = [], [], [], [], []
    for v in range(V):
        idx = np.flatnonzero(found[v])
        img_pts = [corners[v][k].astype(np.float32)[:, None, :] for k in idx]
        rms, K, D, rvecs, tvecs, std, _, _ = cv2.calibrateCameraExtended(
            [obj] * len(idx), img_pts, sizes[v], None, None
        )
        stds.append(np.asarray(std, float).ravel()[:4])
        Ks.append(K)
        Ds.append(D.ravel()[:5])
        rms_cv.append(rms)
        rms_ours.append(_rms_with_octojax(K, D.ravel()[:5], rvecs, tvecs, obj, img_pts))

    Rs, ts, stereo_rms = [np.eye(3)], [np.zeros(3)], [0.0]
    for v in range(1, V):
        both = np.flatnonzero(found[0] & found[v])
        if len(both) < 1:
            raise InputError(
                f"camera {v} and camera 0 never saw the board at the same time; extrinsics need"
                " at least one shared board pose."
            )
        out = cv2.stereoCalibrate(
            [obj] * len(both),
            [corners[0][k].astype(np.float32)[:, None, :] for k in both],
            [corners[v][k].astype(np.float32)[:, None, :] for k in both],
            Ks[0], Ds[0], Ks[v], Ds[v], sizes[0], flags=cv2.CALIB_FIX_INTRINSIC,
        )
        stereo_rms.append(out[0])
        Rs.append(out[5])
        ts.append(out[6].ravel())

    cams = [
        Camera.from_krt(jnp.asarray(K), jnp.asarray(R), jnp.asarray(t), distortion=jnp.asarray(D))
        for K, R, t, D in zip(Ks, Rs, ts, Ds, strict=True)
    ]
    rig = Rig.from_cameras(cams, names=names, image_sizes=sizes)
    return CheckerboardCalibration(rig, np.array(rms_ours), np.array(rms_cv),
                                   np.array(stereo_rms), found, np.stack(stds))


def _rms_with_octojax(K, D, rvecs, tvecs, obj, img_pts) -> float:
    """RMS reprojection error of the board views, projected by our Camera model."""
    sq = []
    for rv, tv, pts in zip(rvecs, tvecs, img_pts, strict=True):
        cam = Camera([K[0, 0], K[1, 1]], [K[0, 2], K[1, 2]], rv.ravel(), tv.ravel(),
                     skew=K[0, 1], distortion=D)
        r = np.asarray(cam.project(jnp.asarray(obj, dtype=cam.focal.dtype))) - pts[:, 0, :]
        sq.append(np.sum(r * r, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(sq))))
