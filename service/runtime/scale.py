"""The scale a pair is registered at: the data's equivalent of the model's 2.5 cm voxel.

The networks were trained on room-sized fragments in metres, where a cloud has a few hundred
superpoints. A cloud's superpoint count at a given voxel says whether that voxel suits it, so
automatic scale ("auto", the default) works from the counts:

1. Units first. If one power of ten of the bundle's reference voxel (`Manifest.reference_voxel`;
   0.025 * 10**k for the shipped one: metres, decimetres, centimetres, millimetres, ...) puts
   both clouds' counts inside the range the model was trained on, that voxel is used. So room scans in metres keep exactly today's 2.5 cm, the same
   scans in millimetres get exactly 25 mm (the same transform, scaled), and no rounding of a
   continuous estimate moves a metric scan off its trained scale.
2. Otherwise (objects, very large scans) the voxel is fitted: the one at which the larger
   cloud's count equals the trained median.
3. A cloud that cannot reach the trained range's lower end at any scale (too few points, or
   points too sparse to form surfaces) is refused with a clear error.

A given voxel_size or unit_scale is used as it is, unless a cloud then has more superpoints
than the bundle admits; the voxel is then coarsened until both fit ("coarsened"), instead of
refusing the pair. The choice and its reason are reported with every result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from amr.errors import OptionsError
from amr.geometry import PreprocessConfig, stage_points
from amr.geometry.frames import REFERENCE_VOXEL
from amr.geometry.subsampling import grid_subsample
from amr.io.errors import InvalidPointCloudError

from .verification import ScaleRange

# Counting runs on at most this many points a cloud: the coarse grid's cells are far larger than
# the point spacing, so a seeded random subset counts them to within a few percent.
COUNT_SAMPLE = 100_000
UNIT_POWERS = range(-6, 7)
# bisection steps in log voxel: 14 halvings of the search range give the voxel to well under 1%
FIT_ITERATIONS = 14


class ScaleError(InvalidPointCloudError):
    """No scale suits the clouds (too small or too sparse for the model)."""


@dataclass(frozen=True)
class ScaleChoice:
    """voxel_size: the data's voxel, in its units; strategy: "given", "unit_scale", "auto-units",
    "auto-fitted" or "coarsened"; superpoints: the (source, target) counts at that voxel."""

    voxel_size: float
    strategy: str
    superpoints: tuple[int, int]

    def to_dict(self) -> dict:
        return {"voxel_size": self.voxel_size, "strategy": self.strategy, "superpoints": list(self.superpoints)}


def count_sample(points: np.ndarray) -> np.ndarray:
    """(≤ COUNT_SAMPLE, 3) float64 points, centred, to count superpoints on."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) > COUNT_SAMPLE:
        points = points[np.random.default_rng(0).choice(len(points), COUNT_SAMPLE, replace=False)]
    return points - points.mean(axis=0)


def superpoint_count(sample: np.ndarray, voxel_size: float, preprocess: PreprocessConfig) -> int:
    """Superpoints of a cloud (a `count_sample`) at the data voxel voxel_size (the data's
    equivalent of the model's REFERENCE_VOXEL): the coarsest stage of the pyramid's own stage
    points (without its neighbour searches)."""
    points = grid_subsample((sample * (REFERENCE_VOXEL / voxel_size)).astype(np.float32), preprocess.voxel_size)
    return len(stage_points(points, preprocess.pyramid_config())[-1])


def _fit_voxel(counts, target: float, low: float, high: float) -> float:
    """The voxel in [low, high] at which the larger count is closest to target, by bisection in
    log voxel (the count falls as the voxel grows)."""
    lo, hi = math.log(low), math.log(high)
    for _ in range(FIT_ITERATIONS):
        middle = 0.5 * (lo + hi)
        count = max(counts(math.exp(middle)))
        if count > target:
            lo = middle
        else:
            hi = middle
    return math.exp(hi)


