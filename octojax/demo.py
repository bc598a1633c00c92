"""The built-in demo: the geometry stage end to end on a scene octojax makes itself.

A two-camera rig (640×480, 80° between the optical axes, lens distortion) films a 3D
calibration frame and an arm-like curve performing a reach (a bend travelling base → tip with
a minimum-jerk profile). The demo calibrates each camera from the frame's marked points (DLT +
Levenberg–Marquardt with radial distortion), undistorts and triangulates the curve's noisy 2D
projections, and measures everything against the truth. It writes the calibration in every
supported format. Once the full pipeline exists, ``octojax demo`` runs that instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from octojax.geometry import Camera, Rig, look_at, triangulate
from octojax.geometry.refine import fit_camera


@dataclass(frozen=True)
class GeometryDemoResult:
    """Figures of one demo run (pixels and millimetres)."""

    names: tuple  # camera names

    calibration_rms_px: np.ndarray  # (V,) reprojection RMS of the fitted cameras
    focal_error_percent: np.ndarray  # (V,) |f − f_true| / f_true
    centre_error_mm: np.ndarray  # (V,) optical-centre position error
    backbone_error_mm: dict  # median / p95 / max 3D error with the fitted cameras
    backbone_error_true_cameras_mm: dict  # same with the true cameras (noise floor)
    files: list


def demo_rig(baseline_deg: float = 80.0, distance_mm: float = 700.0) -> Rig:
    """Two 640×480 cameras on a circle around the workspace, ``baseline_deg`` apart."""
    cams = []
    for az in (-baseline_deg / 2, baseline_deg / 2):
        a = np.deg2rad(az)
        R, t = look_at([distance_mm * np.cos(a), distance_mm * np.sin(a), 150.0], (0, 0, 40))
        K = np.array([[900.0, 0.0, 320.0], [0.0, 900.0, 240.0], [0.0, 0.0, 1.0]])
        cams.append(Camera.from_krt(K, R, t, distortion=[-0.12, 0.08, 0.0, 0.0, 0.0]))
    return Rig.from_cameras(cams, names=("left", "right"), image_sizes=((640, 480),) * 2)


def calibration_frame(spacing_mm: float = 50.0, n: int = 4) -> np.ndarray:
    """Marker positions of a cubic calibration frame: an n×n×n lattice, (n³, 3) mm."""
    g = (np.arange(n) - (n - 1) / 2) * spacing_mm
    X, Y, Z = np.meshgrid(g, g, g + 40.0, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)


def reaching_backbones(T: int = 20, n: int = 100, length_mm: float = 200.0) -> np.ndarray:
    """A bend travelling base → tip along a nearly planar arm: (T, n, 3) mm."""
    s = np.linspace(0.0, length_mm, n)
    tau = np.linspace(0.0, 1.0, T)
    s_bend = length_mm * (0.1 + 0.8 * (10 * tau**3 - 15 * tau**4 + 6 * tau**5))
    out = np.empty((T, n, 3))
    for k in range(T):
        kappa = 0.03 * np.exp(-0.5 * ((s - s_bend[k]) / 15.0) ** 2)  # 1/mm, bump at the bend
        theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
        ds = np.diff(s, prepend=0.0)
        xy = np.stack([np.cumsum(np.cos(theta) * ds), np.cumsum(np.sin(theta) * ds)], axis=1)
        z = 0.05 * xy[:, 0] * np.sin(np.pi * tau[k])  # mild out-of-plane component
        out[k] = np.stack([xy[:, 0] - length_mm / 2, xy[:, 1] - 30.0, z + 40.0], axis=1)
    return out


def _stats(err: np.ndarray) -> dict:
    return {"median": float(np.median(err)), "p95": float(np.percentile(err, 95)),
            "max": float(np.max(err))}


def run_geometry_demo(out_dir: str | Path, seed: int = 0, noise_px: float = 0.3
                      ) -> GeometryDemoResult:
    """Run the geometry demo and write its files into ``out_dir``."""
    from octojax.io import write_calibration
    from octojax.io.points import write_points_csv

    rng = np.random.default_rng(seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig = demo_rig()

    frame = calibration_frame()
    marked = np.asarray(rig.project(jnp.asarray(frame)))  # (N, V, 2)
    marked = marked + rng.normal(scale=noise_px, size=marked.shape)
    fits = [fit_camera(frame, marked[:, v], distortion="radial") for v in range(len(rig))]
    fitted = Rig.from_cameras([f.camera for f in fits], rig.names, rig.image_sizes)

    truth = reaching_backbones()
    seen = np.asarray(rig.project(jnp.asarray(truth)))  # (T, n, V, 2)
    seen = seen + rng.normal(scale=noise_px, size=seen.shape)
    est = np.asarray(triangulate(fitted.P, fitted.undistort_points(jnp.asarray(seen))))
    ref = np.asarray(triangulate(rig.P, rig.undistort_points(jnp.asarray(seen))))

    files = [
        write_calibration(fitted, out / "calibration.toml", format="octojax"),
        write_calibration(fitted, out / "calibration_anipose.toml", format="anipose"),
        write_calibration(fitted, out / "calibration_opencv.yml", format="opencv"),
    ]
    T, n, _ = est.shape
    table = np.column_stack([np.repeat(np.arange(T), n), np.tile(np.arange(n), T),
                             est.reshape(-1, 3)])
    files.append(write_points_csv(out / "backbones_3d.csv", table,
                                  ["frame", "point", "x_mm", "y_mm", "z_mm"]))
    f_true, f_fit = np.asarray(rig.cameras.focal), np.asarray(fitted.cameras.focal)
    return GeometryDemoResult(
        names=fitted.names,
        calibration_rms_px=np.array([float(f.rms) for f in fits]),
        focal_error_percent=100 * np.abs(f_fit - f_true).mean(axis=1) / f_true.mean(axis=1),
        centre_error_mm=np.linalg.norm(np.asarray(fitted.cameras.center)
                                       - np.asarray(rig.cameras.center), axis=1),
        backbone_error_mm=_stats(np.linalg.norm(est - truth, axis=-1)),
        backbone_error_true_cameras_mm=_stats(np.linalg.norm(ref - truth, axis=-1)),
        files=[str(f) for f in files],
    )
