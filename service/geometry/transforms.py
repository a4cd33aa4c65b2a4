"""Rigid transforms as 4x4 homogeneous matrices (float64).

Convention throughout the project: a transform `T_target_source` maps points
of the source frame into the target frame, `p_tgt = R @ p_src + t`, and
quaternions are scalar-last `(x, y, z, w)` like scipy's.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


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


def random_transform(
    rng: np.random.Generator, max_angle_deg: float = 180.0, max_translation: float = 1.0
) -> np.ndarray:
    """A random rigid transform (4, 4) with rotation up to max_angle_deg and translation in a cube."""
    return make_transform(
        random_rotation(rng, max_angle_deg), rng.uniform(-max_translation, max_translation, size=3)
    )


def is_rigid(transform: np.ndarray, atol: float = 1e-6) -> bool:
    """True when transform (4, 4) is finite, has an orthonormal rotation with det +1 and last row 0 0 0 1."""
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4) or not np.all(np.isfinite(transform)):
        return False
    rotation = transform[:3, :3]
    return bool(
        np.allclose(rotation.T @ rotation, np.eye(3), atol=atol)
        and abs(np.linalg.det(rotation) - 1.0) < atol
        and np.allclose(transform[3], [0.0, 0.0, 0.0, 1.0], atol=atol)
    )
