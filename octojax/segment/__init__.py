"""SWA segmentation of a video volume (paper §3.1): the finest voxel graph, coarsening by
weighted aggregation, saliency, the segment pyramid, and silhouettes from clicks.

Work in progress: the pyramid and clicked silhouettes are built and unit-tested; the
automatic level choice, long-video windows and the accuracy benchmarks are not yet.
"""

from octojax.segment.coarsen import (
    Interpolation,
    galerkin,
    interpolation,
    normalized_saliency,
    saliency,
    select_seeds,
)
from octojax.segment.graph import FEATURES, Graph, dense_weights, voxel_graph
from octojax.segment.pyramid import (
    Level,
    Pyramid,
    SWAParams,
    auto_level,
    build_pyramid,
    labels,
    silhouettes,
)

__all__ = [
    "FEATURES",
    "Graph",
    "Interpolation",
    "Level",
    "Pyramid",
    "SWAParams",
    "auto_level",
    "build_pyramid",
    "dense_weights",
    "galerkin",
    "interpolation",
    "labels",
    "normalized_saliency",
    "saliency",
    "select_seeds",
    "silhouettes",
    "voxel_graph",
]
