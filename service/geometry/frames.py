"""Model frames: each cloud centred on its own centroid and scaled to the model's units.

The networks work in metres at 3DMatch's scale. Data whose natural voxel is
`voxel_size` (in its own units) is scaled by REFERENCE_VOXEL / voxel_size, and each
cloud is centred on its own centroid, so coordinates stay small whatever frame the
caller's scans come in. Transforms move between the two frames with the functions here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .transforms import make_transform

# The model works in metres at 3DMatch's scale: data whose natural voxel is
# `voxel_size` (in its own units) is scaled by REFERENCE_VOXEL / voxel_size.
REFERENCE_VOXEL = 0.025


@dataclass(frozen=True)
class ScaledFrame:
    """Maps a cloud's coordinates to model units: x_model = rotation @ (x - centre) * scale.

    rotation: (3, 3), or None for the identity. The networks are not rotation invariant, so a
    rotation hypothesis encodes the source in a turned model frame; the transforms below
    undo the turn, so every estimate comes back in the caller's frame.
    """

    centre: np.ndarray
    scale: float
    rotation: np.ndarray | None = None

    def to_model(self, points: np.ndarray) -> np.ndarray:
        centred = (np.asarray(points, dtype=np.float64) - self.centre) * self.scale
        return centred if self.rotation is None else centred @ self.rotation.T

    def to_data(self, points_model: np.ndarray) -> np.ndarray:
        """The inverse of to_model: (N, 3) model units back to the cloud's own coordinates."""
        points = np.asarray(points_model, dtype=np.float64)
        if self.rotation is not None:
            points = points @ self.rotation
        return points / self.scale + self.centre

    @property
    def rotation_matrix(self) -> np.ndarray:
        return np.eye(3) if self.rotation is None else self.rotation


def transform_to_data_units(
    transform_model: np.ndarray, src_frame: ScaledFrame, tgt_frame: ScaledFrame
) -> np.ndarray:
    """A transform (4, 4) between the model frames of source and target, back in the data frames.

    Both frames share one scale (the pair is registered at one voxel)."""
    tgt_rotation = tgt_frame.rotation_matrix
    rotation = tgt_rotation.T @ transform_model[:3, :3] @ src_frame.rotation_matrix
    translation = (tgt_rotation.T @ transform_model[:3, 3] / tgt_frame.scale + tgt_frame.centre
                   - rotation @ src_frame.centre)
    return make_transform(rotation, translation)


def transform_to_model_units(
    transform_data: np.ndarray, src_frame: ScaledFrame, tgt_frame: ScaledFrame
) -> np.ndarray:
    """The inverse of transform_to_data_units: a data-frame transform (4, 4) between the model frames."""
    rotation_data = transform_data[:3, :3]
    tgt_rotation = tgt_frame.rotation_matrix
    rotation = tgt_rotation @ rotation_data @ src_frame.rotation_matrix.T
    translation = tgt_frame.scale * tgt_rotation @ (rotation_data @ src_frame.centre + transform_data[:3, 3]
                                                    - tgt_frame.centre)
    return make_transform(rotation, translation)
