"""Depth images (16-bit PNG) back-projected into camera-frame points through pinhole intrinsics.

A pixel (u, v) (column, row, from the top-left corner) with raw depth d becomes

    z = d / depth_scale,   x = (u - cx) z / fx,   y = (v - cy) z / fy

in metres, in the camera frame (x right, y down, z forward, the OpenCV and Kinect convention).
depth_scale is raw units per metre: 1000 for millimetres (7-Scenes, 3DMatch, ScanNet, most
RealSense and Azure Kinect recordings), 5000 for TUM RGB-D. Raw 0 is "no measurement" in every
one of these conventions and 65535 is 7-Scenes' invalid marker (65 m at 1000 per metre, 13 m
at 5000: past any depth camera's range), so both are dropped.

PNG decoding is Pillow's. The image size is checked against the point limit before the pixels
are decoded, so a small file that declares a huge image is refused without allocating it.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import (
    DepthCameraError,
    FormatLibraryMissingError,
    InvalidPointCloudError,
    MissingIntrinsicsError,
    PointCloudDecodeError,
    UnsupportedFormatError,
)

# Raw depth units per metre, by the name of the dataset convention.
DEPTH_SCALES: dict[str, float] = {"tum": 5000.0, "7scenes": 1000.0, "3dmatch": 1000.0, "mm": 1000.0}
DEFAULT_DEPTH_SCALE = 1000.0
# Raw values that mean "no depth here" rather than a distance.
INVALID_DEPTHS = (0, 65535)
# Without a caller's point limit, the largest image decoded (Pillow's own bomb threshold).
MAX_PIXELS_WITHOUT_LIMIT = 89_478_485


@dataclass(frozen=True)
class DepthCamera:
    """Pinhole intrinsics in pixels and the depth scale (raw units per metre) of a depth image."""

    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = DEFAULT_DEPTH_SCALE

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, self.depth_scale)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise DepthCameraError(f"intrinsics and depth scale must be finite numbers, got {values}")
        if self.fx <= 0 or self.fy <= 0:
            raise DepthCameraError(f"focal lengths must be positive pixels, got fx={self.fx:g}, fy={self.fy:g}")
        if self.depth_scale <= 0:
            raise DepthCameraError(f"the depth scale (raw units per metre) must be positive, got {self.depth_scale:g}")


def intrinsics_from_text(text: str, what: str = "intrinsics") -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from four numbers `fx,fy,cx,cy`, or from the nine numbers of the 3x3 camera
    matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (rows; commas, spaces, tabs or newlines between)."""
    words = text.replace(",", " ").split()
    try:
        values = [float(word) for word in words]
    except ValueError:
        raise DepthCameraError(f"{what}: expected numbers (fx,fy,cx,cy or a 3x3 camera matrix), got {text[:80]!r}") from None
    if len(values) == 4:
        fx, fy, cx, cy = values
        return fx, fy, cx, cy
    if len(values) == 9:
        matrix = np.array(values).reshape(3, 3)
        # a pinhole without skew: the zeros and the last row are checked, not assumed
        if matrix[0, 1] != 0 or matrix[1, 0] != 0 or not np.array_equal(matrix[2], [0, 0, 1]):
            raise DepthCameraError(f"{what}: a camera matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                                   f"got {matrix.tolist()}")
        return float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2])
    raise DepthCameraError(f"{what}: expected 4 numbers (fx,fy,cx,cy) or 9 (a 3x3 camera matrix), got {len(values)}")


