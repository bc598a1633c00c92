"""Edge cases of the backbone stage: inputs a researcher could plausibly give that used to
give a silently wrong curve, a raw traceback or a misleading flag (one test per defect)."""

import math

import cv2
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.skeleton import (
    BackboneParams,
    describe_flags,
    skeletal_points_from_masks,
    trace_backbone,
    track_backbones,
)
from octojax.skeleton.backbone import pad_polygon

SHAPE = (64, 96)
BOX = np.array([[-9, -9], [9, -9], [9, 9], [-9, 9]], float)


def tube(centre_line, radius=4, shape=SHAPE):
    mask = np.zeros(shape, np.uint8)
    cv2.polylines(mask, [np.round(centre_line).astype(np.int32)], False, 1, 2 * radius + 1)
    return mask > 0


def bent_line(shift=(0.0, 0.0)):
    t = np.linspace(0, 1, 60)
    return np.stack([12 + 70 * t + shift[0], 30 + 18 * np.sin(2.5 * t) - 8 * t + shift[1]], -1)


@pytest.fixture(scope="module")
def arm():
    """A bent tube in a 64×96 image: (points, mask, proximal, distal)."""
    line = bent_line()
    mask = tube(line)
    points = np.asarray(skeletal_points_from_masks(mask[None]))[0]
    return points, mask, BOX + line[0], BOX + line[-1]


def test_trace_backbone_checks_its_shapes(arm):
    """Defect: trace_backbone took any shapes — a (1, H, W) frame (one frame sliced with [i:i+1])
    failed with "too many values to unpack", a points/mask shape mismatch with a raw JAX
    broadcasting error."""
    points, mask, prox, dist = arm
    with pytest.raises(InputError, match=r"trace_backbone.*one shape \(H, W\).*\(1, 64, 96\)"):
        trace_backbone(points[None], mask[None], prox, dist)
    with pytest.raises(InputError, match=r"trace_backbone.*\(64, 96\) and \(64, 90\)"):
        trace_backbone(points, mask[:, :90], prox, dist)


def test_previous_curve_shape_is_checked(arm):
    """Defect: a temporal prior ``previous`` of another length than ``n_points`` (a curve
    resampled elsewhere) failed with a raw JAX broadcasting error."""
    points, mask, prox, dist = arm
    with pytest.raises(InputError, match=r"previous.*\(100, 2\).*\(50, 2\)"):
        trace_backbone(points, mask, prox, dist, previous=np.zeros((50, 2)))


def test_non_finite_polygon_is_rejected(arm):
    """Defect: a polygon with NaN vertices (a missing annotation read from a file) gave a
    curve reported valid with no flag at all: every distance to it was NaN, so the base /
    tip reach tests were False (no ``base_not_reached``) and the base → tip orientation was
    arbitrary."""
    points, mask, prox, dist = arm
    bad = prox.copy()
    bad[1] = np.nan
    with pytest.raises(InputError, match="polygon.*finite"):
        trace_backbone(points, mask, bad, dist)
    with pytest.raises(InputError, match="polygon.*finite"):
        pad_polygon(np.where(np.isfinite(bad), bad, np.inf))


def test_few_output_points_keep_the_ends(arm):
    """Defect: the dense curve that is trimmed and resampled had only 8 · n_points points,
    so with few output points (n_points = 2: just base and tip) the ends were quantised to
    the dense spacing — the base and tip moved ≈ 3 px inwards along the arm and the length
    fell from 74.2 to 67.0 px, with no flag."""
    points, mask, prox, dist = arm
    full = trace_backbone(points, mask, prox, dist)
    for n in (2, 5, 20):
        few = trace_backbone(points, mask, prox, dist, BackboneParams(n_points=n))
        assert np.asarray(few.valid).all()
        np.testing.assert_allclose(np.asarray(few.curve)[[0, -1]],
                                   np.asarray(full.curve)[[0, -1]], atol=0.3)
        assert float(few.length) == pytest.approx(float(full.length), abs=0.3)


def test_th_dist_must_reach_diagonal_neighbours():
    """Defect: th_dist in [1, √2) was accepted, but the diagonal neighbours of an 8-connected
    stroke are √2 px apart: on a straight arm along the image diagonal the walk found no
    second point and the frame came back invalid (``short``); on a bent arm every diagonal
    step was "bridged" (``gap_bridged``) and 44 % of the stroke was skipped."""
    for value in (1.0, 1.2, 1.414):
        with pytest.raises(InputError, match="BackboneParams.th_dist must be finite and ≥ 1"):
            BackboneParams(th_dist=value)
    t = np.linspace(0, 1, 60)
    line = np.stack([10 + 50 * t, 8 + 50 * t], -1)  # along the diagonal
    mask = tube(line, 3)
    points = np.asarray(skeletal_points_from_masks(mask[None]))[0]
    bb = trace_backbone(points, mask, BOX + line[0], BOX + line[-1],
                        BackboneParams(th_dist=math.sqrt(2)))
    assert np.asarray(bb.valid).all()
    assert describe_flags(int(bb.flags)) == []


def test_temporal_tracking_recovers_after_a_jump():
    """Defect: with ``temporal=True`` the stroke points farther than ``max_jump`` from the
    last valid curve were ignored even when that left none: once the arm moved more than
    ``max_jump`` between two frames (or the first valid frame was debris), every later frame
    came back invalid (``short``) for the rest of the recording, as the prior never updated.
    Now such a frame is traced afresh and flagged ``jump``; the frames after it are normal."""
    t = np.linspace(0, 1, 50)

    def arm(dy):  # a bent arm in a 96×128 image, dy px lower
        return tube(np.stack([10 + 60 * t, 20 + dy + 10 * np.sin(2 * t)], -1), 3, (96, 128))

    masks = np.stack([arm(0), arm(0), arm(50), arm(50)])  # moves 50 px > max_jump = 40 px
    points = np.asarray(skeletal_points_from_masks(masks))
    prox = np.array([[-5, 5], [20, 5], [20, 90], [-5, 90]], float)
    for polygons in ((None, None), (prox, prox + [60, 0])):
        bb = track_backbones(points, masks, *polygons, temporal=True)
        flags = [describe_flags(int(f)) for f in bb.flags]
        assert np.asarray(bb.valid).all(), flags
        assert "jump" in flags[2] and "jump" not in flags[3], flags
        assert not {"short", "jump"} & set(flags[0] + flags[1]), flags
        direction = np.sign(np.asarray(bb.curve[:, -1, 0] - bb.curve[:, 0, 0]))
        assert (direction == direction[0]).all()  # no base/tip flip at the jump


def test_empty_recording_is_an_input_error():
    """Defect: track_backbones on zero frames (an empty slice of a recording) failed with a
    raw IndexError from inside JAX."""
    empty = np.zeros((0,) + SHAPE, bool)
    with pytest.raises(InputError, match=r"track_backbones.*at least one frame"):
        track_backbones(empty, empty)


def test_no_jump_flag_on_an_empty_frame(arm):
    """Defect: under ``temporal=True`` an empty frame (the arm out of view) was flagged
    ``jump`` beside ``empty``: the jump test compared the previous curve with the meaningless
    fit made from no points."""
    points, mask, prox, dist = arm
    points = np.stack([points, np.zeros_like(points), points])
    masks = np.stack([mask, np.zeros_like(mask), mask])
    bb = track_backbones(points, masks, prox, dist, temporal=True)
    assert [describe_flags(int(f)) for f in bb.flags] == [[], ["empty"], []]
