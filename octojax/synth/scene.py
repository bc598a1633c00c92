"""Synthetic multi-camera recordings of arm movements with exact ground truth.

:func:`make_scene` builds a rig around the workspace of a movement (``movements``), renders
every view and frame (``render``: perspective ray casting with occlusion by depth,
anti-aliased), and returns the videos with their truth: 3D and 2D backbones, silhouettes,
radius profile, cameras, a calibration object seen by each camera, and the two user
annotations derived from the truth (a click inside the arm; proximal and distal polygons).

The look, by difficulty preset: a sandy background with stones (clutter), time-varying
caustic light, a mottled arm with two rows of sucker-like spots, Lambert shading, an octopus
body blob at the base that does not move, blur and sensor noise. ``hard`` lowers the contrast
between arm and background and adds clutter and noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import jax.numpy as jnp
import numpy as np

from octojax.errors import InputError
from octojax.geometry import Camera, Rig, look_at
from octojax.params import is_int
from octojax.synth.movements import Movement, make_movement
from octojax.synth.render import cast_ellipsoid, cast_tube_tiles, pixel_rays, sphere_parameters


@dataclass(frozen=True)
class Difficulty:
    """Appearance parameters of a difficulty preset (intensities in [0, 1])."""

    arm_albedo: float
    background: float
    stones: int
    stone_contrast: float
    noise: float  # sensor noise σ
    caustics: float  # relative amplitude of the caustic light
    blur: float  # Gaussian blur σ, pixels


DIFFICULTIES = {
    "easy": Difficulty(0.80, 0.32, 8, 0.10, 0.008, 0.08, 0.6),
    "medium": Difficulty(0.66, 0.40, 22, 0.16, 0.02, 0.15, 0.8),
    "hard": Difficulty(0.56, 0.45, 45, 0.22, 0.04, 0.25, 1.0),
}


@dataclass(frozen=True)
class Annotations:
    """The user's two actions for one view, derived from the truth.

    click : (x, y, frame) a point inside the arm; proximal_polygon, distal_polygon : (K, 2)
    pixel polygons around where the base and the tip move over the recording.
    """

    click: tuple[float, float, int]
    proximal_polygon: np.ndarray
    distal_polygon: np.ndarray


@dataclass(frozen=True)
class CalibrationObject:
    """A 3D calibration frame (a lattice of markers) filmed by each camera.

    points_world (N, 3) mm; points_image (V, N, 2) pixels (exact projections, distorted);
    images (V, H, W) float32 in [0, 1].
    """

    points_world: np.ndarray
    points_image: np.ndarray
    images: np.ndarray


@dataclass(frozen=True)
class Scene:
    """A rendered recording and its truth (see the module docstring).

    videos (V, T, H, W) float32 in [0, 1]; masks (V, T, H, W) bool (visible arm);
    backbone2d (V, T, n, 2) pixels; movement: the 3D truth; rig: the cameras.
    """

    movement: Movement
    rig: Rig
    videos: np.ndarray
    masks: np.ndarray
    backbone2d: np.ndarray
    calibration_object: CalibrationObject
    annotations: list[Annotations]
    fps: float
    difficulty: str
    params: dict = field(default_factory=dict)


def make_rig(
    target,
    extent: float,
    views: int = 2,
    baseline_deg: float = 80.0,
    size: tuple[int, int] = (640, 480),
    distortion: bool = False,
    seed: int = 0,
) -> Rig:
    """V cameras on an arc around ``target`` (3,), ``baseline_deg`` apart, framing a sphere
    of radius ``extent`` mm in about 80 % of the image height; alternately slightly (12°) and
    more (30°) above the workspace.

    The two heights matter for the 3D reconstruction: with every camera at one height the
    baseline is horizontal and parallel to the arm's resting direction, so the arm lies along
    epipolar lines (within 10°) over about half its length in the ``reach`` and ``curl``
    presets, where matching is ill-conditioned; with 12°/30° it is 6–10 % (``swing``: 20 %).
    A steeper second view (45°) sees the curled tip overlap itself, and the silhouette's
    ridge then leaves the projected centreline (``curl``: 92 % of skeletal points within
    1.5 px instead of 95 %)."""
    if not is_int(views) or views < 2:
        raise InputError(f"`views` (--views) must be an integer ≥ 2; got {views!r}.")
    if not isinstance(baseline_deg, int | float | np.number) or not 60.0 <= baseline_deg <= 100.0:
        raise InputError(f"`baseline_deg` (--baseline) must be in [60, 100]; got"
                         f" {baseline_deg!r}.")
    if (views - 1) * baseline_deg > 300.0:
        raise InputError(f"`views` × `baseline_deg` (--views, --baseline): {views} cameras"
                         f" {baseline_deg:g}° apart go {(views - 1) * baseline_deg:g}° around the"
                         f" workspace, so the first and the last would be less than 60° apart;"
                         f" give fewer views or a smaller baseline.")
    rng = np.random.default_rng(seed + 1000)
    W, H = size
    # Principal-point jitter within what the framing leaves free: the sphere's image reaches
    # 0.4525 H from the principal point at most (f ≥ 0.855 H), so it stays in view.
    pp = min(8.0, 0.035 * H)
    cams = []
    for v in range(views):
        az = np.deg2rad((v - (views - 1) / 2) * baseline_deg + rng.uniform(-3, 3))
        f = 0.9 * W * (1 + rng.uniform(-0.05, 0.05))
        dist = f * extent / (0.4 * H)
        elev = np.deg2rad((12.0 if v % 2 == 0 else 30.0) + rng.uniform(-3, 3))
        centre = np.asarray(target) + dist * np.array(
            [np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        R, t = look_at(centre, target)
        K = np.array([[f, 0.0, W / 2 + rng.uniform(-pp, pp)],
                      [0.0, f, H / 2 + rng.uniform(-pp, pp)], [0.0, 0.0, 1.0]])
        d = [rng.uniform(-0.15, -0.05), rng.uniform(0.0, 0.05), 0.0, 0.0, 0.0] if distortion \
            else None
        cams.append(Camera.from_krt(K, R, t, distortion=d))
    return Rig.from_cameras(cams, names=[f"cam{v}" for v in range(views)],
                            image_sizes=[size] * views, units="mm")


# ----------------------------------------------------------------------------- textures
def _smooth_noise(rng, shape, sigma):
    n = rng.normal(size=shape).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma)
    return n / (n.std() + 1e-9)


def _background(rng, size, diff: Difficulty):
    W, H = size
    yy = np.linspace(0, 1, H, dtype=np.float32)[:, None]
    img = diff.background * (1.1 - 0.2 * yy) + 0.05 * _smooth_noise(rng, (H, W), 25)
    img += 0.02 * _smooth_noise(rng, (H, W), 2)  # sand grain
    for _ in range(diff.stones):
        cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        ax, ay = rng.uniform(8, 45), rng.uniform(6, 30)
        angle = rng.uniform(0, 180)
        tone = diff.background + rng.choice([-1, 1]) * diff.stone_contrast * rng.uniform(0.5, 1)
        # Work in the stone's own box (its longest axis plus the blur).
        x0, x1 = int(max(cx - ax - 6, 0)), int(min(cx + ax + 7, W))
        y0, y1 = int(max(cy - ax - 6, 0)), int(min(cy + ax + 7, H))
        if x0 >= x1 or y0 >= y1:
            continue
        stone = np.zeros((y1 - y0, x1 - x0), np.float32)
        cv2.ellipse(stone, (int(cx) - x0, int(cy) - y0), (int(ax), int(ay)), angle, 0, 360, 1.0,
                    -1, cv2.LINE_AA)
        stone = cv2.GaussianBlur(stone, (0, 0), 1.5)
        # Shaded top-left, darker bottom-right: a stone, not a flat disk.
        shade = 1 + 0.25 * ((cx - np.arange(x0, x1)[None, :]) / (ax + 1) * 0.3
                            + (cy - np.arange(y0, y1)[:, None]) / (ay + 1) * 0.3)
        box = img[y0:y1, x0:x1]
        img[y0:y1, x0:x1] = box * (1 - stone) + stone * tone * np.clip(shade, 0.6, 1.4)
    return img.astype(np.float32)


def _caustics(size, t, amplitude, phases):
    """Illumination field ≥ 0 of moving, sharpened interference ripples: (H, W).

    Smooth, so it is evaluated on a 4× coarser grid and resized.
    """
    W, H = size
    w4, h4 = (W + 3) // 4, (H + 3) // 4
    x = 4.0 * np.arange(w4, dtype=np.float32)[None, :]
    y = 4.0 * np.arange(h4, dtype=np.float32)[:, None]
    acc = np.zeros((h4, w4), np.float32)
    for k, (kx, ky, w, ph) in enumerate(phases):
        acc += np.cos(kx * x + ky * y - w * t + ph + 0.6 * np.sin(0.013 * (k + 1) * (x - y)))
    ripple = (np.abs(acc) / len(phases)) ** 2
    field = (1.0 + amplitude * (ripple - ripple.mean()) * 3.0).astype(np.float32)
    return cv2.resize(field, (W, H), interpolation=cv2.INTER_LINEAR)


def _arm_albedo(s, phi, radius, base, rng_params):
    """Mottled skin with two rows of sucker-like spots on the oral side (φ ≈ π)."""
    freqs, phases = rng_params
    mottle = sum(0.04 * np.cos(fs * s + int(fp) * phi + ph)
                 for (fs, fp), ph in zip(freqs, phases, strict=True))
    spacing = 1.6 * radius  # suckers scale with the arm
    albedo = base + mottle
    for row, dphi in enumerate((-0.45, 0.45)):
        offset = 0.5 * spacing * row
        ds = ((s - offset) % spacing) - spacing / 2
        dp = ((phi - np.pi - dphi + np.pi) % (2 * np.pi)) - np.pi
        d2 = ds**2 + (dp * radius) ** 2
        rho = 0.28 * spacing
        albedo = albedo + 0.12 * np.exp(-d2 / rho**2) - 0.08 * np.exp(-d2 / (0.5 * rho) ** 2)
    return albedo


def _frames_along(backbone):
    """Bishop frames (T, n, 3) × 2 (M1, M2) along each frame's backbone, for texture φ."""
    T, n, _ = backbone.shape
    tang = np.gradient(backbone, axis=1)
    tang /= np.linalg.norm(tang, axis=-1, keepdims=True)
    m1 = np.empty_like(tang)
    for f in range(T):
        a = np.cross(tang[f, 0], [0.0, 0.0, 1.0])
        if np.linalg.norm(a) < 1e-6:
            a = np.cross(tang[f, 0], [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        m1[f, 0] = a
        for i in range(1, n):
            a = a - np.dot(a, tang[f, i]) * tang[f, i]  # parallel transport (projection)
            a /= np.linalg.norm(a)
            m1[f, i] = a
    return tang, m1, np.cross(tang, m1)


# ----------------------------------------------------------------------------- the scene
def make_scene(
    preset: str = "reach",
    difficulty: str = "medium",
    *,
    views: int = 2,
    frames: int = 20,
    fps: float = 20.0,
    size: tuple[int, int] = (640, 480),
    distortion: bool = False,
    baseline_deg: float = 80.0,
    length: float = 200.0,
    base_radius: float = 12.0,
    taper: float = 1 / 9,
    n_points: int = 100,
    seed: int = 0,
    n_spheres: int = 120,
) -> Scene:
    """Render a synthetic recording with its ground truth.

    Parameters
    ----------
    preset : movement model ("reach", "curl", "swing"); difficulty : "easy" | "medium" | "hard".
    views : cameras (≥ 2); frames : T; fps : frames per second (duration = frames / fps).
    size : (width, height) pixels, at least 64 × 48, not taller than wide; distortion : give
    the lenses radial distortion.
    baseline_deg : angle between neighbouring cameras (60–100°).
    length, base_radius (mm), taper (tip/base radius), n_points (truth samples per frame).
    seed : everything random (movement jitter, rig jitter, textures, noise) follows from it.
    n_spheres : spheres swept along the arm by the renderer; more where a long or thin arm
    needs them to keep them at most half the local radius apart (a smooth tube, not beads).
    """
    if difficulty not in DIFFICULTIES:
        raise InputError(f"`difficulty` must be one of {sorted(DIFFICULTIES)}; got"
                         f" {difficulty!r}.")
    _check_timing(frames, fps)
    _check_size(size)
    if not is_int(seed) or seed < 0:
        raise InputError(f"`seed` (--seed) must be an integer ≥ 0; got {seed!r}.")
    diff = DIFFICULTIES[difficulty]
    W, H = size
    move = make_movement(preset, length=length, base_radius=base_radius, taper=taper,
                         duration=frames / fps, fps=fps, n_points=n_points, seed=seed)
    pts = move.backbone.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    target = (lo + hi) / 2
    extent = 0.5 * np.linalg.norm(hi - lo) + base_radius
    rig = make_rig(target, extent, views, baseline_deg, size, distortion, seed)
    rng = np.random.default_rng(seed)

    # Body: an ellipsoid behind the base as seen from the cameras, touching it.
    base = move.backbone[0, 0]
    towards_cams = np.asarray(rig.cameras.center).mean(0) - base
    towards_cams /= np.linalg.norm(towards_cams)
    body_r = np.array([2.6, 2.2, 1.8]) * base_radius
    body_centre = base - towards_cams * body_r[0] * 0.95
    body_A = np.diag(1.0 / body_r)

    # Spheres sit equal steps of ∫ ds / r apart (sphere_parameters): ≤ r / 2 each.
    per_radius = (-np.log(taper) / (1.0 - taper) if taper < 1.0 else 1.0) / base_radius
    n_spheres = max(int(n_spheres), int(np.ceil(2.0 * move.length.max() * per_radius)) + 1)
    u_sph = np.asarray(sphere_parameters(n_spheres, taper))
    u_truth = np.linspace(0.0, 1.0, n_points)
    r_sph = np.interp(u_sph, u_truth, move.radius)
    tang, m1, m2 = _frames_along(move.backbone)
    s_truth = np.concatenate([np.zeros((frames, 1)), np.cumsum(
        np.linalg.norm(np.diff(move.backbone, axis=1), axis=-1), axis=1)], axis=1)

    def interp(arr):  # (T, n, k) at u_truth → (T, S, k) at u_sph
        return np.stack([np.stack([np.interp(u_sph, u_truth, arr[f, :, k])
                                   for k in range(arr.shape[-1])], -1) for f in range(frames)])

    centres = interp(move.backbone)
    s_sph = interp(s_truth[..., None])[..., 0]
    frame_t, frame_m1, frame_m2 = interp(tang), interp(m1), interp(m2)

    tex = ([(rng.uniform(0.05, 0.4), rng.integers(0, 3)) for _ in range(5)],
           rng.uniform(0, 2 * np.pi, 5))
    caustic_phases = [[(rng.uniform(0.02, 0.06) * np.cos(a), rng.uniform(0.02, 0.06) * np.sin(a),
                        rng.uniform(2.0, 5.0), rng.uniform(0, 2 * np.pi))
                       for a in rng.uniform(0, 2 * np.pi, 3)] for _ in range(views)]
    light = np.array([0.3, -0.2, 1.0])
    light /= np.linalg.norm(light)

    videos = np.empty((views, frames, H, W), np.float32)
    masks = np.zeros((views, frames, H, W), bool)
    backbone2d = np.asarray(rig.project(jnp.asarray(move.backbone)))  # (T, n, V, 2)
    backbone2d = np.moveaxis(backbone2d, 2, 0)  # (V, T, n, 2)
    for v in range(views):
        cam = rig[v]
        focal = float(np.mean(np.asarray(cam.focal)))
        origin = jnp.asarray(cam.center)
        bg = _background(rng, size, diff)
        # Rays for the box holding arm and body over the whole recording; the arm is then cast
        # per frame in a window of one fixed (bucketed) size per view: one compilation.
        x0, y0, x1, y1 = _crop_box(cam, centres.reshape(-1, 3), r_sph, body_centre, body_r,
                                   size, bucket=64)
        hc, wc = y1 - y0, x1 - x0
        gx, gy = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
        pix = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
        rays = np.asarray(pixel_rays(cam, jnp.asarray(pix))).reshape(hc, wc, 3)
        b_cov, b_depth, b_n = (np.asarray(a).reshape(hc, wc, *a.shape[1:]) for a in
                               cast_ellipsoid(origin, jnp.asarray(rays.reshape(-1, 3)),
                                              jnp.asarray(body_centre), jnp.asarray(body_A),
                                              focal))
        body_alb = 0.55 * diff.arm_albedo + 0.1 * np.cos(0.05 * gx + 0.07 * gy)
        body_col = body_alb * (0.35 + 0.65 * np.clip(b_n @ light, 0, 1))
        behind_arm = bg[y0:y1, x0:x1] * (1 - b_cov) + body_col * b_cov
        boxes = [_crop_box(cam, centres[f], r_sph, None, None, size) for f in range(frames)]
        wh = min(hc, _bucket(max(b[3] - b[1] for b in boxes), 64))
        ww = min(wc, _bucket(max(b[2] - b[0] for b in boxes), 64))
        for f in range(frames):
            fx0 = int(np.clip(boxes[f][0] - x0, 0, wc - ww))
            fy0 = int(np.clip(boxes[f][1] - y0, 0, hc - wh))
            win = (slice(fy0, fy0 + wh), slice(fx0, fx0 + ww))
            cov, depth, idx, surf = _cast_arm(np.asarray(cam.center), rays[win], centres[f],
                                              r_sph, focal)
            cov, depth = cov.reshape(wh, ww), depth.reshape(wh, ww)
            arm_col = np.zeros((wh, ww))
            on = np.flatnonzero(cov.ravel() > 0)
            i = idx[on]
            off = surf[on] - centres[f][i]
            normal = off / np.maximum(np.linalg.norm(off, axis=1, keepdims=True), 1e-9)
            s_hit = s_sph[f][i] + np.sum(off * frame_t[f][i], axis=1)
            phi = np.arctan2(np.sum(normal * frame_m2[f][i], 1),
                             np.sum(normal * frame_m1[f][i], 1))
            alb = _arm_albedo(s_hit, phi, r_sph[i], diff.arm_albedo, tex)
            arm_col.ravel()[on] = alb * (0.35 + 0.65 * np.clip(normal @ light, 0, 1))
            bc, bd, bcol = b_cov[win], b_depth[win], body_col[win]
            arm_front = depth < bd
            plain = behind_arm[win] * (1 - cov) + arm_col * cov
            occluded = bcol * bc + (bg[y0:y1, x0:x1][win] * (1 - cov) + arm_col * cov) * (1 - bc)
            img = bg.copy()
            img[y0:y1, x0:x1] = behind_arm
            img[y0 + fy0:y0 + fy0 + wh, x0 + fx0:x0 + fx0 + ww] = np.where(
                arm_front | (bc == 0), plain, occluded)
            img = img * _caustics(size, move.time[f], diff.caustics, caustic_phases[v])
            img = cv2.GaussianBlur(img, (0, 0), diff.blur)
            img = img + rng.normal(scale=diff.noise, size=img.shape).astype(np.float32)
            videos[v, f] = np.clip(img, 0.0, 1.0)
            visible = (cov >= 0.5) & (arm_front | (bc < 0.5))
            masks[v, f, y0 + fy0:y0 + fy0 + wh, x0 + fx0:x0 + fx0 + ww] = visible

    calib = _calibration_object(rig, lo - 20.0, hi + 20.0, size)
    notes = [_annotations(backbone2d[v], masks[v], move.radius, rig[v], move.backbone)
             for v in range(views)]
    # Plain Python numbers: numpy ones (accepted above) would not serialise to scene.json.
    params = dict(preset=preset, difficulty=difficulty, views=int(views), frames=int(frames),
                  fps=float(fps), size=[int(s) for s in size], distortion=bool(distortion),
                  baseline_deg=float(baseline_deg), length=float(length),
                  base_radius=float(base_radius), taper=float(taper), n_points=int(n_points),
                  seed=int(seed))
    return Scene(move, rig, videos, masks, backbone2d, calib, notes, fps, difficulty, params)


def _check_timing(frames, fps) -> None:
    if not is_int(frames) or frames < 2:
        raise InputError(f"`frames` (--frames) must be an integer ≥ 2; got {frames!r}.")
    if not isinstance(fps, int | float | np.number) or not np.isfinite(fps) or fps <= 0:
        raise InputError(f"`fps` (--fps) must be a finite number > 0; got {fps!r}.")


MIN_SIZE = (64, 48)


def _check_size(size) -> None:
    """Width and height integers of at least ``MIN_SIZE``, width ≥ height: the cameras frame
    the arm by the image height (their principal points jitter by up to 8 px, less in small
    images), so a smaller or a portrait image cuts it off and the annotations leave the image."""
    ok = (isinstance(size, tuple | list) and len(size) == 2 and all(map(is_int, size))
          and size[0] >= MIN_SIZE[0] and size[1] >= MIN_SIZE[1] and size[0] >= size[1])
    if not ok:
        shown = "x".join(map(str, size)) if isinstance(size, tuple | list) else repr(size)
        raise InputError(f"`size` (--size) must be WIDTHxHEIGHT integer pixels, at least"
                         f" {MIN_SIZE[0]}x{MIN_SIZE[1]} and no taller than wide; got {shown}.")


def _spheres_near_tiles(tiles, origin, centres, radii, focal):
    """Which spheres (S,) can cover a ray of each tile (N, Q, 3): (N, S) bool.

    The cast's squared distance from a ray q to a centre at distance L is d² = L² − (q·oc)²
    = L² (sin²θ − η cos²θ) with η = |q|² − 1 (rays are unit only to rounding), and a sphere of
    radius r covers some of the ray only if d < r + ½ (q·oc) / focal. θ is at least the
    angle from the tile's mean ray to the centre less the tile's angular radius, so a sphere
    is left out when L² (sin²θ − η) exceeds (r + ¾ (1 + η) L / focal)² — a quarter pixel to
    spare — by more than the cast's own rounding of d², 16 ε L² in the rays' precision.
    """
    t64 = tiles.astype(np.float64)
    eta = np.abs(np.sum(t64 * t64, -1) - 1.0).max(1)  # (N,)
    unit = t64 / np.linalg.norm(t64, axis=-1, keepdims=True)
    axis = unit.mean(1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    spread = np.arccos(np.clip(np.einsum("nqk,nk->nq", unit, axis).min(1), -1.0, 1.0))
    oc = np.asarray(centres, np.float64) - np.asarray(origin, np.float64)[None]
    L = np.maximum(np.linalg.norm(oc, axis=1), 1e-300)
    angle = np.arccos(np.clip(axis @ (oc / L[:, None]).T, -1.0, 1.0))  # (N, S)
    sin_lo = np.sin(np.clip(angle - spread[:, None], 0.0, np.pi / 2))
    eps = float(np.finfo(tiles.dtype).eps)
    seen = L[None] ** 2 * (sin_lo ** 2 - eta[:, None] - 16 * eps)
    reach = (np.asarray(radii, np.float64)[None] + 0.75 * (1 + eta[:, None]) * L[None] / focal)
    return seen <= reach ** 2


def _tiles(rays, tile: int = 16):
    """The rays (h, w, 3) as tiles (⌈h/tile⌉·⌈w/tile⌉, tile², 3), row by row, the last row and
    column of tiles padded with the edge's rays."""
    h, w = rays.shape[:2]
    th, tw = -(-h // tile), -(-w // tile)
    padded = np.pad(rays, ((0, th * tile - h), (0, tw * tile - w), (0, 0)), mode="edge")
    return padded.reshape(th, tile, tw, tile, 3).swapaxes(1, 2).reshape(th * tw, tile * tile, 3)


def _cast_arm(origin, rays, centres, radii, focal, tile: int = 16):
    """:func:`~octojax.synth.render.cast_tube` of the rays (h, w, 3) of a window, tile by tile
    (``tile`` × ``tile`` pixels) against only the spheres that can cover a pixel of the tile
    (:func:`_spheres_near_tiles`): the values of casting every ray against every sphere, up to
    floating-point rounding (XLA's arithmetic differs in the last bits between shapes), for a
    fraction of the work (an arm crosses a sixth of the tiles of its box, and each of those
    sees a sixth of its spheres). Returns coverage, depth (h·w,) (0 and inf where no sphere
    reaches), the shading sphere's index (h·w,) and the surface point (h·w, 3), both only
    meaningful where the coverage is > 0.
    """
    h, w = rays.shape[:2]
    th, tw = -(-h // tile), -(-w // tile)
    tiles = _tiles(rays, tile)
    near = _spheres_near_tiles(tiles, origin, centres, radii, focal)
    active = np.flatnonzero(near.any(1))
    cov = np.zeros((len(tiles), tile * tile), rays.dtype)
    depth = np.full((len(tiles), tile * tile), np.inf, rays.dtype)
    idx = np.zeros((len(tiles), tile * tile), np.int64)
    surf = np.zeros((len(tiles), tile * tile, 3), rays.dtype)
    if len(active):
        # Shapes in few sizes (one compilation for many frames and views): the active tiles
        # padded to a power of two, their spheres to a multiple of 16. Each tile's spheres in
        # index order (ties resolve as over all spheres), then index S: radius 0, behind the
        # camera, covering nothing.
        n = max(16, 1 << int(len(active) - 1).bit_length())
        m = _bucket(int(near[active].sum(1).max()), 16)
        order = np.argsort(~near[active], axis=1, kind="stable")[:, :m]
        pick = np.where(np.take_along_axis(near[active], order, 1), order, len(centres))
        pick = np.pad(pick, ((0, n - len(active)), (0, 0)), constant_values=len(centres))
        ahead = tiles[active].astype(np.float64).mean((0, 1))  # within 90° of every ray
        far = np.linalg.norm(np.asarray(centres, np.float64) - origin, axis=1).max() + 1.0
        behind = origin - ahead / np.linalg.norm(ahead) * far
        all_c = np.concatenate([centres, behind[None]]).astype(rays.dtype)
        all_r = np.concatenate([radii, [0.0]]).astype(rays.dtype)
        rays_n = tiles[np.pad(active, (0, n - len(active)), mode="edge")]
        c, d, local, sf = (np.asarray(a)[:len(active)] for a in cast_tube_tiles(
            jnp.asarray(origin, rays.dtype), jnp.asarray(rays_n), jnp.asarray(all_c[pick]),
            jnp.asarray(all_r[pick]), focal))
        cov[active], depth[active], surf[active] = c, d, sf
        idx[active] = np.take_along_axis(pick[:len(active)], local, 1)

    def untile(a):  # (tiles, tile², ...) → (h·w, ...)
        a = a.reshape(th, tw, tile, tile, *a.shape[2:]).swapaxes(1, 2)
        return a.reshape(th * tile, tw * tile, *a.shape[4:])[:h, :w].reshape(h * w, *a.shape[4:])

    return untile(cov), untile(depth), untile(idx), untile(surf)


def _bucket(n: int, step: int = 32) -> int:
    """n rounded up to a multiple of step."""
    return int(-(-n // step) * step)


def _crop_box(cam, centres, radii, body_centre, body_r, size, margin=6, bucket=1):
    """Pixel box (x0, y0, x1, y1) holding the spheres (S, 3) and, if given, the body; its
    sides are grown to multiples of ``bucket`` (within the image) so views share shapes."""
    W, H = size
    pts = centres
    if body_centre is not None:
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        pts = np.concatenate([pts, body_centre[None] + corners * body_r])
    uv = np.asarray(cam.project(jnp.asarray(pts)))
    depth = np.asarray(cam.to_camera(jnp.asarray(pts)))[:, 2]
    pad = float(np.max(radii) * np.mean(np.asarray(cam.focal)) / max(depth.min(), 1.0)) + margin
    x0 = int(np.clip(np.floor(uv[:, 0].min() - pad), 0, W))
    x1 = int(np.clip(np.ceil(uv[:, 0].max() + pad), 0, W))
    y0 = int(np.clip(np.floor(uv[:, 1].min() - pad), 0, H))
    y1 = int(np.clip(np.ceil(uv[:, 1].max() + pad), 0, H))
    w, h = min(_bucket(max(x1 - x0, 1), bucket), W), min(_bucket(max(y1 - y0, 1), bucket), H)
    x0, y0 = min(x0, W - w), min(y0, H - h)
    return x0, y0, x0 + w, y0 + h


def _calibration_object(rig, lo, hi, size) -> CalibrationObject:
    """An L-shaped calibration frame around the workspace — a back wall (6 × 5 markers) facing
    the cameras and a floor (4 × 6) in front of it — imaged as bright dots by each camera.
    Two planes: non-coplanar, as the DLT needs, and markers that do not overlap in the images."""
    W, H = size
    towards = np.asarray(rig.cameras.center).mean(0) - (lo + hi) / 2
    ax = int(np.argmax(np.abs(towards)))  # the world axis pointing at the cameras
    sign = np.sign(towards[ax])
    others = [k for k in range(3) if k != ax]
    up = 2 if ax != 2 else others[1]
    side = [k for k in others if k != up][0]
    back = lo[ax] if sign > 0 else hi[ax]
    depth = max(hi[ax] - lo[ax], 0.5 * (hi[side] - lo[side]))
    wall, floor = [], []
    for a in np.linspace(lo[side], hi[side], 6):
        for b in np.linspace(lo[up], hi[up], 5):
            p = np.zeros(3)
            p[ax], p[side], p[up] = back, a, b
            wall.append(p)
        for c in np.linspace(0.0, depth, 5)[1:]:
            p = np.zeros(3)
            p[ax], p[side], p[up] = back + sign * c, a, lo[up]
            floor.append(p)
    world = np.array(wall + floor)
    image = np.moveaxis(np.asarray(rig.project(jnp.asarray(world))), 1, 0)  # (V, N, 2)
    images = np.full((len(rig), H, W), 0.15, np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    for v in range(len(rig)):
        for x, y in image[v]:
            r = 3.5
            x0, x1 = int(max(x - 6, 0)), int(min(x + 7, W))
            y0, y1 = int(max(y - 6, 0)), int(min(y + 7, H))
            if x0 >= x1 or y0 >= y1:
                continue
            d = np.hypot(xx[y0:y1, x0:x1] - x, yy[y0:y1, x0:x1] - y)
            images[v, y0:y1, x0:x1] = np.maximum(images[v, y0:y1, x0:x1],
                                                 0.15 + 0.8 * np.clip(r + 0.5 - d, 0, 1))
    return CalibrationObject(world, image, images)


def _polygon_around(tracks, radius_px, size):
    """Polygon (K, 2) around the region swept by point tracks (T, m, 2), grown by radius_px
    (T, m): every point as a disk and consecutive frames joined, so a moving tip gives one
    region that follows its path (not a convex hull)."""
    W, H = size
    canvas = np.zeros((H, W), np.uint8)
    T, m, _ = tracks.shape
    for f in range(T):
        for i in range(m):
            r = int(np.ceil(radius_px[f, i]))
            p = (int(round(tracks[f, i, 0])), int(round(tracks[f, i, 1])))
            cv2.circle(canvas, p, r, 255, -1)
            if f + 1 < T:
                q = (int(round(tracks[f + 1, i, 0])), int(round(tracks[f + 1, i, 1])))
                cv2.line(canvas, p, q, 255, 2 * r)
    contours, _ = cv2.findContours(canvas, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    largest = max(contours, key=cv2.contourArea)
    return cv2.approxPolyDP(largest, 1.5, True)[:, 0, :].astype(np.float64)


def _annotations(b2d, masks, radius, cam, backbone3d) -> Annotations:
    """Derive the user's two actions from the truth of one view.

    click: at the middle frame, the backbone point 30 % along the arm (inside the silhouette).
    polygons: around where the first / last 12 % of the arm moves over all frames, grown by the
    arm's image radius plus 8 px, following the path (not a convex hull).
    """
    T, n, _ = b2d.shape
    H, W = masks.shape[1:]
    f = T // 2
    k = int(0.3 * (n - 1))
    x, y = b2d[f, k]
    click = (float(np.round(x, 2)), float(np.round(y, 2)), int(f))
    depth = np.asarray(cam.to_camera(jnp.asarray(backbone3d)))[..., 2]  # (T, n)
    r_px = radius[None, :] * float(np.mean(np.asarray(cam.focal))) / depth
    m = max(2, int(round(0.12 * n)))
    prox = _polygon_around(b2d[:, :m], r_px[:, :m] + 8, (W, H))
    dist = _polygon_around(b2d[:, -m:], r_px[:, -m:] + 8, (W, H))
    return Annotations(click, prox, dist)
