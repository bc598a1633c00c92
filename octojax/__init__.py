"""octojax: markerless 3D motion capture of soft elongated bodies from calibrated videos.

Zelman et al. (2009), J. Neurosci. Methods 182:97–109, in JAX. Stages live in subpackages
(``octojax.geometry`` …); the most used names are re-exported here.
"""

from octojax import analysis, geometry, io
from octojax.analysis import Kinematics, KinematicsParams, kinematics
from octojax.errors import CalibrationFileError, InputError
from octojax.geometry import (
    Camera,
    Rig,
    calibrate_checkerboard,
    calibrate_dlt,
    fit_camera,
    fundamental_from_projections,
    refine_calibration,
    triangulate,
)
from octojax.io import read_calibration, write_calibration

__version__ = "0.1.0"

__all__ = [
    "CalibrationFileError",
    "Camera",
    "InputError",
    "Kinematics",
    "KinematicsParams",
    "Rig",
    "analysis",
    "calibrate_checkerboard",
    "calibrate_dlt",
    "fit_camera",
    "fundamental_from_projections",
    "geometry",
    "io",
    "kinematics",
    "read_calibration",
    "refine_calibration",
    "triangulate",
    "write_calibration",
]
