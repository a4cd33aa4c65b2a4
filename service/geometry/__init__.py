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
from .preprocess import PreparedCloud, PreprocessConfig, prepare_cloud, voxelise
from .pyramid import Pyramid, PyramidConfig, build_pyramid, calibrate_neighbor_limits, stage_points
from .subsampling import grid_subsample, random_subset
from .supervision import NodeCorrespondences, node_correspondences
from .transforms import (
    RIGID_TOL,
    NotRigidError,
    apply,
    check_rigid,
    compose,
    interpolate_transform,
    invert,
    is_rigid,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_rotation,
    random_transform,
    random_yaw_rotation,
    rotation_error_deg,
    slerp_quaternion,
    translation_error,
)

__all__ = [
    "node_correspondences",
    "NodeCorrespondences",
    "voxelise",
    "prepare_cloud",
    "PreprocessConfig",
    "PreparedCloud",
    "Correspondences",
    "DEFAULT_FAMILIES",
    "KITTI_RRE_RTE",
    "LGRConfig",
    "LGRResult",
    "Patches",
    "Pyramid",
    "PyramidConfig",
    "RecallThresholds",
    "THREEDMATCH_RMSE",
    "THREEDMATCH_RRE_RTE",
    "apply",
    "build_pyramid",
    "calibrate_limit",
    "calibrate_neighbor_limits",
    "compose",
    "compute_anchors",
    "extract_patch_correspondences",
    "feature_match_recall",
    "grid_subsample",
    "random_subset",
    "inlier_ratio",
    "interpolate_transform",
    "invert",
    "is_rigid",
    "check_rigid",
    "NotRigidError",
    "RIGID_TOL",
    "local_to_global_registration",
    "make_transform",
    "matched_point_mask",
    "matrix_to_quaternion",
    "neighbor_counts",
    "overlap_ratio",
    "patch_anchor_mask",
    "point_to_node_partition",
    "quaternion_to_matrix",
    "radius_neighbors",
    "random_rotation",
    "random_yaw_rotation",
    "random_transform",
    "registration_recall",
    "registration_rmse",
    "relative_rotation_error",
    "relative_translation_error",
    "rotation_error_deg",
    "slerp_quaternion",
    "stage_points",
    "translation_error",
    "weighted_kabsch",
    "weighted_kabsch_batch",
]
