"""File input/output: calibration files (octojax TOML, DLT CSV, anipose TOML, OpenCV YAML/XML)."""

from octojax.io.arrays import read_npz, write_npz
from octojax.io.calibration import CALIBRATION_FORMATS, read_calibration, write_calibration
from octojax.io.video import read_video, video_info, write_image_folder, write_video

__all__ = [
    "CALIBRATION_FORMATS",
    "read_calibration",
    "write_calibration",
    "read_video",
    "write_video",
    "write_image_folder",
    "video_info",
    "read_npz",
    "write_npz",
]
