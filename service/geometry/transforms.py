"""Rigid transforms as 4x4 homogeneous matrices (float64).

Convention throughout the project: a transform `T_target_source` maps points
of the source frame into the target frame, `p_tgt = R @ p_src + t`, and
quaternions are scalar-last `(x, y, z, w)` like scipy's.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from amr.errors import AmrError


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Builds a transform from rotation (..., 3, 3) and translation (..., 3).

    Returns (..., 4, 4) float64.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    batch_shape = rotation.shape[:-2]
    transform = np.zeros(batch_shape + (4, 4), dtype=np.float64)
    transform[..., :3, :3] = rotation
    transform[..., :3, 3] = translation
    transform[..., 3, 3] = 1.0
    return transform


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Composes transforms left to right as matrices: compose(A, B) = A @ B (apply B first)."""
    result = np.eye(4)
    for transform in transforms:
        result = result @ np.asarray(transform, dtype=np.float64)
    return result


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverts rigid transforms (..., 4, 4) exactly (R^T, -R^T t), without a general inverse."""
    transform = np.asarray(transform, dtype=np.float64)
    rotation_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    translation = transform[..., :3, 3]
    return make_transform(rotation_t, -np.einsum("...ij,...j->...i", rotation_t, translation))


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Applies a transform (4, 4) to points (N, 3); returns (N, 3) in the points' dtype."""
    points = np.asarray(points)
    transform = np.asarray(transform, dtype=np.float64)
    moved = points @ transform[:3, :3].T.astype(points.dtype) + transform[:3, 3].astype(points.dtype)
    return moved


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternions (..., 4) to rotation matrices (..., 3, 3); normalises first."""
    quaternion = np.asarray(quaternion, dtype=np.float64)
    norm = np.linalg.norm(quaternion, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("zero quaternion has no rotation")
    return Rotation.from_quat((quaternion / norm).reshape(-1, 4)).as_matrix().reshape(
        quaternion.shape[:-1] + (3, 3)
    )


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to scalar-last unit quaternions (..., 4) with w >= 0."""
    rotation = np.asarray(rotation, dtype=np.float64)
    quaternion = Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_quat()
    quaternion = np.where(quaternion[:, 3:4] < 0, -quaternion, quaternion)
    return quaternion.reshape(rotation.shape[:-2] + (4,))


def slerp_quaternion(q0: np.ndarray, q1: np.ndarray, alpha: float | np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (..., 4) along the short arc.

    alpha = 0 gives q0, alpha = 1 gives q1 (up to sign).
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)  # q and -q are the same rotation: take the short arc
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-8  # nearly equal: linear interpolation is exact to first order
    safe_sin = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe_sin)
    w1 = np.where(near, alpha, np.sin(alpha * theta) / safe_sin)
    result = w0 * q0 + w1 * q1
    return result / np.linalg.norm(result, axis=-1, keepdims=True)


def interpolate_transform(start: np.ndarray, end: np.ndarray, alpha: float) -> np.ndarray:
    """Slerp on rotation, linear on translation, between transforms (4, 4).

    This is AMR's degradation path: alpha = 0 gives `start` (the prior),
    alpha = 1 gives `end` (the ground truth).
    """
    start = np.asarray(start, dtype=np.float64)
    end = np.asarray(end, dtype=np.float64)
    q = slerp_quaternion(matrix_to_quaternion(start[:3, :3]), matrix_to_quaternion(end[:3, :3]), alpha)
    translation = (1.0 - alpha) * start[:3, 3] + alpha * end[:3, 3]
    return make_transform(quaternion_to_matrix(q), translation)


