"""Kinematics of 3D backbones (octojax.analysis) against analytic curves and the synthetic reach.

Sections: arc length; curvature and torsion of a helix, a circle and a line (noise-free and
with a little noise); the bend point of a noisy synthetic reach against its truth; NaN
frames and points; jit / per-frame agreement; gradients (against finite differences); input
errors. The reach uses movement seed 7, which the defaults were not chosen on (seeds 1–4).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from octojax.analysis import (
    FLAGS,
    KinematicsParams,
    arc_length,
    bend_point,
    curvature_torsion,
    describe_flags,
    fit_curve,
    kinematics,
    time_derivative,
)
from octojax.errors import InputError
from octojax.synth import make_movement

END_FLAGS = FLAGS["no_bend"] | FLAGS["bend_at_end"]


def helix(a=40.0, b=15.0, length=200.0, n=100):
    """Radius a, pitch 2πb, by arc length: (n, 3) points, κ, τ, s (n,)."""
    c = np.hypot(a, b)
    s = np.linspace(0.0, length, n)
    t = s / c
    return np.stack([a * np.cos(t), a * np.sin(t), b * t], -1), a / c**2, b / c**2, s


# --- arc length ----------------------------------------------------------------------------


def test_arc_length_of_a_polyline_with_gaps():
    pts, _, _, s_true = helix(n=400)
    s_full, length = arc_length(pts)
    np.testing.assert_allclose(s_full, s_true, rtol=1e-4)  # chords of a dense helix
    assert float(length) == pytest.approx(200.0, rel=1e-4)
    holed = pts.copy()
    holed[10:13] = np.nan
    valid = np.ones(400, bool)
    valid[50] = False
    s, length = arc_length(holed, valid)
    s = np.asarray(s)
    assert np.all(np.isnan(s[10:13])) and np.isnan(s[50])
    np.testing.assert_allclose(s[:10], np.asarray(s_full)[:10], rtol=1e-12)
    assert s[13] == pytest.approx(s_true[13], abs=0.01)  # the gap is bridged by a chord
    # Batched: (T, N, 3) → (T, N); a frame without points has no length.
    s, length = arc_length(np.stack([pts, np.full_like(pts, np.nan)]))
    assert s.shape == (2, 400) and np.isnan(length[1]) and np.all(np.isnan(s[1]))


def test_fit_arc_length_is_not_inflated_by_noise():
    pts, _, _, s_true = helix()
    noisy = pts + 0.5 * np.random.default_rng(0).normal(size=(8,) + pts.shape)
    fit = fit_curve(noisy)
    raw = arc_length(noisy)[1]
    assert np.all(np.asarray(raw) > 1.05 * 200.0)  # the noisy polyline is >5 % too long
    np.testing.assert_allclose(fit.length, 200.0, rtol=0.01)
    assert np.abs(np.asarray(fit.s) - s_true).max() < 2.5  # mm, tangential noise included


@pytest.mark.parametrize("n, rtol", [(12, 0.02), (30, 0.005)])
def test_curves_of_few_points_keep_their_length(n, rtol):
    """The kernel is at least 5 point spacings wide: with 0.1 L alone, a 30-point arc lost
    14 % of its length (the one-sided end fits had too few points and went NaN). A wider
    kernel smooths more: on this tight helix κ reads 16 % (12 points) and 2.7 % (30) low."""
    pts, *_ = helix(n=n)
    fit = fit_curve(pts)
    assert np.all(np.asarray(fit.valid))
    np.testing.assert_allclose(fit.length, 200.0, rtol=rtol)  # measured 1.6 %, 0.13 %


# --- curvature and torsion ----------------------------------------------------------------


def test_helix_curvature_and_torsion_within_2_percent():
    pts, k0, t0, s = helix()  # a = 40 mm, b = 15 mm: κ = 0.0219/mm, τ = 0.0082/mm
    k, t = curvature_torsion(pts)
    k, t = np.asarray(k), np.asarray(t)
    h = 0.1 * 200.0
    inner = (s >= h) & (s <= 200.0 - h)  # 20 … 180 mm of the 200 mm helix
    assert np.all(np.isfinite(k[inner])) and np.all(np.isfinite(t[inner]))
    assert np.abs(k[inner] / k0 - 1).max() < 0.02  # measured 0.93 %
    assert np.abs(t[inner] / t0 - 1).max() < 0.02  # measured 0.15 %
    # Within h/2 of the ends: NaN (end_trim); between h/2 and h: one-sided fits, still good.
    assert np.all(np.isnan(k[s < h / 2 - 1e-9])) and np.all(np.isnan(k[s > 200 - h / 2 + 1e-9]))
    assert np.nanmax(np.abs(k / k0 - 1)) < 0.02


def test_helix_with_a_little_noise():
    """0.1 mm per coordinate: curvature stays within a few %, torsion only on average (a third
    derivative over a 20 mm window: per point it is noise; a wider window would be needed)."""
    pts, k0, t0, s = helix()
    noisy = pts + 0.1 * np.random.default_rng(1).normal(size=(8,) + pts.shape)
    k, t = curvature_torsion(noisy)
    inner = np.broadcast_to((s >= 20) & (s <= 180), k.shape)
    k, t = np.asarray(k)[inner], np.asarray(t)[inner]
    assert abs(k.mean() / k0 - 1) < 0.02  # measured 0.9 %
    assert np.median(np.abs(k / k0 - 1)) < 0.03  # measured 2.0 %
    assert abs(np.nanmean(t) / t0 - 1) < 0.05  # measured 2.2 %


def test_circle_has_no_torsion():
    th = np.linspace(0.0, 1.5 * np.pi, 100)
    circle = np.stack([50 * np.cos(th), 50 * np.sin(th), np.zeros_like(th)], -1) + [1, 2, 3]
    k, t = curvature_torsion(circle)
    ok = np.isfinite(k)
    assert ok.sum() > 80
    np.testing.assert_allclose(np.asarray(k)[ok], 1 / 50, rtol=0.02)
    assert np.all(np.isfinite(np.asarray(t)[ok])) and np.abs(np.asarray(t)[ok]).max() < 1e-9
    fit = fit_curve(circle)
    assert float(fit.length) == pytest.approx(50 * 1.5 * np.pi, rel=1e-3)
    _, _, flags = bend_point(circle)  # curved evenly: no bend
    assert describe_flags(int(flags)) == ["no_bend"]


def test_straight_line_zero_curvature_nan_torsion_no_bend():
    s = np.linspace(0.0, 200.0, 100)
    line = np.stack([s, 0.5 * s, -0.2 * s], -1)
    k, t = curvature_torsion(line)
    assert np.nanmax(np.asarray(k)) < 1e-9 and np.all(np.isnan(t))
    b, xyz, flags = bend_point(line)
    assert np.isnan(b) and np.all(np.isnan(xyz)) and int(flags) == FLAGS["no_bend"]
    noisy = line + 0.5 * np.random.default_rng(2).normal(size=(8,) + line.shape)
    b, _, flags = bend_point(noisy)  # noise may look like a bend at an end: flagged too
    assert np.all(np.isnan(b)) and np.all((np.asarray(flags) & END_FLAGS) > 0)


# --- the bend point of a reach --------------------------------------------------------------


@pytest.fixture(scope="module")
def reach():
    m = make_movement("reach", n_points=100, fps=40.0, duration=1.0, seed=7)
    noisy = m.backbone + 0.5 * np.random.default_rng(0).normal(size=m.backbone.shape)
    return m, kinematics(noisy, m.time), kinematics(m.backbone, m.time)


def test_movement_truth_bend():
    m = make_movement("reach", n_points=100, fps=20.0, duration=1.0, seed=7)
    assert m.bend_s.shape == (20,) and np.all(np.diff(m.bend_s) > 0)  # base → tip
    assert m.bend_s[0] == pytest.approx(0.05 * m.length[0], rel=1e-6)
    assert m.bend_s[-1] == pytest.approx(m.length[-1], rel=1e-6)
    for preset in ("curl", "swing"):
        assert np.all(np.isnan(make_movement(preset, n_points=20).bend_s))


def test_reach_bend_point_within_3_percent_of_length(reach):
    """Truth + 0.5 mm Gaussian noise per coordinate (seeded), 40 frames of 100 points.

    The bend is measured where it lies at least ~L/4 from both ends (module docstring):
    frames whose true bend lies in [0.3 L, 0.7 L] must all have it within 3 % of L (measured
    max 2.9 %); frames in [0.25, 0.3) or (0.7, 0.75] may be flagged instead; frames where the
    true bend is within 0.1 L of the base (just formed) or of the tip (run out) must be NaN
    and flagged — there the arm is curled from its base, or straight, and the bend undefined.
    """
    m, kin, _ = reach
    u = m.bend_s / m.length
    err = (np.asarray(kin.bend_s) - m.bend_s) / m.length
    flags = np.asarray(kin.flags)
    inside = (u >= 0.3) & (u <= 0.7)
    assert inside.sum() >= 8
    assert np.all(np.isfinite(err[inside])) and np.abs(err[inside]).max() <= 0.03
    margin = ((u >= 0.25) & (u < 0.3)) | ((u > 0.7) & (u <= 0.75))
    assert np.all(np.isnan(err[margin]) | (np.abs(err[margin]) <= 0.03))
    at_ends = (u < 0.1) | (u > 0.9)
    assert at_ends.sum() >= 10
    assert np.all(np.isnan(kin.bend_s[at_ends])) and np.all((flags[at_ends] & END_FLAGS) > 0)
    # Every frame without a bend point says why; none with one carries those bits.
    assert np.all(np.isfinite(kin.bend_s) == ((flags & END_FLAGS) == 0))
    # The bend point lies on the smoothed arm, near the true one.
    k = np.flatnonzero(inside)
    true_xyz = [
        np.array(
            [
                np.interp(
                    m.bend_s[f],
                    np.r_[0, np.cumsum(np.linalg.norm(np.diff(m.backbone[f], axis=0), axis=1))],
                    m.backbone[f][:, j],
                )
                for j in range(3)
            ]
        )
        for f in k
    ]
    d = np.linalg.norm(np.asarray(kin.bend_point)[k] - np.array(true_xyz), axis=1)
    assert d.max() <= 0.03 * m.length.max()


def test_reach_noise_free_speeds_and_length(reach):
    m, _, kin = reach
    u = m.bend_s / m.length
    inside = (u >= 0.3) & (u <= 0.7)
    err = (np.asarray(kin.bend_s) - m.bend_s) / m.length
    assert np.abs(err[inside]).max() < 0.015  # measured 1.0 % (the rise is not symmetric)
    speed = np.asarray(kin.bend_speed)
    true_speed = np.gradient(m.bend_s, m.time)
    ok = np.isfinite(speed)
    assert ok.sum() >= 8 and np.all(speed[ok] > 0)
    np.testing.assert_allclose(speed[ok], true_speed[ok], rtol=0.1)
    tip = np.linalg.norm(np.gradient(m.backbone[:, -1], m.time, axis=0), axis=-1)
    np.testing.assert_allclose(kin.tip_speed, tip, rtol=1e-3, atol=0.5)
    np.testing.assert_allclose(kin.length, m.length, rtol=1e-3)  # elongation: +20 %
    assert float(kin.length[-1]) > 1.15 * float(kin.length[0])


# --- NaN, jit, vmap, gradients --------------------------------------------------------------


def test_nan_frames_and_points_stay_nan_and_flagged(reach):
    m, _, full = reach
    pts = np.array(m.backbone)
    pts[3] = np.nan  # a failed frame
    pts[18, 40:43] = np.nan  # a failed stretch
    valid = np.ones(pts.shape[:2], bool)
    valid[22, 70] = False  # a point marked invalid
    kin = kinematics(pts, m.time, valid)
    assert describe_flags(int(kin.flags[3])) == ["no_curve"]
    for name in (
        "s",
        "length",
        "position",
        "curvature",
        "torsion",
        "bend_s",
        "bend_point",
        "tip_speed",
    ):
        assert np.all(np.isnan(np.asarray(getattr(kin, name))[3])), name
    assert np.isnan(kin.tip_speed[2]) and np.isnan(kin.tip_speed[4])  # neighbours' speeds
    assert not kin.valid[3].any()
    for f, bad in ((18, slice(40, 43)), (22, slice(70, 71))):
        assert kin.flags[f] & FLAGS["gaps"]
        assert np.all(np.isnan(np.asarray(kin.curvature[f, bad])))
        assert not np.asarray(kin.valid[f, bad]).any()
        ok = np.asarray(kin.valid[f])
        np.testing.assert_allclose(kin.curvature[f][ok], full.curvature[f][ok], atol=2e-3)
        assert np.isfinite(full.bend_s[f])
        assert float(kin.bend_s[f]) == pytest.approx(float(full.bend_s[f]), abs=2.0)
    others = np.setdiff1d(np.arange(40), [2, 3, 4, 18, 22])
    np.testing.assert_allclose(kin.tip_speed[others], full.tip_speed[others], rtol=1e-9)


def test_jit_and_per_frame_agree(reach):
    m, _, kin = reach
    jitted = jax.jit(kinematics)(m.backbone, m.time)
    for name in ("s", "curvature", "torsion", "bend_s", "bend_speed", "tip_speed", "flags"):
        np.testing.assert_allclose(
            getattr(jitted, name), getattr(kin, name), rtol=1e-9, atol=1e-12, err_msg=name
        )
    f = 20  # one curve, no frame axis: the same per-frame kernel
    k, t = curvature_torsion(m.backbone[f])
    np.testing.assert_allclose(k, kin.curvature[f], rtol=1e-9, atol=1e-12)
    b, xyz, flags = bend_point(m.backbone[f])
    assert np.isfinite(b) and float(b) == pytest.approx(float(kin.bend_s[f]), rel=1e-9)
    np.testing.assert_allclose(xyz, kin.bend_point[f], rtol=1e-9)
    # float32 in, float32 out, close to float64.
    k32, _ = curvature_torsion(m.backbone[f].astype(np.float32))
    assert k32.dtype == jnp.float32
    np.testing.assert_allclose(k32, kin.curvature[f], rtol=1e-3, atol=2e-5)


def test_gradients_finite_and_match_finite_differences():
    """jax.grad of mean curvature + mean torsion: finite for a helix, a straight line (κ = 0,
    τ NaN) and a NaN frame, and equal to central finite differences along a random
    direction."""
    pts, _, _, _ = helix(n=40)
    s = np.linspace(0.0, 200.0, 40)
    line = np.stack([s, 0 * s, 0 * s], -1)
    frames = np.stack([pts, line, np.full_like(pts, np.nan)])

    def f(x):
        k, t = curvature_torsion(x)
        return jnp.nanmean(k[0]) + jnp.nanmean(k[1]) + jnp.nanmean(t[0])

    value_and_grad = jax.jit(jax.value_and_grad(f))
    _, g = value_and_grad(jnp.asarray(frames))
    g = np.asarray(g)
    assert np.all(np.isfinite(g))
    assert np.abs(g[0]).max() > 0 and np.all(g[2] == 0)
    v = np.zeros_like(frames)
    v[:2] = np.random.default_rng(3).normal(size=(2,) + pts.shape)
    eps = 1e-5
    fd = (
        value_and_grad(jnp.asarray(frames + eps * v))[0]
        - value_and_grad(jnp.asarray(frames - eps * v))[0]
    ) / (2 * eps)
    assert float(np.sum(g[:2] * v[:2])) == pytest.approx(float(fd), rel=1e-4)


# --- errors ------------------------------------------------------------------------------


def test_bad_inputs():
    pts, _, _, _ = helix(n=20)
    with pytest.raises(InputError, match="points"):
        curvature_torsion(pts[:, :2])
    with pytest.raises(InputError, match="valid"):
        fit_curve(pts, np.ones(19, bool))
    with pytest.raises(InputError, match=r"\(T, N, 3\)"):
        kinematics(pts, np.arange(20.0))
    with pytest.raises(InputError, match="time"):
        kinematics(pts[None], np.arange(2.0))
    with pytest.raises(InputError, match="time"):
        time_derivative(np.zeros(3), np.zeros(4))
    with pytest.raises(InputError, match="window"):
        KinematicsParams(window=0.0)
    with pytest.raises(InputError, match="degree"):
        KinematicsParams(degree=2)
    with pytest.raises(InputError, match="bend_min_ratio"):
        KinematicsParams(bend_min_ratio=-1.0)


# --- edge cases ------------------------------------------------------------------------------


def test_a_frame_of_coincident_points_is_no_curve(reach):
    """A failed frame some tools write as zeros (every point at the origin) has no curve: it was
    read as a 1e-10 mm arm with 90 finite curvatures, flagged only ``no_bend``, and gave its
    neighbours tip speeds of ~3700 mm/s (true: ~150) and bend gradients of NaN."""
    m, _, full = reach
    pts = np.array(m.backbone)
    pts[5] = 0.0
    kin = kinematics(pts, m.time)
    assert describe_flags(int(kin.flags[5])) == ["no_curve"]
    assert np.isnan(kin.length[5]) and not np.asarray(kin.valid[5]).any()
    assert np.all(np.isnan(np.asarray(kin.position[5]))) and np.isnan(kin.bend_s[5])
    assert np.isnan(kin.tip_speed[4]) and np.isnan(kin.tip_speed[6])
    others = np.setdiff1d(np.arange(40), [4, 5, 6])
    np.testing.assert_allclose(kin.tip_speed[others], full.tip_speed[others], rtol=1e-9)

    def f(x):
        k = kinematics(x, m.time)
        return jnp.nanmean(k.bend_s) + jnp.nanmean(k.tip_speed) + jnp.nanmean(k.bend_speed)

    assert np.all(np.isfinite(np.asarray(jax.grad(f)(jnp.asarray(pts)))))


@pytest.mark.parametrize("missing", [slice(0, 10), slice(85, 100)], ids=["base", "tip"])
def test_speeds_need_the_base_and_the_tip(reach, missing):
    """Without its base (or tip) a frame's ``s`` starts (its last valid point lies) elsewhere on
    the arm: the unflagged neighbours' bend speed read −27 and 867 mm/s for 407 and 433 (base
    missing), their tip speed 1035 for 630 mm/s (tip missing). Now NaN, as for a failed frame."""
    m, _, full = reach
    valid = np.ones(m.backbone.shape[:2], bool)
    valid[18, missing] = False
    kin = kinematics(m.backbone, m.time, valid)
    assert kin.flags[18] & FLAGS["gaps"] and not (kin.flags[17] | kin.flags[19]) & FLAGS["gaps"]
    speed = kin.bend_speed if missing.start == 0 else kin.tip_speed
    assert np.all(np.isnan(np.asarray(speed[17:20])))
    others = np.setdiff1d(np.arange(40), [17, 18, 19])
    for name in ("bend_speed", "tip_speed"):
        np.testing.assert_allclose(
            getattr(kin, name)[others], getattr(full, name)[others], rtol=1e-9, err_msg=name
        )


def test_speed_gradients_finite_beside_nan_frames(reach):
    """jax.grad of the mean tip speed was NaN at the frames two away from a failed frame (the
    norm of a NaN velocity) and for a single frame (a difference over dt = 0)."""
    m, _, _ = reach
    pts = np.array(m.backbone)
    pts[3] = np.nan

    def f(x, time):
        k = kinematics(x, time)
        return jnp.nansum(k.tip_speed) + jnp.nansum(k.bend_speed)

    g = np.asarray(jax.grad(f)(jnp.asarray(pts), m.time))
    assert np.all(np.isfinite(g)) and np.abs(g[1]).max() > 0 and np.all(g[3] == 0)
    g = np.asarray(jax.grad(f)(jnp.asarray(m.backbone[:1]), m.time[:1]))
    assert np.all(g == 0)  # T = 1: no speed, no gradient


def test_time_must_increase(reach):
    """A repeated or reversed time stamp gave speeds twice too high and bend speeds of the
    wrong sign, without a word; NaN time gave NaN speeds. (Under jit the values of ``time``
    cannot be checked.)"""
    m, _, _ = reach
    for bad in ("repeated", "reversed", "nan"):
        t = np.array(m.time)
        if bad == "repeated":
            t[10] = t[9]
        elif bad == "reversed":
            t = t[::-1].copy()
        else:
            t[10] = np.nan
        with pytest.raises(InputError, match="time"):
            kinematics(m.backbone, t)
        with pytest.raises(InputError, match="time"):
            time_derivative(m.backbone[:, -1], t)
    assert np.isnan(time_derivative(np.ones(1), np.zeros(1))[0])  # T = 1: no derivative


def test_parameters_out_of_range():
    """degree 3.0 passed the check and crashed in ``range`` (TypeError); an infinite trim or
    threshold was accepted and silently left no curvature, torsion or bend."""
    with pytest.raises(InputError, match="degree"):
        KinematicsParams(degree=3.0)
    assert KinematicsParams(degree=5).degree == 5
    for name in (
        "end_trim",
        "torsion_min_turning",
        "bend_min_part",
        "bend_min_turning",
        "bend_min_ratio",
    ):
        with pytest.raises(InputError, match=name):
            KinematicsParams(**{name: np.inf})
