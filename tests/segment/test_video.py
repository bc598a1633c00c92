"""Silhouettes of a whole video from clicks: time windows with labels carried across them, a
reduced scale, and the user's mistakes."""

import numpy as np
import pytest

from octojax.errors import InputError
from octojax.segment import SegmentationParams, segment_video, segmentation_params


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


def test_a_click_between_frames_belongs_to_the_nearest_frame_and_its_window():
    vol, truth = _video()
    params = SegmentationParams(scale=1.0, window=4, overlap=1)
    # frame 3.6 is frame 4, in the second window only: the block's middle there is x = 12
    seg = segment_video(vol, [[12, 9, 3.6]], "auto", params)
    assert _iou(seg.masks, truth).min() > 0.9


@pytest.mark.parametrize("clicks, level, match", [
    (np.zeros((0, 3)), "auto", "empty"),
    ([[40, 10, 0]], "auto", "outside"),
    ([[np.nan, 10, 0]], "auto", "NaN"),
    ([[8, 10], [9, 10]], "auto", r"shape \(K, 3\)"),
    ([[8, 10, 0]], 0, "level"),
    ([[8, 10, 0]], "max", "level"),
    ([[8, 10, 0]], 2.5, "level"),
])
def test_mistakes_in_the_clicks_and_the_level(clicks, level, match):
    vol, _ = _video(T=4)
    with pytest.raises(InputError, match=match):
        segment_video(vol, clicks, level)


def test_mistakes_in_the_video_and_the_windows():
    vol, _ = _video(T=4)
    click = [[8, 10, 0]]
    with pytest.raises(InputError, match="float"):
        segment_video((vol * 255).astype(np.uint8), click)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        segment_video(vol * 255, click)
    broken = vol.copy()
    broken[1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        segment_video(broken, click)
    for window, overlap in ((4, 4), (4, 0), (2.5, 1), (-3, 0)):
        with pytest.raises(InputError, match="window|overlap"):
            SegmentationParams(window=window, overlap=overlap)
    with pytest.raises(InputError, match="unknown segmentation parameter.*alpah"):
        segmentation_params({"scale": 0.5, "alpah": 10.0})
    assert segmentation_params({"scale": 0.5, "alpha": 12.0}).swa.alpha == 12.0


def _nested_pyramid(shape, labellings, gammas):
    """A Pyramid whose levels hold the given voxel labellings (each (T, H, W) int, every
    segment a union of the previous level's) and saliencies (one Γ per level, for all its
    segments), P one-hot from level to level."""
    from scipy import sparse

    from octojax.segment.pyramid import Level, Pyramid

    pyr, below = Pyramid(shape), np.arange(int(np.prod(shape)))
    for lab, gamma in zip(labellings, gammas, strict=True):
        lab = np.asarray(lab).ravel()
        parent = np.zeros(below.max() + 1, int)
        parent[below] = lab  # nested: each node of the level below has one parent
        n = lab.max() + 1
        P = sparse.csr_array((np.ones(len(parent)), (np.arange(len(parent)), parent)),
                             shape=(len(parent), n))
        pyr.levels.append(Level(P, n, np.full(n, gamma),
                                np.bincount(lab, minlength=n).astype(float)))
        below = lab
    return pyr


def test_a_window_without_clicks_continues_at_the_level_that_neither_shrinks_nor_leaks():
    from octojax.segment.video import _best_carried

    T, H, W = 4, 1, 12
    t, _, x = np.meshgrid(np.arange(T), np.arange(H), np.arange(W), indexing="ij")
    body = (x >= 2) & (x < 8)  # 6 voxels in every frame
    voxel = np.arange(T * H * W).reshape(T, H, W)
    # level 1: the body of the shared frames (0, 1) and of the new ones (2, 3) apart: it
    # matches the neighbour exactly but does not reach the new frames (volume ratio 0.5)
    fine = np.where(body, np.where(t < 2, -2, -1), voxel) + 2
    fine = np.unique(fine, return_inverse=True)[1].reshape(T, H, W)
    # level 2: the body of all frames; level 3, the most salient: the body and the
    # background beside it — one column in the shared frames (12 of 14 voxels inside: IoU
    # 0.86, within 0.8 of level 1's 1.0) and three in the new ones (volume ratio 1.33)
    beside = (x == 8) | ((x > 8) & (x < 11) & (t >= 2))
    whole = np.where(body, 0, np.where(beside, 1, np.where(x < 2, 2, 3)))
    leaky = np.where(body | beside, 0, 1)
    pyr = _nested_pyramid((T, H, W), [fine, whole, leaky], gammas=[0.9, 0.5, 0.1])
    known = np.array([True, True, False, False])
    level, ids, lab = _best_carried(pyr, body, known)
    assert level == 2 and ids == {0}
    assert np.array_equal(lab == 0, body)


@pytest.mark.parametrize("gammas, chosen", [([0.9, 0.5, 0.2], 3), ([0.9, 0.2, 0.5], 2)])
def test_of_the_levels_that_continue_the_silhouette_the_most_salient_is_taken(gammas, chosen):
    from octojax.segment.video import _best_carried

    T, H, W = 4, 1, 12
    _, _, x = np.meshgrid(np.arange(T), np.arange(H), np.arange(W), indexing="ij")
    body = (x >= 2) & (x < 8)
    voxel = np.arange(T * H * W).reshape(T, H, W)
    fine = np.unique(np.where(body, -1, voxel) + 1, return_inverse=True)[1].reshape(T, H, W)
    whole = np.where(body, 0, np.where(x < 2, 1, 2))  # the background in two
    merged = np.where(body, 0, 1)  # in one: the body's segment is level 2's
    pyr = _nested_pyramid((T, H, W), [fine, whole, merged], gammas)
    level, ids, _ = _best_carried(pyr, body, np.array([True, True, False, False]))
    assert (level, ids) == (chosen, {0})
