"""Checks that an array is a usable point cloud: (N, 3), finite, not degenerate."""

from __future__ import annotations

import numpy as np

from .errors import InvalidPointCloudError

# Degeneracy tolerances, relative so they hold in any unit (mm, m, km).
# A cloud whose spread is below IDENTICAL_RTOL of its coordinate magnitude is
# a single point up to float rounding.
IDENTICAL_RTOL = 1e-9
# A cloud whose second principal spread is below LINE_RTOL of the first lies
# on a line: no rotation about that line is observable.
LINE_RTOL = 1e-6
# Rounding to the input's float type scatters a perfect line by about one ulp
# of the coordinate magnitude (float32, how most scanners store points: 1.2e-7;
# float64: 2.2e-16); allow a few ulps of the type the points came in. A fixed
# float32-sized allowance would call georeferenced float64 scans (coordinates
# near 1e6 m) lines.
QUANTISATION_ULPS = 4.0


def validate_points(
    points: np.ndarray,
    name: str = "cloud",
    min_points: int = 3,
    max_points: int | None = None,
    check_degenerate: bool = True,
) -> np.ndarray:
    """Returns `points` as a C-contiguous float64 (N, 3) array, or raises.

    Args:
        points: array-like (N, 3) of real numbers, any unit.
        name: what to call the cloud in messages (usually the file name).
        min_points: fewest points accepted.
        max_points: most points accepted, None for no limit.
        check_degenerate: reject clouds whose points are all identical or all
            on one line. Only applied when N >= 3: a caller that lowered
            `min_points` below 3 has explicitly accepted tiny clouds.

    Raises:
        InvalidPointCloudError: wrong shape or dtype, empty, non-finite
            values, too few or too many points, degenerate.
    """
    array = _as_real_array(points, name)
    if array.ndim != 2 or array.shape[1] != 3:
        raise InvalidPointCloudError(
            f"{name}: expected an (N, 3) array of x, y, z, got shape {array.shape}"
        )
    n = array.shape[0]
    if n == 0:
        raise InvalidPointCloudError(f"{name}: contains no points")
    resolution = float(np.finfo(array.dtype).eps) if array.dtype.kind == "f" else 0.0
    array = np.ascontiguousarray(array, dtype=np.float64)
    bad_rows = int(np.count_nonzero(~np.isfinite(array).all(axis=1)))
    if bad_rows:
        raise InvalidPointCloudError(f"{name}: {bad_rows} of {n} points are NaN or infinite")
    if n < min_points:
        raise InvalidPointCloudError(f"{name}: {n} points, at least {min_points} are required")
    if max_points is not None and n > max_points:
        raise InvalidPointCloudError(f"{name}: {n} points exceed the limit of {max_points}")
    if check_degenerate and n >= 3:
        _check_not_degenerate(array, name, resolution)
    return array


def _as_real_array(points: np.ndarray, name: str) -> np.ndarray:
    """Converts to an ndarray, refusing object, structured, bool and complex data."""
    try:
        array = np.asarray(points)
    except (TypeError, ValueError) as exc:
        raise InvalidPointCloudError(f"{name}: not convertible to a numeric array ({exc})") from exc
    if array.dtype.kind not in "iuf":
        raise InvalidPointCloudError(
            f"{name}: expected real numbers, got an array of dtype {array.dtype}"
        )
    return array


def principal_spreads(points: np.ndarray) -> np.ndarray:
    """Root-mean-square spread of (N, 3) points along each principal axis, descending.

    These are the singular values of the centred cloud divided by sqrt(N);
    computed from the 3x3 covariance so large clouds cost one pass, no SVD of (N, 3).
    Returns (3,) float64 in the unit of the points.
    """
    centred = points - points.mean(axis=0)
    covariance = centred.T @ centred / len(points)
    eigenvalues = np.linalg.eigvalsh(covariance)[::-1]
    # eigvalsh may return -1e-20 for a zero spread; clamp before the sqrt.
    return np.sqrt(np.clip(eigenvalues, 0.0, None))


def _on_a_line(spreads: np.ndarray, magnitude: float, resolution: float) -> bool:
    return bool(spreads[1] <= LINE_RTOL * spreads[0] + QUANTISATION_ULPS * resolution * magnitude)


def _core_on_a_line(points: np.ndarray, resolution: float) -> bool:
    """The line test again on the cloud's core (the CORE_SHARE of points nearest its median): a
    few far outliers stretch the first spread until a real surface looks like a line."""
    distances = np.linalg.norm(points - np.median(points, axis=0), axis=1)
    core = points[distances <= np.quantile(distances, CORE_SHARE)]
    if len(core) < 3:
        return True
    return _on_a_line(principal_spreads(core), float(np.abs(core).max()), resolution)


CORE_SHARE = 0.98


def _check_not_degenerate(points: np.ndarray, name: str, resolution: float) -> None:
    """points (N, 3); resolution: relative precision of the type they came in (0 for integers)."""
    spreads = principal_spreads(points)
    magnitude = float(np.abs(points).max())
    if spreads[0] <= IDENTICAL_RTOL * max(magnitude, 1e-300):
        raise InvalidPointCloudError(f"{name}: degenerate, all {len(points)} points are identical")
    if _on_a_line(spreads, magnitude, resolution) and _core_on_a_line(points, resolution):
        raise InvalidPointCloudError(
            f"{name}: degenerate, all {len(points)} points lie on one line "
            f"(principal spreads {spreads[0]:.3g}, {spreads[1]:.3g}, {spreads[2]:.3g})"
        )
