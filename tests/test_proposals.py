"""Automatic proposals for the annotator, measured against the synthetic truth: composite,
motion masks, clicks inside the arm, and proximal/distal polygons around the base and tip."""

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
from octojax.synth import make_scene

FRAMES = 16
# (preset, difficulty, seed): three movements, two looks.
SCENES = {"reach": ("reach", "medium", 1), "swing": ("swing", "easy", 2),
          "curl": ("curl", "medium", 3)}


@pytest.fixture(scope="module")
def scenes():
    return {name: make_scene(preset, difficulty, views=2, frames=FRAMES, size=(320, 240),
                             seed=seed)
            for name, (preset, difficulty, seed) in SCENES.items()}


def _signed(polygon, point):
    """cv2.pointPolygonTest: > 0 inside, 0 on the edge, < 0 outside (px)."""
    return cv2.pointPolygonTest(polygon.astype(np.float32), (float(point[0]), float(point[1])),
                                True)


def _away(polygon, point):
    """Distance (px) from a point to a polygon, 0 inside."""
    return max(0.0, -_signed(polygon, point))


def _filled(polygon, shape):
    canvas = np.zeros(shape, np.uint8)
    cv2.fillPoly(canvas, [np.round(polygon).astype(np.int32)], 1)
    return canvas.astype(bool)


def _static(scene, T=FRAMES, noise=0.0, seed=0):
    """The first frame of view 0 repeated, with fresh sensor noise per frame if asked."""
    rng = np.random.default_rng(seed)
    frames = np.repeat(scene.videos[0, :1], T, axis=0)
    return np.clip(frames + rng.normal(scale=noise, size=frames.shape), 0, 1).astype(np.float32)


# ----------------------------------------------------------------------------- composite
@pytest.mark.parametrize("name", list(SCENES))
def test_composite_shows_the_arm_over_a_plain_background(scenes, name):
    scene = scenes[name]
    for v in range(2):
        video, masks, b2d = scene.videos[v], scene.masks[v], scene.backbone2d[v]
        comp = composite(video, n_frames=8)
        assert comp.shape == video.shape[1:] and comp.dtype == np.float32
        assert 0.0 <= comp.min() and comp.max() <= 1.0
        median = np.median(video, axis=0)
        shown = np.unique(np.round(np.linspace(0, FRAMES - 1, 8)).astype(int))
        visible = 0
        for f in shown:  # the tip of every shown frame stands out from the background
            x, y = np.round(b2d[f, -1]).astype(int)
            window = np.s_[max(y - 2, 0):y + 3, max(x - 2, 0):x + 3]
            visible += np.abs(comp - median)[window].max() > 0.04
        assert visible >= 6, f"{name} view {v}: the tip shows in {visible} of 8 frames"
        # Far from anywhere the arm goes, the composite is the plain background.
        far = cv2.dilate(masks.any(0).astype(np.uint8), np.ones((21, 21), np.uint8)) == 0
        assert np.mean(comp[far] != median[far]) < 0.02


def test_composite_of_fewer_frames_than_asked_and_bad_input(scenes):
    video = scenes["swing"].videos[0, :3]
    assert composite(video, n_frames=8).shape == video.shape[1:]
    with pytest.raises(InputError, match="shape"):
        composite(video[0])
    with pytest.raises(InputError, match="n_frames"):
        composite(video, n_frames=0)


