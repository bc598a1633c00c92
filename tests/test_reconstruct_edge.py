"""Edge cases of the 3D reconstruction (§3.3): gaps, occlusion, cheirality, degenerate rigs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_reconstruct import _relative_errors, _setup

from octojax.geometry import depth, fundamental_from_projections, match_curves, project
from octojax.reconstruct import FLAGS, describe_flags, reconstruct


def test_matches_across_a_gap_of_the_other_curve_stay_on_it():
    """An invalid point inside curve 2 (a NaN, a point beyond the lens fold) or an occluded
    tip: a position between the valid vertices next to the gap must not interpolate towards
    the zeroed placeholder of the invalid one (hundreds of pixels off)."""
    _, rig, x = _setup("reach", frames=2)
    F = fundamental_from_projections(rig.P[0], rig.P[1])
    match_jit = jax.jit(match_curves)  # as reconstruct runs it (one compilation, not op by op)
    for gap in (np.arange(100) == 50, np.arange(100) >= 60):
        match = match_jit(F, x[0, 0], x[1, 0], None, ~gap)
        ok = np.asarray(match.valid)
        d = np.linalg.norm(np.asarray(match.points) - x[1, 0], axis=-1)
        assert ok[:55].all() and d[ok].max() < 1.0, (d[ok].max(), np.argmax(np.where(ok, d, 0)))


@pytest.mark.parametrize("gap", ["hole", "occluded_tip"])
def test_a_gap_in_one_view_leaves_the_curve_accurate(gap):
    m, rig, x = _setup("reach", frames=2)
    x, valid = x.copy(), np.ones(x.shape[:-1], bool)
    if gap == "hole":
        x[0, :, 50] = np.nan  # the reference is then view 1 (more valid points)
    else:
        valid[1, :, 60:] = False
    result = reconstruct(rig, x, valid)
    err = _relative_errors(result, m.backbone)
    assert np.all(np.asarray(result.valid)), np.asarray(result.valid).mean(1)
    assert err.max() < 0.5, err.max()
    assert not np.any(np.asarray(result.flags) & FLAGS["high_error"])


def test_points_behind_a_camera_do_not_count():
    """View 1 sees the arm reflected through camera 0's centre: in view 0 it has the same
    pixels, so every match is epipolar-consistent and reprojects exactly — but the rays meet
    behind camera 0. No such point may be triangulated."""
    m, rig, x = _setup("reach", frames=2)
    C0 = np.asarray(rig.cameras.center)[0]
    mirrored = 2 * C0 - m.backbone
    assert np.all(np.asarray(depth(rig.P[0], mirrored)) < 0)
    curves = np.stack([x[0], np.asarray(project(rig.P[1], jnp.asarray(mirrored)))])
    result = reconstruct(rig, curves, np.ones(curves.shape[:-1], bool))
    assert not np.any(np.asarray(result.valid))
    assert np.all(np.asarray(result.flags) & FLAGS["few_matches"])
    assert np.all(np.isnan(np.asarray(result.points)))


def _narrow_rig(rig, baseline):
    """Camera 0 of ``rig`` and a copy of it moved ``baseline`` mm sideways."""
    from octojax.geometry import Camera, Rig

    c = jax.tree.map(lambda a: a[0], rig.cameras)
    moved = c.translation + jnp.array([baseline, 0.5 * baseline, 0.0])
    return Rig.from_cameras([Camera(c.focal, c.principal, c.rotation, c.translation, c.skew),
                             Camera(c.focal, c.principal, c.rotation, moved, c.skew)])


@pytest.mark.parametrize("baseline", [0.0, 2.0])
def test_nearly_coincident_cameras_are_flagged_not_triangulated(baseline):
    """Rays from cameras 2 mm apart at 400 mm meet at 0.3°: 0.5 px of noise moves the points
    by more than the arm's length, yet two views reproject exactly. Identical cameras (F = 0)
    leave the depth undetermined. Neither may give numbers."""
    m, rig, _ = _setup("reach", frames=2)
    narrow = _narrow_rig(rig, baseline)
    x = np.moveaxis(np.asarray(narrow.project(jnp.asarray(m.backbone))), 2, 0)
    x = x + np.random.default_rng(0).normal(scale=0.5, size=x.shape)
    result = reconstruct(narrow, x, np.ones(x.shape[:-1], bool))
    flags = np.asarray(result.flags)
    assert not np.any(np.asarray(result.valid)) and np.all(np.isnan(np.asarray(result.points)))
    assert np.all(flags & FLAGS["few_matches"]) and np.all(flags & FLAGS["narrow_rays"]), flags
    # a 40 mm baseline (6°) still reconstructs
    wide = _narrow_rig(rig, 40.0)
    x = np.moveaxis(np.asarray(wide.project(jnp.asarray(m.backbone))), 2, 0)
    result = reconstruct(wide, x, np.ones(x.shape[:-1], bool))
    assert np.all(np.asarray(result.valid)) and _relative_errors(result, m.backbone).max() < 0.5


def test_gradients_finite_at_degenerate_frames():
    """The calibration refinement differentiates through every frame, failed ones included:
    a view with no valid point, a curve of one repeated point, a match behind a camera."""
    m, rig, x = _setup("reach", frames=3)
    x, valid = x.copy(), np.ones(x.shape[:-1], bool)
    valid[1, 0] = False
    x[1, 1] = x[1, 1, 30]
    mirrored = 2 * np.asarray(rig.cameras.center)[0] - m.backbone[2]
    x[1, 2] = np.asarray(project(rig.P[1], jnp.asarray(mirrored)))
    cams = rig.cameras

    def loss(translation):
        moved = type(rig)(cams.__class__(cams.focal, cams.principal, cams.rotation, translation,
                                         cams.skew, cams.distortion))
        out = reconstruct(moved, x, valid)
        ok = jnp.all(jnp.isfinite(out.points), axis=(-2, -1))
        err = out.reprojection_error
        return (jnp.sum(jnp.where(ok[:, None, None], out.points, 0.0) ** 2)
                + jnp.sum(jnp.where(jnp.isfinite(err), err, 0.0)))

    g = jax.grad(loss)(cams.translation)
    assert np.all(np.isfinite(np.asarray(g)))


def _shifted_view_errors(preset, bad, seed=0, shift=25.0):
    """Four views, view ``bad``'s 2D curve moved ``shift`` px (a mistraced or miscalibrated
    view): the errors (frames, N) as % of the arm's length, and the validity."""
    m, rig, x = _setup(preset, views=4, frames=4, seed=seed)
    x = x.copy()
    if bad is not None:
        x[bad] += shift * np.array([1.0, 0.6]) / np.hypot(1.0, 0.6)
    result = reconstruct(rig, x, np.ones(x.shape[:-1], bool))
    return _relative_errors(result, m.backbone), np.asarray(result.valid), result


