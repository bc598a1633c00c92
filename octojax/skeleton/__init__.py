"""Skeletons of silhouettes (paper §3.2): the Poisson skeletal measure, then backbone curves."""

from octojax.skeleton.measure import ridge_maxima, skeletal_measure, skeletal_points
from octojax.skeleton.poisson import (
    PoissonParams,
    PoissonSolution,
    poisson_operator,
    solve_poisson,
    solve_poisson_stack,
    window_shape,
)

__all__ = [
    "PoissonParams",
    "PoissonSolution",
    "poisson_operator",
    "ridge_maxima",
    "skeletal_measure",
    "skeletal_points",
    "solve_poisson",
    "solve_poisson_stack",
    "window_shape",
]
