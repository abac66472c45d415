"""GSAT network: pillar encoder + scatter, 2D backbone and neck, traversability head, inference wrapper."""

from gsat.model.backbone import Backbone, Neck, upsample_aligned
from gsat.model.head import TraversabilityHead
from gsat.model.net import CellOutput, DenseMaps, GSATInference, GSATNet, build_model, count_parameters
from gsat.model.pillar_encoder import PillarEncoder, linear_cell_index, point_mask, scatter_to_canvas

__all__ = [
    "Backbone",
    "CellOutput",
    "DenseMaps",
    "GSATInference",
    "GSATNet",
    "Neck",
    "PillarEncoder",
    "TraversabilityHead",
    "build_model",
    "count_parameters",
    "linear_cell_index",
    "point_mask",
    "scatter_to_canvas",
    "upsample_aligned",
]
