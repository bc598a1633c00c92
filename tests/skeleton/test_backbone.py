"""Ordered backbone curves (paper §3.2.2): accuracy on the synthetic benchmark, clutter,
real worm silhouettes, flags, vmap/jit consistency, and the walk at dead ends."""


import logging
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.measure

from octojax.errors import InputError
from octojax.metrics import curve_distances, curve_errors, end_to_end_error
from octojax.skeleton import (
    FLAGS,
    BackboneParams,
    describe_flags,
    skeletal_points_from_masks,
    trace_backbone,
    track_backbones,
)
from octojax.skeleton.backbone import _walk, pad_polygon
from octojax.synth.clutter import add_clutter
from octojax.synth.scene import make_scene


@pytest.fixture(scope="module")
def scenes():
    """Each preset, 2 views × 3 frames at 640×480 (seed 3: not the seed the defaults were
    chosen on), with skeletal points (one Poisson stack for all, so one compilation)."""
    made = {p: make_scene(p, "easy", views=2, frames=3, seed=3) for p in ("reach", "curl", "swing")}
    masks = np.stack([s.masks for s in made.values()])  # (3, 2, 3, H, W)
    points = np.asarray(skeletal_points_from_masks(masks))
    return {p: (s, list(points[i])) for i, (p, s) in enumerate(made.items())}


def run(scene, points, clutter):
    curves, truths = [], []
    for v in range(2):
        pts, masks = points[v], scene.masks[v]
        if clutter:  # debris strokes beside the arm, short branches, speckle
            pts, masks = add_clutter(pts, masks, np.random.default_rng(v))
            assert pts.sum() > points[v].sum()
        ann = scene.annotations[v]
        bb = track_backbones(pts, masks, ann.proximal_polygon, ann.distal_polygon)
        assert np.asarray(bb.valid).all()
        assert bb.curve.shape == (3, 100, 2)
        curves += list(np.asarray(bb.curve))
        truths += list(scene.backbone2d[v])
    return curves, truths


@pytest.mark.parametrize("preset", ["reach", "curl", "swing"])
@pytest.mark.parametrize("clutter", [False, True])
def test_synthetic_backbones_within_bounds(scenes, preset, clutter):
    """Issue 5's bounds: median ≤ 1 px, p95 ≤ 2.5 px, coverage ≥ 95 %, order base → tip."""
    curves, truths = run(*scenes[preset], clutter)
    d = np.concatenate([curve_distances(c, t) for c, t in zip(curves, truths, strict=True)])
    errors = [curve_errors(c, t) for c, t in zip(curves, truths, strict=True)]
    assert np.median(d) <= 1.0 and np.percentile(d, 95) <= 2.5, (np.median(d), np.percentile(d, 95))
    assert min(e["coverage"] for e in errors) >= 0.95, [e["coverage"] for e in errors]
    assert all(e["ordered"] for e in errors)


@pytest.mark.parametrize("preset", ["reach", "curl", "swing"])
@pytest.mark.parametrize("clutter", [False, True])
def test_synthetic_base_within_3px(scenes, preset, clutter):
    curves, truths = run(*scenes[preset], clutter)
    base = [curve_errors(c, t)["base"] for c, t in zip(curves, truths, strict=True)]
    assert max(base) <= 3.0, base


def test_swapped_polygons_reverse_the_order(scenes):
    scene, points = scenes["reach"]
    ann = scene.annotations[0]
    fwd = trace_backbone(points[0][1], scene.masks[0, 1], ann.proximal_polygon, ann.distal_polygon)
    rev = trace_backbone(points[0][1], scene.masks[0, 1], ann.distal_polygon, ann.proximal_polygon)
    np.testing.assert_allclose(np.asarray(rev.curve)[::-1], np.asarray(fwd.curve), atol=0.5)


def test_empty_and_tiny_inputs_are_flagged_not_numbers(caplog):
    mask = np.zeros((40, 50), bool)
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    bb = trace_backbone(mask, mask, square, square + 30)
    assert describe_flags(int(bb.flags)) == ["empty"]
    assert not np.asarray(bb.valid).any() and np.isnan(np.asarray(bb.curve)).all()
    mask[20, 5:7] = True  # a 2-pixel speck: pruned away, so empty again
    assert describe_flags(int(trace_backbone(mask, mask).flags)) == ["empty"]
    mask[20, 10:40] = True  # a 30-pixel stroke: shorter than min_length
    # a new value of a float field reuses the compiled kernel (traced, not static)
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        bb = trace_backbone(mask, mask, square, square + 30, BackboneParams(min_length=40.0))
    assert int(bb.flags) & FLAGS["short"] and not np.asarray(bb.valid).any()
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert not [c for c in compiled if "_trace" in c], compiled
    with pytest.raises(InputError, match="both polygons"):
        trace_backbone(mask, mask, square, None)
    with pytest.raises(InputError, match="polygon"):
        pad_polygon(np.zeros((2, 2)))


@pytest.mark.parametrize("field, value", [
    ("prune_length", -1), ("prune_length", 2.0), ("th_dist", 0.0), ("th_dist", 0.5),
    ("th_dist", math.inf), ("gap_dist", 2.0), ("gap_dist", math.inf), ("max_turn", 0.0),
    ("max_turn", 181.0), ("history", 0), ("gap_turn", -5.0), ("max_points", 0),
    ("n_starts", 0), ("n_points", 1), ("n_basis", 3), ("n_basis", 4096), ("n_basis", 48.0),
    ("smoothing", 0.0), ("smoothing", math.nan), ("min_length", -1.0), ("reach", -1.0),
    ("min_used", 1.5), ("max_jump", 0.0)])
def test_bad_params_name_the_field(field, value):
    BackboneParams()  # the defaults are valid
    with pytest.raises(InputError, match=f"BackboneParams.{field} must be"):
        BackboneParams(**{field: value})