@pytest.mark.parametrize("preset, bad", [("reach", 2), ("curl", 3), ("reach", 0), ("swing", 1)])
def test_one_shifted_view_of_four_is_outvoted(preset, bad):
    """A point that misses a backbone is triangulated again without each view in turn; a
    version still triangulated from three views is scored over those three, so the one bad
    view is outvoted instead of judging its own removal. A view left out of most points is
    then left out of the frame (triangulated again from the other three, which alone judge
    the reprojection error; flag ``view_outvoted``, ``matched`` names the view), and a view
    that another reference outvotes is not made the reference (a shifted reference matches
    wrong points in every other view). Before (seed 0): the median point 0.002 / 0.002 /
    0.15 / 0.45 % of the arm off, 3–46 % of the points more than 1 % off, 18–56 % of them
    valid (the 25 px offset counted in every point's RMS, 12.5 px over four views), the
    worst valid point 0.05 / 0.86 / 5.3 / 7.2 % off; the last two with the shifted view as
    the reference in some frames."""
    err, valid, result = _shifted_view_errors(preset, bad)
    flags, matched = np.asarray(result.flags), np.asarray(result.matched)
    assert np.median(err) < 0.05, np.median(err)
    assert np.mean(err > 1.0) < 0.02, np.mean(err > 1.0)
    assert valid.mean() > 0.9 and err[valid].max() < 1.5, (valid.mean(), err[valid].max())
    assert np.all(np.asarray(result.reference) != bad), result.reference
    # (where the arm runs along the shift, most of the shifted curve overlaps the true one, and
    # the view is outvoted at its ends only: reach's view 0 in frames 2 and 3)
    out = (flags & FLAGS["view_outvoted"]) != 0
    assert out.sum() >= 2, [describe_flags(f) for f in flags]
    assert np.all(matched[out, bad] < 0.5) and np.all(np.delete(matched, bad, 1) > 0.7), matched


def test_four_clean_views_stay_accurate():
    """The leave-one-out scoring leaves clean views alone (the same shapes as above)."""
    for preset in ("reach", "swing"):
        err, valid, result = _shifted_view_errors(preset, None)
        assert valid.all() and err.max() < 0.6, (preset, err.max())
        assert not np.any(np.asarray(result.flags) & FLAGS["view_outvoted"]), preset


def test_a_curve_piled_onto_one_point_is_no_view():
    """A view whose 2D backbone is one point repeated (a tracker that lost the arm) is left
    out as missing; with two views the frame fails (``too_few_views``). Before, a frame of one
    repeated point per view came out valid: a "curve" 0.0003 mm long, every point valid."""
    m, rig, x = _setup("reach", views=4, frames=4, seed=0)  # the shapes above: one compile
    x = x.copy()
    x[:, 1] = x[:, 1, 50:51] + 0.4 * np.arange(100)[:, None] / 100  # 0.4 px in all
    x[2, 2] = x[2, 2, 50]  # frame 2: view 2 only
    valid = np.ones(x.shape[:-1], bool)
    out = reconstruct(rig, x, valid)
    flags = np.asarray(out.flags)
    assert not flags[0] & FLAGS["view_missing"], describe_flags(flags[0])
    assert flags[1] & FLAGS["too_few_views"] and not np.asarray(out.valid[1]).any()
    assert flags[2] & FLAGS["view_missing"] and not flags[2] & FLAGS["too_few_views"]
    err = _relative_errors(out, m.backbone)
    assert np.median(err[2]) < 0.5, np.median(err[2])
    two = reconstruct(type(rig).from_cameras([rig[0], rig[1]]), x[:2, :2], valid[:2, :2])
    assert np.asarray(two.flags)[1] & FLAGS["too_few_views"]