def parse_depth_scale(value: str | float | None) -> float:
    """Raw depth units per metre from a number or a convention name (tum, 7scenes, 3dmatch, mm);
    None gives the default, 1000 (millimetres)."""
    if value is None:
        return DEFAULT_DEPTH_SCALE
    if isinstance(value, str):
        key = value.strip().lower()
        if key.replace("-", "") in DEPTH_SCALES:  # 7-scenes, 3dmatch
            return DEPTH_SCALES[key.replace("-", "")]
        try:
            value = float(key)
        except ValueError:
            raise DepthCameraError(f"depth scale: expected raw units per metre or one of "
                                   f"{', '.join(DEPTH_SCALES)}, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise DepthCameraError(f"depth scale must be a positive number of raw units per metre, got {value!r}")
    return float(value)


def camera_from_text(intrinsics: str | None, depth_scale: str | float | None) -> DepthCamera | None:
    """The camera of an HTTP upload's form fields (numbers only: a server reads no paths);
    None when no intrinsics were given."""
    if intrinsics is None:
        return None
    return DepthCamera(*intrinsics_from_text(intrinsics), depth_scale=parse_depth_scale(depth_scale))


def camera_from_argument(intrinsics: str | None, depth_scale: str | float | None) -> DepthCamera | None:
    """The camera of the command line: `--intrinsics` is `fx,fy,cx,cy` or a text file holding
    those four numbers or the 3x3 camera matrix (as 7-Scenes' camera-intrinsics.txt)."""
    if intrinsics is None:
        return None
    path = Path(intrinsics)
    if path.is_file():
        return DepthCamera(*intrinsics_from_text(path.read_text(errors="replace"), f"--intrinsics {path}"),
                           depth_scale=parse_depth_scale(depth_scale))
    try:
        values = [float(word) for word in intrinsics.replace(",", " ").split()]
    except ValueError:
        raise DepthCameraError(f"--intrinsics {intrinsics}: no such file, and not fx,fy,cx,cy") from None
    return DepthCamera(*intrinsics_from_text(" ".join(map(repr, values)), "--intrinsics"),
                       depth_scale=parse_depth_scale(depth_scale))


def depth_to_points(depth: np.ndarray, camera: DepthCamera) -> np.ndarray:
    """(H, W) raw depth (unsigned integers) -> (N, 3) float64 camera-frame points in metres, one
    per valid pixel, in row-major pixel order."""
    rows, columns = np.nonzero(~np.isin(depth, INVALID_DEPTHS))
    z = depth[rows, columns].astype(np.float64) / camera.depth_scale
    x = (columns - camera.cx) * z / camera.fx
    y = (rows - camera.cy) * z / camera.fy
    return np.stack([x, y, z], axis=1)


def decode_depth_png(data: bytes, name: str = "<upload>", camera: DepthCamera | None = None,
                     max_points: int | None = None) -> np.ndarray:
    """A 16-bit single-channel PNG depth image -> (N, 3) float64 camera-frame points in metres.

    Raises MissingIntrinsicsError without a camera, UnsupportedFormatError for an image that is
    not 16-bit single channel, PointCloudDecodeError for a corrupt file, InvalidPointCloudError
    for one with more pixels than max_points (checked before decoding).
    """
    if camera is None:
        raise MissingIntrinsicsError(
            f"{name}: a depth image needs the camera intrinsics (--intrinsics fx,fy,cx,cy or a file on the "
            "command line, the `intrinsics` form field over HTTP) and its depth scale")
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError:
        raise FormatLibraryMissingError(f"{name}: reading depth PNGs needs Pillow (pip install pillow)") from None
    try:
        image = Image.open(io.BytesIO(data), formats=["PNG"])
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise PointCloudDecodeError(f"{name}: not a readable PNG ({exc})") from None
    with image:
        width, height = image.size
        pixel_limit = max_points if max_points is not None else MAX_PIXELS_WITHOUT_LIMIT
        if width * height > pixel_limit:
            raise InvalidPointCloudError(f"{name}: a {width}x{height} depth image has more pixels than the limit "
                                         f"of {pixel_limit} points")
        # Pillow opens 16-bit greyscale as I;16 (or I;16B/L); "I" is 32-bit, accepted if in 16-bit range
        if not (image.mode.startswith("I;16") or image.mode == "I"):
            raise UnsupportedFormatError(f"{name}: a depth image must be 16-bit single channel, this PNG is "
                                         f"{image.mode} (a colour or 8-bit image?)")
        try:
            depth = np.asarray(image)
        except (OSError, SyntaxError, ValueError) as exc:
            raise PointCloudDecodeError(f"{name}: corrupt or truncated PNG ({exc})") from None
    if depth.ndim != 2:
        raise UnsupportedFormatError(f"{name}: a depth image must be single channel, got shape {depth.shape}")
    if depth.dtype.kind == "i" and (depth.min(initial=0) < 0 or depth.max(initial=0) > 65535):
        raise UnsupportedFormatError(f"{name}: depth values outside 16-bit range")
    return depth_to_points(depth, camera)
