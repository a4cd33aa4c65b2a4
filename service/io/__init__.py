"""Point cloud I/O without torch: file formats, validation and evaluation pair sets.

Readers return (N, 3) float64 arrays in the file's unit; errors derive from
`PointCloudError` (an `amr.errors.InputError`) and carry a stable `code`.
"""

from .clouds import (
    SUPPORTED_FORMATS,
    WRITABLE_FORMATS,
    decode_point_cloud,
    decode_velodyne_bin,
    format_from_path,
    normalize_format,
    read_point_cloud,
    read_velodyne_bin,
    write_point_cloud,
)
from .depth import (
    DEPTH_SCALES,
    DepthCamera,
    camera_from_argument,
    camera_from_text,
    decode_depth_png,
    depth_to_points,
)
from .e57 import decode_e57, read_e57_file
from .errors import (
    DepthCameraError,
    FormatLibraryMissingError,
    InvalidPointCloudError,
    MissingIntrinsicsError,
    PointCloudDecodeError,
    PointCloudError,
    UnsupportedFormatError,
)
from .files import write_atomically
from .las import decode_las
from .npy import decode_npy, encode_npy
from .pairsets import (
    CONVENTION,
    Pair,
    PairSet,
    check_transform,
    kitti_distance_pairs,
    load_3dmatch,
    load_cloud,
    load_kitti,
    load_pair_set,
    load_pair_sets,
    load_pairs_json,
    save_cloud_npy,
    write_pair_set,
)
from .pcd import decode_pcd, encode_pcd
from .ply import decode_ply, encode_ply
from .text import decode_xyz, encode_xyz
from .validate import principal_spreads, validate_points

__all__ = [
    "CONVENTION",
    "DEPTH_SCALES",
    "SUPPORTED_FORMATS",
    "WRITABLE_FORMATS",
    "DepthCamera",
    "DepthCameraError",
    "FormatLibraryMissingError",
    "InvalidPointCloudError",
    "MissingIntrinsicsError",
    "Pair",
    "PairSet",
    "PointCloudDecodeError",
    "PointCloudError",
    "UnsupportedFormatError",
    "camera_from_argument",
    "camera_from_text",
    "check_transform",
    "decode_depth_png",
    "decode_e57",
    "decode_las",
    "decode_npy",
    "decode_pcd",
    "decode_ply",
    "decode_point_cloud",
    "decode_velodyne_bin",
    "decode_xyz",
    "depth_to_points",
    "encode_npy",
    "encode_pcd",
    "encode_ply",
    "encode_xyz",
    "format_from_path",
    "kitti_distance_pairs",
    "load_3dmatch",
    "load_cloud",
    "load_kitti",
    "load_pair_set",
    "load_pair_sets",
    "load_pairs_json",
    "normalize_format",
    "principal_spreads",
    "read_e57_file",
    "read_point_cloud",
    "read_velodyne_bin",
    "save_cloud_npy",
    "validate_points",
    "write_pair_set",
    "write_atomically",
    "write_point_cloud",
]
