"""File input/output: calibration files (octojax TOML, DLT CSV, anipose TOML, OpenCV YAML/XML)."""

from octojax.io.calibration import CALIBRATION_FORMATS, read_calibration, write_calibration

__all__ = ["CALIBRATION_FORMATS", "read_calibration", "write_calibration"]
