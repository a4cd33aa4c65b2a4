"""Numpy + scipy geometry shared by training (export/) and serving (service/).

Small pure functions, vectorised; shapes and units are stated per function.
"""

from .anchors import compute_anchors, matched_point_mask, patch_anchor_mask
from .kabsch import weighted_kabsch, weighted_kabsch_batch
from .lgr import (
    Correspondences,
    LGRConfig,
    LGRResult,
    extract_patch_correspondences,
    local_to_global_registration,
)
from .metrics import (
    DEFAULT_FAMILIES,
    KITTI_RRE_RTE,
    THREEDMATCH_RMSE,
    THREEDMATCH_RRE_RTE,
    RecallThresholds,
    feature_match_recall,
    inlier_ratio,
    overlap_ratio,
    registration_recall,
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
)
from .neighbors import calibrate_limit, neighbor_counts, radius_neighbors
from .patches import Patches, point_to_node_partition
from .pyramid import Pyramid, PyramidConfig, build_pyramid, calibrate_neighbor_limits, stage_points
from .subsampling import grid_subsample
from .transforms import (
    apply,
    compose,
    interpolate_transform,
    invert,
    is_rigid,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_rotation,
    random_transform,
    rotation_error_deg,
    slerp_quaternion,
    translation_error,
)

__all__ = [name for name in dir() if not name.startswith("_")]
