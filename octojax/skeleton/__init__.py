"""Skeletons of silhouettes (paper §3.2): the Poisson skeletal measure, then backbone curves."""

from octojax.skeleton.backbone import (
    FLAGS,
    Backbone,
    BackboneParams,
    describe_flags,
    trace_backbone,
    track_backbones,
)
from octojax.skeleton.curve import resample_by_arc_length
from octojax.skeleton.measure import (
    ridge_maxima,
    skeletal_measure,
    skeletal_points,
    skeletal_points_and_solution,
    skeletal_points_from_masks,
)
from octojax.skeleton.poisson import (
    RESULT_MAX_STEPS,
    RESULT_NOT_FINITE,
    RESULT_SUCCESS,
    PoissonParams,
    PoissonSolution,
    poisson_operator,
    solve_poisson,
    solve_poisson_stack,
    window_shape,
)
from octojax.skeleton.strokes import prune, thin

__all__ = [
    "FLAGS",
    "Backbone",
    "BackboneParams",
    "describe_flags",
    "prune",
    "resample_by_arc_length",
    "thin",
    "trace_backbone",
    "track_backbones",
    "PoissonParams",
    "PoissonSolution",
    "RESULT_MAX_STEPS",
    "RESULT_NOT_FINITE",
    "RESULT_SUCCESS",
    "poisson_operator",
    "ridge_maxima",
    "skeletal_measure",
    "skeletal_points",
    "skeletal_points_and_solution",
    "skeletal_points_from_masks",
    "solve_poisson",
    "solve_poisson_stack",
    "window_shape",
]
