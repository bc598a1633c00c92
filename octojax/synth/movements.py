"""Movement models of elongated bodies: 3D backbones over time, in millimetres.

Each model gives the backbone as a curve grown from a fixed base by integrating a curvature
vector ``(k1(s), k2(s))`` in a rotation-minimising (Bishop) frame: ``dT/ds = k1 M1 + k2 M2``.
The models:

- ``reach`` — octopus reaching (Gutfreund et al. 1996, 1998; ALGORITHMS.md last section): the
  arm starts curled distally; a bend point travels base → tip with a minimum-jerk position
  ``s_b = L (10τ³ − 15τ⁴ + 6τ⁵)`` (bell-shaped speed); proximal to it the arm is straight and
  lengthens (``elongation``), distal to it still curled; mild out-of-plane torsion.
- ``curl`` — a trunk curling: curvature grows from the tip towards the base, with a twist that
  turns the curl out of plane (a helix-like coil).
- ``swing`` — a free arm swinging: a travelling curvature wave with amplitude growing towards
  the tip, plus a slow sway of the base direction.

All are deterministic for a seed (which perturbs the amplitudes and phases slightly).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from octojax.errors import InputError

PRESETS = ("reach", "curl", "swing")


@dataclass(frozen=True)
class Movement:
    """A movement's truth.

    backbone : (T, n, 3) mm, ordered base → tip.
    radius : (n,) mm, the body radius at each backbone point (tapered).
    time : (T,) s.
    length : (T,) mm, arc length of each frame's backbone.
    preset : the model's name.
    bend_s : (T,) mm, reach only — the true bend point: arc length from the base (elongated
        proximal segments included) of the centre of the curvature's rise; NaN for presets
        without one (curl, swing). It lies at the base in the first frame and at the tip in
        the last.
    """

    backbone: np.ndarray
    radius: np.ndarray
    time: np.ndarray
    length: np.ndarray
    preset: str
    bend_s: np.ndarray | None = None


def radius_profile(n: int, base_radius: float = 12.0, taper: float = 1 / 9) -> np.ndarray:
    """Linear taper from ``base_radius`` (mm) at the base to ``taper · base_radius`` at the tip,
    with a rounded tip: (n,) mm."""
    u = np.linspace(0.0, 1.0, n)
    return base_radius * (1.0 - (1.0 - taper) * u)


def integrate_bishop(k1, k2, ds, base, tangent, normal):
    """Grow curves from curvature components.

    k1, k2 : (T, n−1) curvature (1/mm) along M1 and M2 on each segment; ds : (T, n−1) mm.
    base (3,), tangent (3,), normal (3,) ⟂ tangent: the fixed base point and frame.
    Returns (T, n, 3).
    """
    T_frames, m = k1.shape
    t0 = np.asarray(tangent, float) / np.linalg.norm(tangent)
    m1 = np.asarray(normal, float) - np.dot(normal, t0) * t0
    m1 /= np.linalg.norm(m1)
    m2 = np.cross(t0, m1)
    out = np.empty((T_frames, m + 1, 3))
    for f in range(T_frames):
        t, a, b = t0.copy(), m1.copy(), m2.copy()
        p = np.asarray(base, float).copy()
        out[f, 0] = p
        for i in range(m):
            # Midpoint rule: half a rotation, a step, the other half.
            omega = (k1[f, i] * b - k2[f, i] * a) * ds[f, i]
            R = _rotation(omega * 0.5)
            t, a, b = R @ t, R @ a, R @ b
            p = p + t * ds[f, i]
            t, a, b = R @ t, R @ a, R @ b
            out[f, i + 1] = p
    return out


def _rotation(w):
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return 10 * x**3 - 15 * x**4 + 6 * x**5


def make_movement(
    preset: str = "reach",
    *,
    length: float = 200.0,
    base_radius: float = 12.0,
    taper: float = 1 / 9,
    duration: float = 1.0,
    fps: float = 20.0,
    n_points: int = 100,
    elongation: float = 0.2,
    seed: int = 0,
    base=(0.0, -100.0, 40.0),
    direction=(0.0, 1.0, 0.0),
    bend=(0.0, 0.0, 1.0),
) -> Movement:
    """3D backbones of one movement.

    Parameters
    ----------
    preset : "reach" | "curl" | "swing"
    length : rest arc length (mm); base_radius (mm) and taper (tip/base radius ratio).
    duration (s), fps (frames/s): T = round(duration · fps) frames.
    n_points : backbone samples per frame, equally spaced in arc length.
    elongation : reach only — proximal strain reached at the end (0.2 = +20 % length).
    seed : perturbs amplitudes and phases (deterministic).
    base, direction, bend : the fixed base point (mm), the initial arm direction, and the
        direction it first bends towards (together they span the main movement plane).
    """
    if preset not in PRESETS:
        raise InputError(f"`preset` must be one of {PRESETS}; got {preset!r}.")
    T = int(round(duration * fps))
    if T < 2:
        raise InputError(f"`duration · fps` must give at least 2 frames; got {T}.")
    if n_points < 3:
        raise InputError(f"`n_points` must be at least 3; got {n_points}.")
    if not (length > 0 and base_radius > 0 and 0 < taper <= 1):
        raise InputError("`length` and `base_radius` must be positive, `taper` in (0, 1].")
    rng = np.random.default_rng(seed)
    tau = np.linspace(0.0, 1.0, T)[:, None]  # (T, 1) normalised time
    u = (np.arange(n_points - 1) + 0.5)[None, :] / (n_points - 1)  # segment midpoints (1, n−1)
    jitter = 1.0 + 0.1 * rng.uniform(-1, 1, size=4)
    phase = rng.uniform(0, 2 * np.pi)
    seg = np.full((T, n_points - 1), length / (n_points - 1))
    bend_u = np.full(T, np.nan)  # the bend point in rest arc length / length (reach only)

    if preset == "reach":
        u_b = 0.05 + 0.95 * _smoothstep(tau)  # bend point, minimum-jerk, base → tip
        width = 0.04
        distal = 1.0 / (1.0 + np.exp(-(u - u_b) / width))  # 0 proximal, 1 distal
        k1 = distal * (1.0 / (0.28 * length)) * jitter[0] * (1.0 - 0.3 * u)
        k2 = 0.12 * k1 * np.sin(np.pi * u + phase) * jitter[1]  # mild torsion / out of plane
        strain = elongation * _smoothstep(tau) * (1.0 - distal)  # proximal part lengthens
        seg = seg * (1.0 + strain)
        bend_u = u_b[:, 0]
    elif preset == "curl":
        grow = _smoothstep(tau)
        k1 = grow * (2.2 / length) * 2 * np.pi * u**1.5 * jitter[0]
        k2 = grow * 0.35 * k1 * jitter[1]
    else:  # swing
        waves = 1.2 * jitter[2]
        amp = (0.6 + 1.4 * u) / length * 2.5 * jitter[0]
        k1 = amp * np.sin(2 * np.pi * (waves * u - 1.5 * tau) + phase)
        k2 = 0.25 * amp * np.cos(2 * np.pi * (0.5 * u - tau) + phase) * jitter[1]
        sway = 0.25 * np.sin(2 * np.pi * tau[:, 0] + phase)  # base direction sways (rad)
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    bend = np.asarray(bend, float)
    plane_normal = np.cross(direction, bend)
    plane_normal /= np.linalg.norm(plane_normal)
    if preset == "swing":
        frames = []
        for f in range(T):
            R = _rotation(plane_normal * sway[f])
            frames.append(integrate_bishop(k1[f:f + 1], k2[f:f + 1], seg[f:f + 1], base,
                                           R @ direction, R @ bend)[0])
        backbone = np.stack(frames)
    else:
        backbone = integrate_bishop(k1, k2, seg, base, direction, bend)
    s_nodes = np.concatenate([np.zeros((T, 1)), np.cumsum(seg, axis=1)], axis=1)
    u_nodes = np.linspace(0.0, 1.0, n_points)
    bend_s = np.array([np.interp(bend_u[f], u_nodes, s_nodes[f]) if np.isfinite(bend_u[f])
                       else np.nan for f in range(T)])
    return Movement(
        backbone=backbone,
        radius=radius_profile(n_points, base_radius, taper),
        time=np.arange(T) / fps,
        length=seg.sum(axis=1),
        preset=preset,
        bend_s=bend_s,
    )
