"""Errors raised while reading and checking point clouds.

They are `amr.errors.InputError`s with a stable machine-readable `code`; the
HTTP status each kind gets is the API's business (amr/api/errors.py). Like every
InputError they are ValueErrors too, so callers that only know "bad input" can
still catch them in one place.
"""

from __future__ import annotations

from amr.errors import InputError


class PointCloudError(InputError):
    """Base class: the input is not a usable point cloud."""

    code: str = "point_cloud_error"


class UnsupportedFormatError(PointCloudError):
    """The file type or a variant of it (encoding, layout) is not supported."""

    code = "unsupported_format"


class PointCloudDecodeError(PointCloudError):
    """The file claims a supported format but is corrupt or truncated."""

    code = "decode_error"


class InvalidPointCloudError(PointCloudError):
    """The file decoded, but the points are unusable (NaN, too few, degenerate...)."""

    code = "invalid_point_cloud"


class PairSetError(InputError):
    """A pair set (pairs.json, gt.log, KITTI poses) is malformed or refers to missing scans."""

    code = "invalid_pair_set"


class FormatLibraryMissingError(UnsupportedFormatError):
    """The format is read through an optional library that is not installed here."""

    code = "format_library_missing"


class DepthCameraError(PointCloudError):
    """A depth image cannot be turned into points: intrinsics or depth scale missing or invalid."""

    code = "invalid_depth_camera"


class MissingIntrinsicsError(DepthCameraError):
    """A depth image came without the camera intrinsics that back-projecting it needs."""

    code = "missing_intrinsics"
