"""The experiment configuration: model, preprocessing, augmentation and optimisation, one JSON file."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from amr.geometry import PreprocessConfig
from amr.geometry.frames import REFERENCE_VOXEL

from ..data.samples import AugmentConfig
from ..nn.config import ModelConfig


@dataclass(frozen=True)
class OptimConfig:
    """Adam as GeoTransformer (lr 1e-4, weight decay 1e-6, x0.95 per epoch); epochs become
    `decay_every` iterations since our pair sets are of any size.

    iterations: total training iterations (one pair each).
    checkpoint_every_s: wall-clock seconds between checkpoints.
    validate_every: iterations between validation runs; validation_pairs: how many val pairs.
    num_workers: DataLoader processes preparing samples (0 = in the training process).
    torch_threads: intra-op threads of the training process.
    """

    iterations: int = 40000
    learning_rate: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95
    decay_every: int = 1000
    grad_clip_norm: float = 10.0
    checkpoint_every_s: float = 300.0
    validate_every: int = 1000
    validation_pairs: int = 40
    log_every: int = 20
    num_workers: int = 1
    torch_threads: int = 1
    seed: int = 0


def changed_optim(optim: OptimConfig, changes: dict) -> OptimConfig:
    """A copy of optim with some fields changed, values cast to the fields' types."""
    current = asdict(optim)
    unknown = sorted(set(changes) - set(current))
    if unknown:
        raise ValueError(f"unknown optim setting(s) {unknown}; known: {sorted(current)}")
    return replace(optim, **{key: type(current[key])(value) for key, value in changes.items()})


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run needs besides its data. `preprocess.neighbor_limits` may be empty:
    the trainer then calibrates them on training pairs and stores them.

    reference_voxel: metres of the training data that map to the model's 2.5 cm reference voxel
    (`amr.geometry.frames`). Training scales its pairs by REFERENCE_VOXEL / reference_voxel, and
    the exported bundle carries it, so the runtime scales a caller's scans the same way: 0.025
    for room scans, larger for LiDAR sweeps, whose structures are an order of magnitude larger.
    """

    name: str
    model: ModelConfig
    preprocess: PreprocessConfig
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    reason: str = ""
    reference_voxel: float = REFERENCE_VOXEL

    def __post_init__(self) -> None:
        backbone, preprocess = self.model.backbone, self.preprocess
        for name in ("voxel_size", "num_stages", "fine_stage"):
            if getattr(backbone, name) != getattr(preprocess, name):
                raise ValueError(
                    f"model.backbone.{name} ({getattr(backbone, name)}) must equal "
                    f"preprocess.{name} ({getattr(preprocess, name)})"
                )
        if not self.reference_voxel > 0:
            raise ValueError(f"reference_voxel must be positive, got {self.reference_voxel}")

    @property
    def data_scale(self) -> float:
        """Model units per metre of training data."""
        return REFERENCE_VOXEL / self.reference_voxel

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "reason": self.reason,
            "reference_voxel": self.reference_voxel,
            "model": self.model.to_dict(),
            "preprocess": asdict(self.preprocess),
            "augment": asdict(self.augment),
            "optim": asdict(self.optim),
        }

    @classmethod
    def from_dict(cls, data: dict) -> ExperimentConfig:
        preprocess = dict(data["preprocess"])
        preprocess["neighbor_limits"] = tuple(preprocess.get("neighbor_limits", ()))
        return cls(
            name=data["name"],
            reason=data.get("reason", ""),
            reference_voxel=float(data.get("reference_voxel", REFERENCE_VOXEL)),
            model=ModelConfig.from_dict(data["model"]),
            preprocess=PreprocessConfig(**preprocess),
            augment=AugmentConfig(**data.get("augment", {})),
            optim=OptimConfig(**data.get("optim", {})),
        )

    @classmethod
    def load(cls, path: Path) -> ExperimentConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def with_optim(self, **changes) -> ExperimentConfig:
        return replace(self, optim=changed_optim(self.optim, changes))

    def with_neighbor_limits(self, limits: tuple[int, ...]) -> ExperimentConfig:
        return replace(self, preprocess=replace(self.preprocess, neighbor_limits=tuple(limits)))
