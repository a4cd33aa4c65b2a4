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
    """Maps a cloud's coordinates to model units: x_model = (x - centre) * scale."""

    centre: np.ndarray
    scale: float

    def to_model(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.centre) * self.scale


def transform_to_data_units(
    transform_model: np.ndarray, src_frame: ScaledFrame, tgt_frame: ScaledFrame
) -> np.ndarray:
    """A transform (4, 4) between the model frames of source and target, back in the data frames."""
    rotation = transform_model[:3, :3]
    translation = transform_model[:3, 3] / tgt_frame.scale + tgt_frame.centre - rotation @ src_frame.centre
    return make_transform(rotation, translation)


def transform_to_model_units(
    transform_data: np.ndarray, src_frame: ScaledFrame, tgt_frame: ScaledFrame
) -> np.ndarray:
    """The inverse of transform_to_data_units: a data-frame transform (4, 4) between the model frames."""
    rotation = transform_data[:3, :3]
    translation = tgt_frame.scale * (rotation @ src_frame.centre + transform_data[:3, 3] - tgt_frame.centre)
    return make_transform(rotation, translation)
