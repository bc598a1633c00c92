import numpy as np
import pytest

from octojax.errors import InputError
from octojax.synth import PRESETS, make_movement, radius_profile


@pytest.mark.parametrize("preset", PRESETS)
def test_shapes_lengths_and_determinism(preset):
    m = make_movement(preset, length=200.0, duration=1.0, fps=20.0, n_points=50, seed=3)
    assert m.backbone.shape == (20, 50, 3)
    arc = np.linalg.norm(np.diff(m.backbone, axis=1), axis=-1).sum(axis=1)
    np.testing.assert_allclose(arc, m.length, rtol=1e-9)
    # The base does not move.
    np.testing.assert_allclose(m.backbone[:, 0], m.backbone[:1, 0].repeat(20, 0))
    again = make_movement(preset, length=200.0, duration=1.0, fps=20.0, n_points=50, seed=3)
    np.testing.assert_array_equal(m.backbone, again.backbone)
    other = make_movement(preset, length=200.0, duration=1.0, fps=20.0, n_points=50, seed=4)
    assert np.abs(other.backbone - m.backbone).max() > 1.0


def test_radius_taper():
    r = radius_profile(100, base_radius=12.0, taper=1 / 9)
    assert r[0] == pytest.approx(12.0) and r[-1] == pytest.approx(12.0 / 9)
    assert np.all(np.diff(r) < 0)


def _turning(backbone):
    t = np.diff(backbone, axis=1)
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    return np.arccos(np.clip(np.sum(t[:, 1:] * t[:, :-1], axis=-1), -1, 1))  # (T, n-2)


def test_reach_bend_travels_base_to_tip_with_bell_speed():
    m = make_movement("reach", duration=1.0, fps=50.0, n_points=200, elongation=0.2)
    turn = _turning(m.backbone)
    # Bend point: where the curled distal part starts (first half of the total turning).
    cum = np.cumsum(turn, axis=1)
    cum /= np.maximum(cum[:, -1:], 1e-12)
    s_bend = np.argmax(cum > 0.05, axis=1) / turn.shape[1]
    assert np.all(np.diff(s_bend[5:-5]) >= -0.02)  # moves base → tip
    assert s_bend[5] < 0.2 and s_bend[-5] > 0.8
    speed = np.abs(np.diff(s_bend))
    peak = np.argmax(np.convolve(speed, np.ones(5) / 5, mode="same"))
    assert 0.3 < peak / len(speed) < 0.7  # bell-shaped: fastest mid-movement
    # Proximal to the bend the arm is straight; it lengthens.
    assert turn[-1].sum() < 0.2 * turn[0].sum()
    assert m.length[-1] == pytest.approx(1.2 * m.length[0], rel=0.05)


def test_curl_grows_and_swing_travels():
    curl = make_movement("curl", n_points=100)
    total = _turning(curl.backbone).sum(axis=1)
    assert np.all(np.diff(total) >= -1e-9) and total[-1] > 4.0  # coils past 230°
    swing = make_movement("swing", n_points=100)
    assert np.ptp(swing.backbone[:, -1], axis=0).max() > 50.0  # the tip travels


def test_bad_parameters():
    with pytest.raises(InputError, match="preset"):
        make_movement("wave")
    with pytest.raises(InputError, match="2 frames"):
        make_movement("reach", duration=0.01, fps=20)
