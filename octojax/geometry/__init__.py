"""Multi-view geometry (paper §3.3): cameras, DLT calibration, refinement, triangulation."""

from octojax.geometry.camera import (
    Camera,
    compose_projection,
    decompose_projection,
    depth,
    distort,
    distortion_folds_inside,
    homogeneous,
    intrinsic_matrix,
    look_at,
    normalize_projection,
    project,
    rotation_matrix,
    rotation_vector,
    undistort_normalized,
)
from octojax.geometry.checkerboard import (
    CheckerboardCalibration,
    calibrate_checkerboard,
    find_checkerboard_corners,
)
from octojax.geometry.curve_matching import CurveMatch, match_curves
from octojax.geometry.dlt import (
    calibrate_dlt,
    dlt_coefficients,
    projection_from_dlt_coefficients,
    similarity_normalization,
)
from octojax.geometry.epipolar import (
    camera_centre_homogeneous,
    epipolar_lines,
    fundamental_from_projections,
    optimal_two_view_correction,
    sampson_distance,
)
from octojax.geometry.refine import (
    BundleAdjustment,
    CameraFit,
    fit_camera,
    refine_calibration,
)
from octojax.geometry.rig import Rig
from octojax.geometry.triangulate import reprojection_error, triangulate

__all__ = [
    "BundleAdjustment",
    "Camera",
    "CameraFit",
    "CheckerboardCalibration",
    "CurveMatch",
    "match_curves",
    "calibrate_checkerboard",
    "find_checkerboard_corners",
    "fit_camera",
    "refine_calibration",
    "Rig",
    "calibrate_dlt",
    "camera_centre_homogeneous",
    "compose_projection",
    "decompose_projection",
    "depth",
    "distort",
    "distortion_folds_inside",
    "dlt_coefficients",
    "epipolar_lines",
    "fundamental_from_projections",
    "homogeneous",
    "intrinsic_matrix",
    "look_at",
    "normalize_projection",
    "optimal_two_view_correction",
    "project",
    "projection_from_dlt_coefficients",
    "reprojection_error",
    "rotation_matrix",
    "rotation_vector",
    "sampson_distance",
    "similarity_normalization",
    "triangulate",
    "undistort_normalized",
]