def tube(shape, centre_line, radius):
    mask = np.zeros(shape, np.uint8)
    cv2.polylines(mask, [np.round(centre_line).astype(np.int32)], False, 1, 2 * radius + 1)
    return mask > 0


def small_case(shift):
    """A bent tube in a 64×96 image, shifted by ``shift`` px, with end polygons."""
    t = np.linspace(0, 1, 60)
    line = np.stack([12 + 70 * t + shift, 30 + 18 * np.sin(2.5 * t) - 8 * t], -1)
    mask = tube((64, 96), line, 4)
    box = np.array([[-9, -9], [9, -9], [9, 9], [-9, 9]], float)
    return mask, box + line[0], box + line[-1]


def test_vmap_over_views_and_frames_equals_loop():
    cases = [[small_case(s) for s in (0, 2)], [small_case(s) for s in (1, 3)]]  # (V=2, T=2)
    masks = np.array([[c[0] for c in row] for row in cases])
    pts = skeletal_points_from_masks(masks.reshape(-1, 64, 96)).reshape(masks.shape)
    prox = np.array([pad_polygon(row[0][1]) for row in cases])  # per view (first frame's)
    dist = np.array([pad_polygon(row[0][2]) for row in cases])
    params = BackboneParams(max_points=96, n_starts=1)

    def one(p, m, a, b):
        return trace_backbone(p, m, a, b, params)

    batched = jax.vmap(jax.vmap(one, in_axes=(0, 0, None, None)))(pts, masks, prox, dist)
    for v in range(2):
        for f in range(2):
            single = one(pts[v, f], masks[v, f], prox[v], dist[v])
            np.testing.assert_allclose(np.asarray(batched.curve[v, f]),
                                       np.asarray(single.curve), atol=1e-4)
            assert int(batched.flags[v, f]) == int(single.flags)
            assert np.asarray(single.valid).all()


def test_worm_backbones_inside_end_to_end_and_stable(shared_data):
    """Frames 40–99 of the WormTracer sample: the worm crawls, then coils (from frame 66)."""
    frames = range(40, 100)
    masks = []
    for i in frames:
        m = cv2.imread(str(shared_data / "worm_wormtracer" / "masks" / f"WT{i:04d}.png"), 0) > 127
        label = skimage.measure.label(m)  # keep the largest component (debris blobs)
        masks.append(label == np.argmax(np.bincount(label.ravel())[1:]) + 1)
    masks = np.array(masks)
    # no polygons: one animal, oriented by the temporal prior
    bb = track_backbones(skeletal_points_from_masks(masks), masks, temporal=True)
    curves = np.asarray(bb.curve)
    assert np.asarray(bb.valid).all()
    coiled = np.array([bool(int(f) & FLAGS["coiled"]) for f in bb.flags])
    holes = np.array([skimage.measure.euler_number(m, connectivity=2) < 1 for m in masks])
    np.testing.assert_array_equal(coiled, holes)
    assert 0 < coiled.sum() < len(masks)
    H, W = masks.shape[1:]
    for f in np.nonzero(~coiled)[0]:
        c = curves[f]
        ix = np.clip(np.round(c[:, 0]).astype(int), 0, W - 1)
        iy = np.clip(np.round(c[:, 1]).astype(int), 0, H - 1)
        assert masks[f][iy, ix].mean() >= 0.99  # inside the silhouette
        # end to end (the curve ends at the end caps' centres)
        assert end_to_end_error(c, masks[f]) <= 12.0
    ok = ~coiled[1:] & ~coiled[:-1]
    change = np.linalg.norm(curves[1:] - curves[:-1], axis=-1).mean(-1)[ok]
    assert np.percentile(change, 95) <= 3.0  # no jumps, and no head/tail flips


def _walk_line(points, band=(15, 25), size=(40, 80)):
    """Walk `_walk` from the first two of ``points`` (x, y) through a silhouette band of rows
    ``band``; returns the walked points (in order) and whether a gap was bridged."""
    params = BackboneParams()
    R = math.ceil(params.gap_dist)
    H, W = size
    pts = np.asarray(points, np.int32)
    index = np.full((H + 2 * R, W + 2 * R), -1, np.int32)
    index[pts[:, 1] + R, pts[:, 0] + R] = np.arange(len(pts))
    inside = np.zeros_like(index, bool)
    inside[band[0] + R:band[1] + R, R:W + R] = True
    path, count, _, gap = _walk(0, 1, jnp.zeros(len(pts), bool), jnp.asarray(pts),
                                jnp.asarray(index), jnp.asarray(inside), params)
    return [tuple(pts[k]) for k in np.asarray(path)[:int(count)]], bool(gap)


def test_dead_end_steps_back_and_bridges_along_the_stroke():
    # a stroke along y = 20 with a 7 px gap after x = 36, where a 3-point stub turns off at
    # 45°: the walk runs into the stub, finds nothing ahead of its end within gap_turn, and
    # must step back (history = 3 points) and bridge from the stroke to x = 44 — without the
    # stub's points on the curve
    main = [(x, 20) for x in range(5, 37)] + [(x, 20) for x in range(44, 71)]
    stub = [(37, 19), (38, 18), (39, 17)]
    walked, gap = _walk_line(main + stub)
    assert gap
    assert walked == main
    assert not set(stub) & set(walked)


def test_no_bridge_back_at_the_true_end():
    # the stroke ends at x = 40; a point left beside it (39, 21) lies within gap_turn of the
    # stroke seen from 3 points back, but not farther ahead than the end: the walk stops
    main = [(x, 20) for x in range(5, 41)]
    walked, gap = _walk_line(main + [(39, 21)])
    assert walked == main
    assert not gap
