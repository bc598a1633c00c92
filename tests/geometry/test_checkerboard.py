"""Checkerboard calibration on OpenCV's sample stereo images (../shared/data/opencv_stereo)."""

import cv2
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.geometry.checkerboard import (
    board_points,
    calibrate_checkerboard,
    find_checkerboard_corners,
)

IDS = ["01", "02", "03", "04", "05", "06", "07", "08", "09", "11", "12", "13", "14"]


@pytest.fixture(scope="module")
def stereo_images(shared_data):
    d = shared_data / "opencv_stereo"
    return [[cv2.imread(str(d / f"{side}{i}.jpg"), cv2.IMREAD_GRAYSCALE) for i in IDS]
            for side in ("left", "right")]


@pytest.fixture(scope="module")
def calibration(stereo_images):
    return calibrate_checkerboard(stereo_images, board=(9, 6), square_size=1.0)


def test_all_boards_found(calibration):
    assert calibration.found.shape == (2, 13)
    assert calibration.found.all()


def test_rms_matches_opencv_calibrate_camera(calibration, stereo_images):
    obj = board_points((9, 6), 1.0).astype(np.float32)
    for v, images in enumerate(stereo_images):
        pts = [find_checkerboard_corners(im)[1].astype(np.float32)[:, None] for im in images]
        ref_rms = cv2.calibrateCamera([obj] * len(pts), pts, images[0].shape[::-1], None,
                                      None)[0]
        # Our RMS is recomputed with octojax's projection of the returned camera form.
        assert calibration.rms[v] == pytest.approx(ref_rms, rel=0.02)
    # The data's known answer (README): ≈ 0.41 px left, 0.46 px right.
    assert calibration.rms[0] == pytest.approx(0.41, abs=0.01)
    assert calibration.rms[1] == pytest.approx(0.46, abs=0.01)
    K = np.asarray(calibration.rig.cameras.K[0])
    assert K[0, 0] == pytest.approx(536.1, rel=0.01)
    assert (K[0, 2], K[1, 2]) == pytest.approx((342.4, 235.5), abs=1.0)


def test_stereo_translation_within_one_percent(calibration):
    t = np.asarray(calibration.rig.cameras.translation[1])
    known = np.array([-3.34, 0.04, 0.05])  # OpenCV's stereoCalibrate on these images
    assert np.linalg.norm(t - known) < 0.01 * np.linalg.norm(known)
    assert np.linalg.norm(np.asarray(calibration.rig.cameras.rotation[1])) < 0.02
    assert calibration.stereo_rms[1] == pytest.approx(0.45, abs=0.02)
    assert calibration.rig.image_sizes == ((640, 480), (640, 480))


def test_bad_inputs(stereo_images):
    with pytest.raises(InputError, match="same number"):
        calibrate_checkerboard([stereo_images[0][:3], stereo_images[1][:2]])
    with pytest.raises(InputError, match="found in 0 of 3"):
        calibrate_checkerboard([[np.zeros((60, 80), np.uint8)] * 3])
    with pytest.raises(InputError, match="grayscale"):
        find_checkerboard_corners(np.zeros((2, 3, 4, 5)))

    for square in (np.inf, np.nan, 0.0):
        with pytest.raises(InputError, match="square_size"):
            calibrate_checkerboard([stereo_images[0][:1]], square_size=square)