# ----------------------------------------------------------------------------- motion masks
@pytest.mark.parametrize("name", list(SCENES))
def test_motion_masks_find_the_moving_arm(scenes, name):
    """Recall on the arm where the median is the background (the arm there in fewer than 35 %
    of the frames); precision away from the ghosts (at least 4 px from where the arm is in
    35 % of the frames or more), up to 2 px (blur widens a change)."""
    scene = scenes[name]
    for v in range(2):
        truth = scene.masks[v]
        found = motion_masks(scene.videos[v])
        assert found.shape == truth.shape and found.dtype == bool
        cover = truth.mean(axis=0)
        rare = (cover < 0.35)[None]
        recall = (found & truth & rare).sum() / (truth & rare).sum()
        ghosts = cv2.dilate((cover >= 0.35).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        near = np.stack([cv2.distanceTransform((~t).astype(np.uint8), cv2.DIST_L2, 5) <= 2
                         for t in truth])
        judged = found & ~ghosts[None]
        precision = (judged & near).sum() / judged.sum()
        assert recall > 0.8 and precision > 0.65, f"{name} view {v}: {recall=:.2f}" \
                                                  f" {precision=:.2f}"


def test_motion_masks_of_a_static_video_are_empty(scenes):
    scene = scenes["reach"]
    assert not motion_masks(_static(scene)).any()
    noisy = motion_masks(_static(scene, noise=0.02))
    assert noisy.mean() < 1e-3


def test_motion_masks_bad_input():
    with pytest.raises(InputError, match="shape"):
        motion_masks(np.zeros((4, 5)))
    with pytest.raises(InputError, match="NaN"):
        motion_masks(np.full((3, 8, 8), np.nan))
    with pytest.raises(InputError, match="255"):
        motion_masks(np.zeros((3, 8, 8), np.uint8))
    with pytest.raises(InputError, match="threshold"):
        motion_masks(np.zeros((3, 8, 8)), threshold=0.0)
    with pytest.raises(InputError, match="frames"):
        motion_masks(np.zeros((3, 8, 8)), frames=(2, 4))
    with pytest.raises(InputError, match=r"\[0, 1\]"):  # a log-ratio of negatives is NaN
        motion_masks(np.full((3, 8, 8), -0.2))


def test_motion_masks_of_some_frames_are_those_of_the_whole_video(scenes):
    """``frames``: only those frames' masks, against the whole video's background."""
    video = scenes["reach"].videos[0]
    assert np.array_equal(motion_masks(video, frames=(1, 3)), motion_masks(video)[1:3])


def test_a_background_made_once_gives_what_each_function_makes_alone(scenes):
    """``background=``: the annotator makes it once per video for the composite, the masks
    and the clicks; a background of another size is refused."""
    video = scenes["swing"].videos[1]
    still = background(video)
    assert still.shape == video.shape[1:] and still.dtype == np.float32
    assert np.array_equal(composite(video, background=still), composite(video))
    assert np.array_equal(motion_masks(video, frames=(2, 6), background=still),
                          motion_masks(video, frames=(2, 6)))
    assert np.array_equal(propose_clicks(video, background=still), propose_clicks(video))
    assert motion_masks(video, frames=(0, 1)).any()
    assert not motion_masks(video, frames=(0, 1), background=video[0]).any()  # it is used
    with pytest.raises(InputError, match="background"):
        motion_masks(video, background=still[:-1])
    with pytest.raises(InputError, match="finite"):  # one NaN would empty every mask
        motion_masks(video, background=np.where(np.arange(still.size).reshape(still.shape)
                                                == 0, np.nan, still))


# ----------------------------------------------------------------------------- clicks
@pytest.mark.parametrize("name", list(SCENES))
def test_clicks_lie_inside_the_arm(scenes, name):
    scene = scenes[name]
    for v in range(2):
        truth = scene.masks[v]
        for frames, n in ((None, 3), ((4, 11), 4)):
            clicks = propose_clicks(scene.videos[v], frames, n)
            assert clicks.dtype == np.float64 and clicks.ndim == 2 and clicks.shape[1] == 3
            assert 1 <= len(clicks) <= n
            x, y, f = clicks.T.astype(int)
            assert np.array_equal(clicks, np.stack([x, y, f], 1).astype(float))  # whole pixels
            lo, hi = frames or (0, FRAMES)
            assert np.all((lo <= f) & (f < hi)) and len(set(f)) == len(f)
            assert np.all(np.diff(f) > 0)  # in frame order
            inside = truth[f, y, x]
            assert inside.all(), f"{name} view {v} {frames}: {clicks[~inside]} outside the arm"


def test_clicks_on_a_static_video_raise(scenes):
    with pytest.raises(InputError, match="nothing moves in frames 2–5"):
        propose_clicks(_static(scenes["curl"], noise=0.02), frames=(2, 6))


def test_clicks_bad_range(scenes):
    video = scenes["curl"].videos[0]
    for frames in ((5, 5), (-1, 4), (0, FRAMES + 1)):
        with pytest.raises(InputError, match="frames"):
            propose_clicks(video, frames)
    with pytest.raises(InputError, match="`n`"):
        propose_clicks(video, n=0)


# ----------------------------------------------------------------------------- polygons
def _check_polygons(prox, dist, shape, b2d, label):
    """Polygons well formed and apart; the truth base inside/near the proximal one and the tip
    inside/near the distal one (≤ 3 px) in ≥ 90 % of frames, and at least 2 px inside in ≥ 90 %
    of frames; neither end ever nearer the other polygon."""
    H, W = shape
    for poly in (prox, dist):
        assert poly.dtype == np.float64 and poly.ndim == 2 and poly.shape[1] == 2
        assert len(poly) >= 3
        assert np.all((poly >= 0) & (poly <= [W - 1, H - 1]))
    assert not np.any(_filled(prox, shape) & _filled(dist, shape)), label
    assert all(_signed(dist, p) < 0 for p in prox) and all(_signed(prox, p) < 0 for p in dist)
    base, tip = b2d[:, 0], b2d[:, -1]
    base_in = np.mean([_signed(prox, p) >= -3 for p in base])
    tip_in = np.mean([_signed(dist, p) >= -3 for p in tip])
    assert base_in >= 0.9 and tip_in >= 0.9, f"{label}: {base_in=:.2f} {tip_in=:.2f}"
    # With room: the backbone's ends (trimmed, from noisy silhouettes) are not the truth's.
    assert np.mean([_signed(prox, p) >= 2 for p in base]) >= 0.9, label
    assert np.mean([_signed(dist, p) >= 2 for p in tip]) >= 0.9, label
    assert all(_away(prox, p) < _away(dist, p) for p in base), label
    assert all(_away(dist, p) < _away(prox, p) for p in tip), label
    return base_in, tip_in


@pytest.mark.parametrize("name", list(SCENES))
def test_polygons_hold_the_base_and_the_tip(scenes, name):
    scene = scenes[name]
    for v in range(2):
        prox, dist = propose_polygons(scene.masks[v])
        _check_polygons(prox, dist, scene.masks.shape[-2:], scene.backbone2d[v],
                        f"{name} view {v}")


def test_polygons_from_empty_and_noisy_silhouettes(scenes):
    """Frames empty, debris beside the arm, a frame with half the arm missing, salt noise:
    the proposal is unchanged in what it must hold."""
    scene = scenes["reach"]
    rng = np.random.default_rng(3)
    masks = scene.masks[0].copy()
    T, H, W = masks.shape
    masks[[2, 9]] = False  # nothing segmented
    debris = masks[5].astype(np.uint8)
    cv2.circle(debris, (30, 30), 8, 1, -1)  # apart from the arm
    masks[5] = debris.astype(bool)
    half = np.argwhere(masks[7])
    masks[7][tuple(half[half[:, 1] > np.median(half[:, 1])].T)] = False  # half the arm lost
    masks[12] |= rng.random((H, W)) < 0.003  # salt
    prox, dist = propose_polygons(masks)
    _check_polygons(prox, dist, (H, W), scene.backbone2d[0], "noisy")


def test_polygons_reject_empty_silhouettes_and_bad_input():
    with pytest.raises(InputError, match="empty"):
        propose_polygons(np.zeros((5, 40, 50), bool))
    specks = np.zeros((5, 40, 50), bool)
    specks[:, 20, 20] = True
    with pytest.raises(InputError, match="under 3 px"):
        propose_polygons(specks)
    with pytest.raises(InputError, match="shape"):
        propose_polygons(np.zeros((40, 50), bool))
    masks = np.zeros((3, 40, 50), bool)
    masks[:, 10:14, 5:45] = True
    for margin in (-1.0, np.inf, np.nan):
        with pytest.raises(InputError, match="margin"):
            propose_polygons(masks, margin=margin)


def test_polygons_of_a_blob_cannot_be_told_apart():
    masks = np.zeros((4, 40, 50), bool)
    masks[:, 18:23, 20:25] = True
    with pytest.raises(InputError, match="same place"):
        propose_polygons(masks)


def test_polygons_of_a_still_tapered_shape_put_the_base_at_the_thick_end():
    """Neither end moves: the thicker end is the base."""
    masks = np.zeros((4, 60, 120), bool)
    for t in range(4):
        canvas = np.zeros((60, 120), np.uint8)
        cv2.fillPoly(canvas, [np.array([[10, 20], [10, 40], [110, 31], [110, 29]], np.int32)], 1)
        masks[t] = canvas.astype(bool)
    prox, dist = propose_polygons(masks, margin=4.0)
    assert _signed(prox, (12, 30)) >= 0 > _signed(dist, (12, 30))
    assert _signed(dist, (108, 30)) >= 0 > _signed(prox, (108, 30))
