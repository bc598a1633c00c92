"""Silhouettes of a whole video from clicks: time windows with labels carried across them, a
reduced scale, and the user's mistakes."""

import numpy as np
import pytest

from octojax.errors import InputError
from octojax.segment import SegmentationParams, segment_video


def _video(T=8, H=20, W=28, scale=1):
    """A bright block moving right by one pixel per frame on a noisy background."""
    rng = np.random.default_rng(1)
    vol = np.full((T, H * scale, W * scale), 0.3)
    truth = np.zeros(vol.shape, bool)
    for t in range(T):
        truth[t, 5 * scale:14 * scale, (4 + t) * scale:(13 + t) * scale] = True
    vol[truth] = 0.8
    return np.clip(vol + rng.normal(scale=0.02, size=vol.shape), 0, 1), truth


def _iou(a, b):
    return (a & b).sum((1, 2)) / (a | b).sum((1, 2))


@pytest.mark.parametrize("click_frame", [0, 7])
def test_windows_carry_the_clicked_segment_through_the_video(click_frame):
    vol, truth = _video()
    params = SegmentationParams(scale=1.0, window=4, overlap=1)
    x = 8 + click_frame
    seg = segment_video(vol, [[x, 9, click_frame]], "auto", params)
    assert seg.windows == [(0, 4), (3, 7), (4, 8)]
    assert _iou(seg.masks, truth).min() > 0.9  # every frame, also those of windows unclicked


def test_reduced_scale_returns_full_size_silhouettes():
    vol, truth = _video(T=4, scale=2)
    seg = segment_video(vol, [[18, 18, 2]], "auto", SegmentationParams(scale=0.5, window=0))
    assert seg.masks.shape == vol.shape and seg.windows == [(0, 4)]
    assert _iou(seg.masks, truth).min() > 0.85


def test_mistakes():
    vol, _ = _video(T=4)
    with pytest.raises(InputError, match="no clicks"):
        segment_video(vol, np.zeros((0, 3)))
    with pytest.raises(InputError, match="outside"):
        segment_video(vol, [[40, 10, 0]])
    with pytest.raises(InputError, match="overlap"):
        SegmentationParams(window=4, overlap=4)