def _unit_voxel(counts, scale_range: ScaleRange, max_superpoints: int,
                reference_voxel: float) -> tuple[float, tuple[int, int]] | None:
    """The power of ten of the metric voxel that puts both counts in the trained range (the one
    nearest the median when two do), walking from metres towards the counts' side: the counts
    fall as the voxel grows, so a few counts find it. None when none does."""
    high = min(scale_range.high, max_superpoints)
    seen: dict[int, tuple[int, int]] = {}

    def at(power: int) -> tuple[int, int]:
        if power not in seen:
            seen[power] = counts(reference_voxel * 10.0**power)
        return seen[power]

    def fits(power: int) -> bool:
        low_count, high_count = min(at(power)), max(at(power))
        return scale_range.low <= low_count and high_count <= high

    power, direction = 0, 0
    while power in UNIT_POWERS and not fits(power):
        step = 1 if max(at(power)) > high else -1  # too many superpoints: a coarser voxel
        if direction and step != direction:
            return None  # the counts jumped over the range: no power of ten fits
        direction, power = step, power + step
    if power not in UNIT_POWERS:
        return None
    fitting = [p for p in (power - 1, power, power + 1) if p in UNIT_POWERS and fits(p)]
    best = min(fitting, key=lambda p: abs(math.log(math.sqrt(at(p)[0] * at(p)[1]) / scale_range.median)))
    return reference_voxel * 10.0**best, at(best)


def _extent(sample: np.ndarray) -> float:
    return float(np.ptp(sample, axis=0).max()) or 1.0


def choose_voxel(src_points: np.ndarray, tgt_points: np.ndarray, preprocess: PreprocessConfig,
                 max_superpoints: int, scale_range: ScaleRange | None, voxel_size: float | None = None,
                 unit_scale: float | None = None, *, reference_voxel: float) -> ScaleChoice:
    """The voxel to register source (N, 3) and target (M, 3) at (see the module docstring), for a
    model whose reference voxel (`Manifest.reference_voxel`, metres) is reference_voxel.
    Without a scale_range (a bundle with no calibration) "auto" means metres, as before."""
    if voxel_size is not None and unit_scale is not None:
        raise OptionsError("give voxel_size or unit_scale, not both")
    samples = (count_sample(src_points), count_sample(tgt_points))

    def counts(voxel: float) -> tuple[int, int]:
        return tuple(superpoint_count(s, voxel, preprocess) for s in samples)  # type: ignore[return-value]

    given = None
    if voxel_size is not None:
        if not math.isfinite(voxel_size) or voxel_size <= 0:
            raise OptionsError(f"voxel_size must be a positive number, got {voxel_size}")
        given, strategy = float(voxel_size), "given"
    elif unit_scale is not None:
        if not math.isfinite(unit_scale) or unit_scale <= 0:
            raise OptionsError(f"unit_scale must be a positive number, got {unit_scale}")
        given, strategy = reference_voxel / float(unit_scale), "unit_scale"
    elif scale_range is None:
        given, strategy = reference_voxel, "given"
    if given is not None:
        at_given = counts(given)
        if max(at_given) <= max_superpoints:
            return ScaleChoice(given, strategy, at_given)
        extent = max(_extent(s) for s in samples)
        voxel = _fit_voxel(counts, 0.95 * max_superpoints, given, max(extent, given * 2))
        return ScaleChoice(voxel, "coarsened", counts(voxel))

    units = _unit_voxel(counts, scale_range, max_superpoints, reference_voxel)
    if units is not None:
        return ScaleChoice(units[0], "auto-units", units[1])

    extent = max(_extent(s) for s in samples)
    target = min(scale_range.median, 0.95 * max_superpoints)
    voxel = _fit_voxel(counts, target, extent * 1e-5, extent)
    at_voxel = counts(voxel)
    if min(at_voxel) < scale_range.low:
        raise ScaleError(
            f"no scale suits these clouds: at the voxel {voxel:.4g} that gives the larger cloud "
            f"{max(at_voxel)} superpoints, the smaller has {min(at_voxel)}, below the {scale_range.low:.0f} "
            "the model needs; the clouds are too small, too sparse or too unequal in size to register"
        )
    return ScaleChoice(voxel, "auto-fitted", at_voxel)
