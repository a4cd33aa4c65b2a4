"""`amr train base`: trains the base network with checkpoints every few minutes and exact resume."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from amr.geometry import (
    LGRConfig,
    calibrate_neighbor_limits,
    voxelise,
)
from amr.io.pairsets import PairSet, load_pair_set, load_pair_sets
from amr.runtime.chain import ChainConfig, encode_cloud

from ..data.samples import PairSampleSource, TrainingSample
from ..networks import TorchStepNetworks
from ..nn.losses import OverlapAwareCircleLoss, PointMatchingLoss
from ..nn.model import CloudTensors, RegistrationModel
from .config import ExperimentConfig
from .loop import CHECKPOINT_NAME, StepLosses, Trainer
from .validation import summarise_validation, validate_step


class BaseTrainer(Trainer):
    """Trains the base network end to end on augmented pairs (see `Trainer` for the loop)."""

    def __init__(self, config: ExperimentConfig, train_set: PairSet, val_set: PairSet | None, out_dir: Path):
        torch.set_num_threads(config.optim.torch_threads)
        if not config.preprocess.neighbor_limits:
            config = config.with_neighbor_limits(self.calibrate(config, train_set))
        self.config = config
        self.train_set, self.val_set = train_set, val_set
        torch.manual_seed(config.optim.seed)
        self.model = RegistrationModel(config.model)
        self.init_optimisation(out_dir)
        self.coarse_loss = OverlapAwareCircleLoss(config.model.loss)
        self.fine_loss = PointMatchingLoss()
        self.lgr = LGRConfig()

    @staticmethod
    def calibrate(config: ExperimentConfig, train_set: PairSet, num_pairs: int = 20) -> tuple[int, ...]:
        clouds = []
        for pair in train_set.pairs[:num_pairs]:
            clouds += [voxelise(pair.load_source() * config.data_scale, config.preprocess),
                       voxelise(pair.load_target() * config.data_scale, config.preprocess)]
        return calibrate_neighbor_limits(clouds, config.preprocess.voxel_size, config.preprocess.num_stages,
                                         config.preprocess.init_radius_factor)

    def check_resumable(self, saved: ExperimentConfig) -> None:
        # matching and loss settings may differ: a run can override them (apply_model_arguments)
        if (saved.model.backbone, saved.model.transformer) != (self.config.model.backbone,
                                                                self.config.model.transformer):
            raise ValueError("the checkpoint's network configuration differs from this run's")

    # ------------------------------------------------------------------ training
    def sample_source(self) -> PairSampleSource:
        return PairSampleSource(self.train_set, self.config.preprocess, self.config.model.loss.positive_radius,
                                self.config.augment, self.config.optim.seed,
                                data_scale=self.config.data_scale)

    def train_step(self, sample: TrainingSample) -> StepLosses | None:
        """One optimisation step on one pair; None (and no step) when it has no positive superpoint pair."""
        train_corr = self.refined_pairs(sample.node_corr)
        if len(train_corr) == 0:
            return None
        self.model.train()
        src, tgt = CloudTensors.from_prepared(sample.src), CloudTensors.from_prepared(sample.tgt)
        output = self.model(src, tgt, torch.from_numpy(train_corr))
        return self.optimise(output, sample.node_corr, sample.transform)

    def validate(self) -> dict:
        """Registers the first validation pairs with the current model through the serving chain."""
        if self.val_set is None:
            return {}
        networks = TorchStepNetworks(self.model)  # sets eval mode; train_step sets train mode back
        chain = ChainConfig(self.config.preprocess, self.lgr)
        start = time.perf_counter()
        rows = []
        for pair in self.val_set.pairs[: self.config.optim.validation_pairs]:
            voxel = self.config.reference_voxel  # pair sets are in metres
            src = encode_cloud(networks, pair.load_source(), self.config.preprocess, voxel)
            tgt = encode_cloud(networks, pair.load_target(), self.config.preprocess, voxel)
            rows.append(validate_step(networks, chain, 0, pair, src, tgt, self.config.model.loss.positive_radius))
        return summarise_validation(rows, time.perf_counter() - start)

    def samples(self):
        optim = self.config.optim
        return torch.utils.data.DataLoader(
            self.sample_source(), batch_size=None, sampler=range(self.iteration, optim.iterations),
            num_workers=optim.num_workers, collate_fn=lambda sample: sample,
            prefetch_factor=2 if optim.num_workers else None, persistent_workers=False,
        )


def run_train_base(args) -> int:
    config = ExperimentConfig.load(args.config)
    train_set = load_pair_sets(args.data)
    val_set = load_pair_set(args.val) if args.val else None
    trainer = BaseTrainer(config, train_set, val_set, args.out)
    if args.resume and args.init_from:
        raise SystemExit("give --resume or --init-from, not both")
    if args.resume:
        trainer.load(args.resume)
        print(f"resumed from {args.resume} at iteration {trainer.iteration}", flush=True)
    elif args.init_from:
        trainer.init_weights(args.init_from)
    trainer.apply_optim_arguments(args.optim)
    trainer.apply_model_arguments(args.model)
    if args.iterations:
        trainer.config = type(trainer.config).from_dict(
            {**trainer.config.to_dict(), "optim": {**trainer.config.to_dict()["optim"], "iterations": args.iterations}}
        )
    trainer.run(stop_after_s=args.max_hours * 3600 if args.max_hours else None)
    print(f"saved {trainer.out_dir / CHECKPOINT_NAME} at iteration {trainer.iteration}")
    return 0
