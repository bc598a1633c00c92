"""Synthetic multi-camera recordings of elongated bodies with exact ground truth."""

from octojax.synth.movements import PRESETS, Movement, make_movement, radius_profile
from octojax.synth.scene import (
    DIFFICULTIES,
    Annotations,
    CalibrationObject,
    Difficulty,
    Scene,
    make_rig,
    make_scene,
)

__all__ = [
    "DIFFICULTIES",
    "PRESETS",
    "Annotations",
    "CalibrationObject",
    "Difficulty",
    "Movement",
    "Scene",
    "make_movement",
    "make_rig",
    "make_scene",
    "radius_profile",
]
