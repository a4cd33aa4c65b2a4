"""Training samples: a pair from a pair set, augmented, preprocessed by the service's own code.

Each sample is a pure function of (dataset seed, global iteration), so a run
resumed from a checkpoint sees exactly the samples it would have seen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amr.geometry import (
    NodeCorrespondences,
    PreparedCloud,
    PreprocessConfig,
    apply,
    compose,
    invert,
    make_transform,
    node_correspondences,
    prepare_cloud,
    random_rotation,
    random_yaw_rotation,
)
from amr.io.pairsets import Pair, PairSet


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation of training pairs (GeoTransformer 3DMatch: noise 0.005, one cloud rotated).

    rotation_deg: the source is rotated about its centroid by a random
        rotation of up to this angle; 180 covers all of SO(3), since scans of
        a user's pair may come in any orientation.
    rotation_axis: "any" (a uniform axis, as above) or "up": a turn about z
        (yaw) of up to rotation_deg, then a tilt of up to tilt_deg about a
        random horizontal axis. LiDAR sweeps come from levelled sensors, so
        their pairs differ mostly by a yaw.
    noise_sigma: Gaussian jitter per coordinate, model units (metres).
    crop_probability: chance of cutting each cloud by a random plane through
        its bounding box, keeping at least crop_keep_min of its points; this
        varies overlap and outline beyond what the generator produced.
    """

    rotation_deg: float = 180.0
    noise_sigma: float = 0.005
    crop_probability: float = 0.3
    crop_keep_min: float = 0.7
    rotation_axis: str = "any"
    tilt_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.rotation_axis not in ("any", "up"):
            raise ValueError(f'rotation_axis must be "any" or "up", got {self.rotation_axis!r}')

    def rotation(self, rng: np.random.Generator) -> np.ndarray:
        """(3, 3) a random rotation of the source."""
        if self.rotation_axis == "any":
            return random_rotation(rng, self.rotation_deg)
        return random_yaw_rotation(rng, self.rotation_deg, self.tilt_deg)


@dataclass(frozen=True)
class TrainingSample:
    """A preprocessed pair. transform: (4, 4) ground truth, source into target, model units."""

    pair_id: str
    src: PreparedCloud
    tgt: PreparedCloud
    transform: np.ndarray
    node_corr: NodeCorrespondences


def random_crop(points: np.ndarray, keep_min: float, rng: np.random.Generator) -> np.ndarray:
    """Keeps the points (N, 3) on one side of a random plane, with at least keep_min of them."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    heights = points @ direction
    cut = np.quantile(heights, rng.uniform(0.0, 1.0 - keep_min))
    return points[heights >= cut]


def augment_pair(
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    transform: np.ndarray,
    config: AugmentConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotates the source, crops and jitters both clouds; returns (src, tgt, transform) consistent."""
    if config.rotation_deg > 0:
        centroid = src_points.mean(axis=0)
        rotation = config.rotation(rng)
        move = make_transform(rotation, centroid - rotation @ centroid)
        src_points = apply(move, src_points)
        transform = compose(transform, invert(move))
    if rng.random() < config.crop_probability:
        src_points = random_crop(src_points, config.crop_keep_min, rng)
    if rng.random() < config.crop_probability:
        tgt_points = random_crop(tgt_points, config.crop_keep_min, rng)
    if config.noise_sigma > 0:
        src_points = src_points + rng.normal(scale=config.noise_sigma, size=src_points.shape)
        tgt_points = tgt_points + rng.normal(scale=config.noise_sigma, size=tgt_points.shape)
    return src_points, tgt_points, transform


def make_sample(
    pair: Pair,
    preprocess: PreprocessConfig,
    positive_radius: float,
    augment: AugmentConfig | None,
    rng: np.random.Generator,
    data_scale: float = 1.0,
) -> TrainingSample:
    """Loads, augments (when `augment` is given) and preprocesses one pair; computes its patch labels.
    data_scale: model units per unit of the pair set (`ExperimentConfig.data_scale`); the
    sample, its noise and its transform are in model units."""
    src_points, tgt_points = pair.load_source() * data_scale, pair.load_target() * data_scale
    transform = np.asarray(pair.T_target_source, dtype=np.float64).copy()
    transform[:3, 3] *= data_scale
    if augment is not None:
        src_points, tgt_points, transform = augment_pair(src_points, tgt_points, transform, augment, rng)
    src = prepare_cloud(src_points, preprocess, rng)
    tgt = prepare_cloud(tgt_points, preprocess, rng)
    node_corr = node_correspondences(src.points_f, tgt.points_f, src.patches, tgt.patches, transform,
                                     positive_radius)
    return TrainingSample(pair.id, src, tgt, transform, node_corr)


class PairSampleSource:
    """Maps a global iteration to a sample: epoch-wise permutations of the pairs, per-iteration rng.

    Usable as a map-style torch Dataset (`__getitem__(iteration)`), so DataLoader
    worker processes can prepare samples ahead of the model.
    """

    def __init__(
        self,
        pair_set: PairSet,
        preprocess: PreprocessConfig,
        positive_radius: float,
        augment: AugmentConfig | None,
        seed: int,
        min_node_correspondences: int = 3,
        data_scale: float = 1.0,
    ) -> None:
        if not pair_set.pairs:
            raise ValueError(f"pair set {pair_set.name} has no pairs")
        self.pair_set = pair_set
        self.preprocess = preprocess
        self.positive_radius = positive_radius
        self.augment = augment
        self.seed = seed
        self.min_node_correspondences = min_node_correspondences
        self.data_scale = data_scale

    def __len__(self) -> int:
        return len(self.pair_set.pairs)

    def pair_index(self, iteration: int) -> int:
        epoch, position = divmod(iteration, len(self))
        return int(np.random.default_rng([self.seed, epoch]).permutation(len(self))[position])

    def __getitem__(self, iteration: int) -> TrainingSample:
        # A pair whose augmented crops leave too little overlap gives no coarse
        # supervision; redraw the augmentation (deterministically) a few times.
        pair = self.pair_set.pairs[self.pair_index(iteration)]
        for attempt in range(4):
            rng = np.random.default_rng([self.seed, iteration, attempt])
            sample = make_sample(pair, self.preprocess, self.positive_radius, self.augment, rng, self.data_scale)
            if len(sample.node_corr) >= self.min_node_correspondences:
                break
        return sample
