"""Random non-degenerate camera rigs and point clouds for geometry tests."""

import jax.numpy as jnp
import numpy as np

from octojax.geometry import Camera, Rig, look_at


def random_rig(rng, V=2, distortion=False, dtype=np.float64) -> Rig:
    """V cameras 500–900 mm from the origin, azimuths spread over ≥ 60°, looking at the
    workspace, with random intrinsics (and moderate distortion when asked)."""
    cams = []
    az0 = rng.uniform(0, 2 * np.pi)
    for v in range(V):
        az = az0 + v * rng.uniform(60, 100) * np.pi / 180
        r = rng.uniform(500, 900)
        C = np.array([r * np.cos(az), r * np.sin(az), rng.uniform(-200, 300)])
        R, t = look_at(C, rng.uniform(-30, 30, 3))
        f = rng.uniform(600, 1200)
        K = np.array([[f, rng.uniform(-2, 2), rng.uniform(300, 340)],
                      [0, f * rng.uniform(0.95, 1.05), rng.uniform(220, 260)],
                      [0, 0, 1]])
        d = ([rng.uniform(-0.3, 0.0), rng.uniform(0, 0.1), rng.uniform(-1e-3, 1e-3),
              rng.uniform(-1e-3, 1e-3), 0.0] if distortion else None)
        cams.append(Camera.from_krt(jnp.asarray(K, dtype), jnp.asarray(R, dtype),
                                    jnp.asarray(t, dtype),
                                    None if d is None else jnp.asarray(d, dtype)))
    return Rig.from_cameras(cams, image_sizes=[(640, 480)] * V)


def random_points(rng, n, scale=120.0):
    """n points in a cube of side 2·scale mm around the origin: (n, 3)."""
    return rng.uniform(-scale, scale, (n, 3))


def same_up_to_scale(A, B):
    """Relative difference of two arrays after scaling B onto A (handles sign)."""
    A, B = np.asarray(A, float).ravel(), np.asarray(B, float).ravel()
    s = (A @ B) / (B @ B)
    return np.linalg.norm(A - s * B) / np.linalg.norm(A)
