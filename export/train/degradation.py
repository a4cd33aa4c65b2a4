"""AMR's degradation function: priors of a chosen accuracy level between a prior and the truth.

Accuracy levels tau in 0..T (T = 1000): alpha = tau / T, alpha 0 is the prior (the base
model's own estimate on the pair), alpha 1 the ground truth. Step model k of K trains on the
levels of group k: k = ceil(tau / T * K), i.e. tau in (T (k-1) / K, T k / K] (paper, 3.1-3.2).

Three kinds, for the paper's ablations (Table 5):
- "slerp": rotation by Slerp from the prior to the truth, translation linear (the method);
- "noise": the truth moved by a random rotation and translation of the sizes the Slerp path
  would leave at alpha (same error magnitudes, random directions instead of the path);
- "prior": the prior itself at every level (no degradation: "only the prior").
Two level schedules say which levels model k trains on:
- "groups": uniform over group k (the paper, 3.2);
- "fixed": one level per model, AMR's released code (`--fix_train_T --train_preset_T`):
  model k of K uses the DDPM step T_k = T (K - k + 1) / K (999, 800, 600, 400, 200 for K = 5)
  and the weight on the truth sqrt(alpha_bar(T_k)) of a linear beta schedule 1e-4..0.02,
  which is 0.006, 0.039, 0.160, 0.440, 0.810: the first models see priors about as poor as
  the base's own, and only the last one a near-truth prior.
All transforms (4, 4) map source into target, in the model frames.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from amr.geometry import compose, interpolate_transform, make_transform, rotation_error_deg

DEGRADATION_KINDS = ("slerp", "noise", "prior")
LEVEL_SCHEDULES = ("groups", "fixed")


def accuracy_group(tau: int, num_levels: int, num_groups: int) -> int:
    """k = ceil(tau / T * K): the step model that trains on accuracy level tau (0 for tau 0)."""
    if not 0 <= tau <= num_levels:
        raise ValueError(f"accuracy level {tau} is outside 0..{num_levels}")
    return math.ceil(tau * num_groups / num_levels)


def group_levels(group: int, num_levels: int, num_groups: int) -> tuple[int, int]:
    """(lowest, highest) accuracy level of group k in 1..K, both included."""
    if not 1 <= group <= num_groups:
        raise ValueError(f"group {group} is outside 1..{num_groups}")
    lowest = next(t for t in range(num_levels + 1) if accuracy_group(t, num_levels, num_groups) == group)
    highest = max(t for t in range(lowest, num_levels + 1) if accuracy_group(t, num_levels, num_groups) == group)
    return lowest, highest


def sample_level(model: int, num_levels: int, num_models: int, rng: np.random.Generator,
                 schedule: str = "groups") -> int:
    """An accuracy level drawn uniformly from those model k trains on (`model_levels`)."""
    lowest, highest = model_levels(model, num_levels, num_models, schedule)
    return int(rng.integers(lowest, highest + 1))


def fixed_level(model: int, num_levels: int, num_models: int) -> int:
    """The one accuracy level (0..T) of model k in 1..K under the released code's schedule."""
    if not 1 <= model <= num_models:
        raise ValueError(f"model {model} is outside 1..{num_models}")
    diffusion_step = min(round(num_levels * (num_models - model + 1) / num_models), num_levels - 1)
    betas = np.linspace(1e-4, 0.02, num_levels)
    weight_on_truth = math.sqrt(float(np.prod(1.0 - betas[: diffusion_step + 1])))
    return round(weight_on_truth * num_levels)


def model_levels(model: int, num_levels: int, num_models: int, schedule: str = "groups") -> tuple[int, int]:
    """(lowest, highest) accuracy level model k trains on, both included, under `schedule`."""
    if schedule == "groups":
        return group_levels(model, num_levels, num_models)
    if schedule == "fixed":
        level = fixed_level(model, num_levels, num_models)
        return level, level
    raise ValueError(f"unknown level schedule {schedule!r}; known: {LEVEL_SCHEDULES}")


def noise_degradation(prior: np.ndarray, truth: np.ndarray, alpha: float, rng: np.random.Generator) -> np.ndarray:
    """The truth (4, 4) after a perturbation of the source by (1 - alpha) of the prior's rotation
    error (about a random axis through the source frame's origin, its centroid) and of its
    translation error (along a random direction): the errors of the Slerp path at alpha, in
    random directions."""
    angle = math.radians(float(rotation_error_deg(prior[:3, :3], truth[:3, :3]))) * (1.0 - alpha)
    offset = float(np.linalg.norm(prior[:3, 3] - truth[:3, 3])) * (1.0 - alpha)
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    rotation = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    perturbation = make_transform(rotation, truth[:3, :3].T @ (direction / np.linalg.norm(direction) * offset))
    return compose(truth, perturbation)


def degrade(
    prior: np.ndarray,
    truth: np.ndarray,
    tau: int,
    num_levels: int,
    kind: str = "slerp",
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The prior of accuracy level tau (0..T) on the way from `prior` to `truth` (both (4, 4))."""
    if kind not in DEGRADATION_KINDS:
        raise ValueError(f"unknown degradation {kind!r}; known: {DEGRADATION_KINDS}")
    alpha = tau / num_levels
    if kind == "prior":
        return np.array(prior, dtype=np.float64)
    if kind == "slerp":
        return interpolate_transform(prior, truth, alpha)
    if rng is None:
        raise ValueError("noise degradation needs an rng")
    return noise_degradation(np.asarray(prior, dtype=np.float64), np.asarray(truth, dtype=np.float64), alpha, rng)
