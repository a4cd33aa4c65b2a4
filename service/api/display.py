"""What the viewer draws: both clouds subsampled for display, and every step's anchors."""

from __future__ import annotations

import base64

import numpy as np

from amr.geometry import random_subset
from amr.runtime.runtime import RegistrationResult

# A fixed seed: the same request shows the same points.
DISPLAY_SEED = 0


def display_subsample(points: np.ndarray, count: int) -> np.ndarray:
    """At most `count` rows of points (N, 3), a seeded uniform choice in their original order."""
    keep = random_subset(len(points), count, DISPLAY_SEED)
    return points if keep is None else points[keep]


def encoded(points: np.ndarray | None) -> dict | None:
    """(N, 3) as the API's base64 little-endian float32 cloud (None stays None)."""
    if points is None:
        return None
    array = np.ascontiguousarray(points, dtype="<f4")
    return {"data": base64.b64encode(array.tobytes()).decode(), "shape": list(array.shape), "dtype": "float32"}


def display_report(source: np.ndarray, target: np.ndarray, result: RegistrationResult, count: int) -> dict:
    """The response's `display`: source (N, 3) and target (M, 3) in the caller's units, each
    subsampled to at most count points, and the anchors of every step of the returned chain."""
    return {
        "source": encoded(display_subsample(source, count)),
        "target": encoded(display_subsample(target, count)),
        "source_total": len(source),
        "target_total": len(target),
        "steps": [{"step": step.step, "source_anchors": encoded(step.src_anchor_points),
                   "target_anchors": encoded(step.tgt_anchor_points)} for step in result.steps],
    }