def rotation_error_deg(rotation_est: np.ndarray, rotation_gt: np.ndarray) -> np.ndarray:
    """Relative rotation error in degrees: the angle of R_gt^T R_est. Shapes (..., 3, 3) -> (...)."""
    relative = np.swapaxes(np.asarray(rotation_gt), -1, -2) @ np.asarray(rotation_est)
    cos = (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_error(translation_est: np.ndarray, translation_gt: np.ndarray) -> np.ndarray:
    """Euclidean translation error (..., 3) -> (...) in the units of the points."""
    return np.linalg.norm(np.asarray(translation_est) - np.asarray(translation_gt), axis=-1)


def random_rotation(rng: np.random.Generator, max_angle_deg: float = 180.0) -> np.ndarray:
    """A random rotation (3, 3): uniform axis, angle uniform in [0, max_angle_deg]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, max_angle_deg))
    return Rotation.from_rotvec(axis * angle).as_matrix()


def random_yaw_rotation(rng: np.random.Generator, max_yaw_deg: float = 180.0,
                        max_tilt_deg: float = 0.0) -> np.ndarray:
    """A random rotation (3, 3) of a levelled sensor's scan: a turn about z by an angle uniform in
    [-max_yaw_deg, max_yaw_deg], then a tilt of up to max_tilt_deg (uniform) about a uniformly
    random horizontal axis."""
    yaw = np.radians(rng.uniform(-max_yaw_deg, max_yaw_deg))
    heading = rng.uniform(0.0, 2.0 * np.pi)
    tilt = np.radians(rng.uniform(0.0, max_tilt_deg))
    tilt_rotation = Rotation.from_rotvec(tilt * np.array([np.cos(heading), np.sin(heading), 0.0]))
    return (tilt_rotation * Rotation.from_rotvec([0.0, 0.0, yaw])).as_matrix()


def random_transform(
    rng: np.random.Generator, max_angle_deg: float = 180.0, max_translation: float = 1.0
) -> np.ndarray:
    """A random rigid transform (4, 4) with rotation up to max_angle_deg and translation in a cube."""
    return make_transform(
        random_rotation(rng, max_angle_deg), rng.uniform(-max_translation, max_translation, size=3)
    )


# One tolerance for every rigid-transform check: |R^T R - I| and |det R - 1| at most this.
# Real trajectories (7-Scenes KinectFusion, written in float32) are off by up to ~1e-5, and a
# matrix typed in with 6 decimals by ~1e-6; a scaled or sheared matrix is off by far more.
RIGID_TOL = 1e-3


class NotRigidError(AmrError, ValueError):
    """A matrix that should be a rigid transform is not one (shape, finiteness, last row,
    rotation block). A ValueError so that option validators can raise it directly."""

    code = "not_rigid"


def check_rigid(matrix: object, what: str = "transform") -> np.ndarray:
    """`matrix` as a (4, 4) float64 rigid transform, or NotRigidError saying what is wrong.

    Checks the shape, finiteness, the last row (0, 0, 0, 1) and that the rotation block is
    orthonormal with determinant +1 (catches a scaled or mirrored matrix, or a 3x4 pose pasted
    in by mistake), all at RIGID_TOL.
    """
    try:
        transform = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise NotRigidError(f"{what} is not a numeric matrix") from exc
    if transform.shape != (4, 4):
        raise NotRigidError(f"{what} has shape {transform.shape}, expected (4, 4)")
    if not np.isfinite(transform).all():
        raise NotRigidError(f"{what} has non-finite entries")
    if np.abs(transform[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOL:
        raise NotRigidError(f"{what}: the last row is {transform[3].tolist()}, not [0, 0, 0, 1]")
    rotation = transform[:3, :3]
    error, det = float(np.abs(rotation.T @ rotation - np.eye(3)).max()), float(np.linalg.det(rotation))
    if error > RIGID_TOL or abs(det - 1.0) > RIGID_TOL:
        raise NotRigidError(f"{what}: the rotation block is not a proper rotation "
                            f"(|R^T R - I| = {error:.2g}, det = {det:.3f})")
    return transform


def is_rigid(transform: np.ndarray) -> bool:
    """True when transform passes `check_rigid`."""
    try:
        check_rigid(transform)
    except NotRigidError:
        return False
    return True
