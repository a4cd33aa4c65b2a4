"""Classical registration baselines (FPFH + RANSAC / FGR, ICP / VGICP refinement), run as well as they can be.

Open3D does the features, global registration and ICP; small_gicp (optional)
does VGICP. See `ClassicalConfig` for the parameters and how they were tuned.
"""

from .classical import (
    GICP_AVAILABLE,
    GLOBAL_METHODS,
    REFINE_METHODS,
    ClassicalPipeline,
    Features,
    fgr,
    fpfh_ransac,
    gicp_refine,
    icp_refine,
    preprocess,
    register_classical,
)
from .config import ClassicalConfig

__all__ = [
    "GICP_AVAILABLE",
    "GLOBAL_METHODS",
    "REFINE_METHODS",
    "ClassicalConfig",
    "ClassicalPipeline",
    "Features",
    "fgr",
    "fpfh_ransac",
    "gicp_refine",
    "icp_refine",
    "preprocess",
    "register_classical",
]
