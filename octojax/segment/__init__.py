"""SWA segmentation of a video volume (paper §3.1): the finest voxel graph, coarsening by
weighted aggregation, saliency, the segment pyramid, and silhouettes from clicks.

:func:`segment_video` is the user-facing entry: a whole video's silhouettes from clicks,
in overlapping time windows at a reduced scale.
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
    Segments,
    SWAParams,
    auto_level,
    build_pyramid,
    clicked_segments,
    labels,
    level_labels,
    propose_level,
    segments,
    silhouettes,
)
from octojax.segment.video import (
    SegmentationParams,
    VideoSegmentation,
    segment_video,
    segmentation_params,
)

__all__ = [
    "FEATURES",
    "Graph",
    "Interpolation",
    "Level",
    "Pyramid",
    "SWAParams",
    "Segments",
    "SegmentationParams",
    "VideoSegmentation",
    "auto_level",
    "clicked_segments",
    "build_pyramid",
    "dense_weights",
    "galerkin",
    "interpolation",
    "labels",
    "level_labels",
    "normalized_saliency",
    "propose_level",
    "saliency",
    "segment_video",
    "segments",
    "segmentation_params",
    "select_seeds",
    "silhouettes",
    "voxel_graph",
]
