"""Edge cases of the automatic proposals: inputs a researcher could plausibly give that were
taken silently, or failed with a raw numpy / OpenCV / Python error instead of an InputError
naming the input (see tests/test_proposals.py for the normal path)."""

import cv2
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.proposals import (
    background,
    composite,
    motion_masks,
    propose_clicks,
    propose_polygons,
)


@pytest.fixture(scope="module")
def video():
    """20 × 64 × 80: a dark bar swinging about the centre over a smooth textured background,
    with sensor noise."""
    rng = np.random.default_rng(0)
    T, H, W = 20, 64, 80
    still = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 3)
    still = 0.4 + 0.3 * (still - still.min()) / (still.max() - still.min())
    frames = []
    for t in range(T):
        frame, bar = still.copy(), np.zeros((H, W), np.uint8)
        angle = 0.3 + 0.8 * t / (T - 1)
        cv2.line(bar, (W // 2, H // 2), (int(W // 2 + 25 * np.cos(angle)),
                                         int(H // 2 + 25 * np.sin(angle))), 1, 5)
        frame[bar > 0] = 0.1
        frames.append(frame)
    return np.clip(np.stack(frames) + rng.normal(scale=0.01, size=(T, H, W)), 0, 1
                   ).astype(np.float32)


@pytest.fixture(scope="module")
def silhouettes():
    """10 × 64 × 80: a bar swinging about the centre."""
    out = np.zeros((10, 64, 80), bool)
    for t in range(10):
        bar = np.zeros((64, 80), np.uint8)
        angle = 0.3 + 0.8 * t / 9
        cv2.line(bar, (40, 32), (int(40 + 25 * np.cos(angle)), int(32 + 25 * np.sin(angle))), 1,
                 5)
        out[t] = bar > 0
    return out


def test_frames_of_the_wrong_form_raise_input_error(video):
    """Defect: ``frames`` of one value, or with None for the stop, raised a raw IndexError /
    TypeError from ``_frame_range`` instead of an InputError naming `frames`."""
    for frames in ((5,), (5, None), 5, "57"):
        with pytest.raises(InputError, match="frames"):
            propose_clicks(video, frames)
        with pytest.raises(InputError, match="frames"):
            motion_masks(video, frames=frames)


def test_frames_of_three_values_or_fractions_are_refused(video):
    """Defect: ``frames`` (5, 7, 9) was taken silently as (5, 7) and (5.5, 9) as (5, 9): the
    proposal came from frames the caller did not ask for."""
    for frames in ((5, 7, 9), (5.5, 9), (0, 19.5)):
        with pytest.raises(InputError, match="frames"):
            propose_clicks(video, frames)
        with pytest.raises(InputError, match="frames"):
            motion_masks(video, frames=frames)
    # Whole numbers of any type still pass.
    assert motion_masks(video, frames=(np.int64(2), 4.0)).shape == (2,) + video.shape[1:]
    assert np.array_equal(motion_masks(video, frames=np.array([2, 4])),
                          motion_masks(video, frames=(2, 4)))


def test_background_outside_0_1_is_refused(video):
    """Defect: a background on another scale than the video's (an 8-bit video's median, 0–255)
    was taken silently, and every function measured the change against it: wrong masks, clicks
    and composite without a word."""
    for wrong in (background(video) * 255, np.round(background(video) * 255).astype(np.uint8)):
        with pytest.raises(InputError, match=r"background.*\[0, 1\]"):
            motion_masks(video, background=wrong)
        with pytest.raises(InputError, match=r"background.*\[0, 1\]"):
            propose_clicks(video, background=wrong)
        with pytest.raises(InputError, match=r"background.*\[0, 1\]"):
            composite(video, background=wrong)


def test_background_that_is_not_an_image_raises_input_error(video):
    """Defect: a background that is not numbers (a path given by mistake, ragged rows) raised a
    raw numpy ValueError."""
    for wrong in ("background.png", [[0.5, 0.5], [0.5]]):
        with pytest.raises(InputError, match="background"):
            motion_masks(video, background=wrong)


def test_threshold_that_is_not_a_finite_number_is_refused(video):
    """Defect: ``threshold=None`` raised a raw TypeError, and ``threshold=inf`` gave empty masks
    silently (nothing can exceed it: "nothing moves")."""
    for threshold in (None, "3", np.inf):
        with pytest.raises(InputError, match="threshold"):
            motion_masks(video, threshold=threshold)


def test_counts_that_are_not_whole_numbers_are_refused(video):
    """Defect: ``n=None`` / ``n_frames=None`` raised a raw TypeError from int(), and n = 2.5
    was cut to 2 silently."""
    for n in (None, 2.5, "3"):
        with pytest.raises(InputError, match="`n`"):
            propose_clicks(video, n=n)
        with pytest.raises(InputError, match="n_frames"):
            composite(video, n_frames=n)
    assert len(propose_clicks(video, n=np.int64(2))) <= 2
    assert composite(video, n_frames=3.0).shape == video.shape[1:]


def test_margin_that_is_not_a_number_raises_input_error(silhouettes):
    """Defect: ``margin=None`` or ``margin="8"`` (from a config read as text) raised a raw
    TypeError from the comparison."""
    for margin in (None, "8"):
        with pytest.raises(InputError, match="margin"):
            propose_polygons(silhouettes, margin=margin)


def test_a_huge_margin_gives_polygons_not_an_opencv_error(silhouettes):
    """Defect: a margin past OpenCV's largest line thickness (e.g. 1e9 px, "grow it all")
    raised a raw cv2.error from ``cv2.line``; a disk larger than the image is the image, so
    it now gives what a margin of the image's size gives."""
    H, W = silhouettes.shape[1:]
    prox, dist = propose_polygons(silhouettes, margin=1e9)
    same = propose_polygons(silhouettes, margin=float(H + W))
    assert np.array_equal(prox, same[0]) and np.array_equal(dist, same[1])
    for poly in (prox, dist):
        assert len(poly) >= 3 and np.all((poly >= 0) & (poly <= [W - 1, H - 1]))


def test_probability_silhouettes_are_refused(silhouettes):
    """Defect: float silhouettes other than 0/1 (a network's probabilities) or with NaN were
    cast to bool, so every nonzero pixel counted as inside: a misleading "same place" error,
    or polygons around a fattened arm, without a word (``octojax.io.masks`` refuses them)."""
    soft = np.where(silhouettes, 0.9, 0.0)
    soft[cv2.dilate(silhouettes.astype(np.uint8).reshape(-1, 80), np.ones((9, 9), np.uint8))
         .reshape(silhouettes.shape) > 0] += 0.05  # a halo of low probability
    for wrong in (soft, np.full(silhouettes.shape, 0.05), np.full(silhouettes.shape, np.nan)):
        with pytest.raises(InputError, match="0 and 1"):
            propose_polygons(wrong)
    # 0/1 floats and integers still pass, as bool.
    expected = propose_polygons(silhouettes)
    for same in (silhouettes.astype(np.float32), silhouettes.astype(np.uint8) * 255):
        got = propose_polygons(same)
        assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])


def test_ragged_silhouettes_raise_input_error():
    """Defect: silhouettes given as a list of frames of different sizes raised a raw numpy
    ValueError (inhomogeneous shape)."""
    with pytest.raises(InputError, match="silhouettes"):
        propose_polygons([np.zeros((64, 80), bool), np.zeros((64, 81), bool)])


def test_numbers_of_any_scalar_type_still_pass(video, silhouettes):
    """The checks above take numpy and JAX scalars and 0-d arrays as they took Python
    numbers (not a defect: a guard on the fixes)."""
    import jax.numpy as jnp

    assert np.array_equal(motion_masks(video, threshold=np.float32(3.0), frames=(jnp.int32(2), 4)),
                          motion_masks(video, frames=(2, 4)))
    assert np.array_equal(motion_masks(video, threshold=np.array(3.0)), motion_masks(video))
    assert np.array_equal(propose_clicks(video, n=jnp.array(3)), propose_clicks(video))
    got, expected = propose_polygons(silhouettes, np.float64(8)), propose_polygons(silhouettes)
    assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
