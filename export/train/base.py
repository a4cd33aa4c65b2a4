"""`amr train base`: trains the base network with checkpoints every few minutes and exact resume."""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from service.geometry import (
    LGRConfig,
    calibrate_neighbor_limits,
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
    voxelise,
)
from service.io.pairsets import PairSet, load_pair_set

from ..data.samples import PairSampleSource, TrainingSample
from ..inference import register_with_model
from ..nn.losses import OverlapAwareCircleLoss, PointMatchingLoss, fine_matching_labels
from ..nn.model import CloudTensors, RegistrationModel
from .config import ExperimentConfig

CHECKPOINT_NAME = "latest.pt"


@dataclass
class StepLosses:
    coarse: float
    fine: float
    total: float


def sample_train_node_corr(
    sample: TrainingSample, max_count: int, min_overlap: float, rng: np.random.Generator
) -> np.ndarray:
    """(P, 2) superpoint pairs to refine in training: up to max_count GT pairs above min_overlap."""
    candidates = np.flatnonzero(sample.node_corr.overlaps > min_overlap)
    if len(candidates) > max_count:
        candidates = rng.choice(candidates, max_count, replace=False)
    return sample.node_corr.indices[np.sort(candidates)]


class BaseTrainer:
    """Owns the model, optimiser and schedule; `run` trains until the configured iteration count."""

    def __init__(self, config: ExperimentConfig, train_set: PairSet, val_set: PairSet | None, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(config.optim.torch_threads)
        if not config.preprocess.neighbor_limits:
            config = config.with_neighbor_limits(self.calibrate(config, train_set))
        self.config = config
        self.train_set, self.val_set = train_set, val_set
        torch.manual_seed(config.optim.seed)
        self.model = RegistrationModel(config.model)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=config.optim.learning_rate, weight_decay=config.optim.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=config.optim.decay_every, gamma=config.optim.lr_decay
        )
        self.coarse_loss = OverlapAwareCircleLoss(config.model.loss)
        self.fine_loss = PointMatchingLoss()
        self.iteration = 0
        self.elapsed_s = 0.0
        self.history: list[dict] = []
        self.lgr = LGRConfig()

    @staticmethod
    def calibrate(config: ExperimentConfig, train_set: PairSet, num_pairs: int = 20) -> tuple[int, ...]:
        clouds = []
        for pair in train_set.pairs[:num_pairs]:
            clouds += [voxelise(pair.load_source(), config.preprocess), voxelise(pair.load_target(), config.preprocess)]
        return calibrate_neighbor_limits(clouds, config.preprocess.voxel_size, config.preprocess.num_stages,
                                         config.preprocess.init_radius_factor)

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        return {
            "config": self.config.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "iteration": self.iteration,
            "elapsed_s": self.elapsed_s,
            "torch_rng": torch.get_rng_state(),
            "history": self.history,
        }

    def save(self, path: Path | None = None) -> Path:
        path = Path(path or self.out_dir / CHECKPOINT_NAME)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        os.replace(tmp, path)  # never leave a half-written checkpoint behind
        return path

    def override_optim(self, **changes) -> None:
        """Changes optimisation settings of a (resumed) run from this iteration on.

        A new learning_rate becomes the schedule's base: the decay goes on from here. Every
        change is recorded in the configuration and the history, so the curve says where.
        """
        self.config = self.config.with_optim(**changes)
        optim = self.config.optim
        if "learning_rate" in changes:
            decayed = optim.learning_rate * optim.lr_decay ** (self.iteration // optim.decay_every)
            for group in self.optimizer.param_groups:
                group["lr"] = decayed
            self.scheduler.base_lrs = [optim.learning_rate for _ in self.optimizer.param_groups]
            self.scheduler._last_lr = [decayed for _ in self.optimizer.param_groups]
        self.scheduler.step_size = optim.decay_every
        self.scheduler.gamma = optim.lr_decay
        self.log({"iteration": self.iteration, "hours": self.elapsed_s / 3600, "event": "optim_override",
                  **{key: getattr(optim, key) for key in changes}})

    def load(self, path: Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=False)
        saved = ExperimentConfig.from_dict(state["config"])
        if saved.model != self.config.model:
            raise ValueError(f"{path}: the checkpoint's model configuration differs from this run's")
        self.config = saved  # keeps the calibrated neighbour limits of the run
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.iteration = state["iteration"]
        self.elapsed_s = state["elapsed_s"]
        torch.set_rng_state(state["torch_rng"])
        self.history = state["history"]

    # ------------------------------------------------------------------ training
    def sample_source(self) -> PairSampleSource:
        return PairSampleSource(self.train_set, self.config.preprocess, self.config.model.loss.positive_radius,
                                self.config.augment, self.config.optim.seed)

    def train_step(self, sample: TrainingSample) -> StepLosses | None:
        """One optimisation step on one pair; None (and no step) when it has no positive superpoint pair."""
        matching_config = self.config.model.matching
        rng = np.random.default_rng([self.config.optim.seed, self.iteration, 7])
        train_corr = sample_train_node_corr(sample, matching_config.max_train_correspondences,
                                            matching_config.positive_overlap, rng)
        if len(train_corr) == 0:
            return None
        self.model.train()
        src, tgt = CloudTensors.from_prepared(sample.src), CloudTensors.from_prepared(sample.tgt)
        output = self.model(src, tgt, torch.from_numpy(train_corr))
        transform = torch.from_numpy(sample.transform).float()
        loss_c = self.coarse_loss(output.src_feats_c, output.tgt_feats_c,
                                  torch.from_numpy(sample.node_corr.indices),
                                  torch.from_numpy(sample.node_corr.overlaps).float())
        m = output.matching
        labels = fine_matching_labels(m.src_patch_points, m.tgt_patch_points, m.src_patch_masks,
                                      m.tgt_patch_masks, transform, self.config.model.loss.positive_radius)
        loss_f = self.fine_loss(m.log_assignment, labels)
        loss = self.config.model.loss.weight_coarse * loss_c + self.config.model.loss.weight_fine * loss_f
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip_norm)
        self.optimizer.step()
        return StepLosses(float(loss_c.detach()), float(loss_f.detach()), float(loss.detach()))

    def validate(self) -> dict:
        """Registers the first validation pairs with the current model: RR (RMSE < 0.2 m) and medians."""
        if self.val_set is None:
            return {}
        rows = []
        start = time.perf_counter()
        for pair in self.val_set.pairs[: self.config.optim.validation_pairs]:
            src, tgt = pair.load_source(), pair.load_target()
            gt = pair.T_target_source
            est, info = register_with_model(self.model, self.config.preprocess, self.lgr, src, tgt,
                                            gt_transform=gt,
                                            positive_radius=self.config.model.loss.positive_radius)
            rows.append((registration_rmse(src, est, gt), relative_rotation_error(est, gt),
                         relative_translation_error(est, gt), info.get("inlier_ratio", 0.0),
                         info["gt_patch_inlier_ratio"], info["gt_inlier_ratio"]))
        rmse, rre, rte, ir, gt_pir, gt_ir = (np.array(c) for c in zip(*rows, strict=True))
        ok = rmse < 0.2
        return {
            "val_rr": float(ok.mean()),
            "val_rre_med": float(np.median(rre[ok])) if ok.any() else math.nan,
            "val_rte_med": float(np.median(rte[ok])) if ok.any() else math.nan,
            "val_inlier_ratio": float(np.mean(ir)),
            # against the ground truth: superpoint matches whose patches overlap (PIR), fine
            # correspondences within the acceptance radius (IR); GeoTransformer's diagnostics
            "val_pir": float(np.mean(gt_pir)),
            "val_ir": float(np.mean(gt_ir)),
            "val_pairs": len(rows),
            "val_time_s": time.perf_counter() - start,
        }

    def log(self, record: dict) -> None:
        self.history.append(record)
        with open(self.out_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        print(json.dumps(record), flush=True)

    def run(self, stop_after_s: float | None = None) -> None:
        """Trains to the configured iteration count, or until stop_after_s of wall time have passed."""
        optim = self.config.optim
        source = self.sample_source()
        loader = torch.utils.data.DataLoader(
            source, batch_size=None, sampler=range(self.iteration, optim.iterations),
            num_workers=optim.num_workers, collate_fn=lambda sample: sample,
            prefetch_factor=2 if optim.num_workers else None, persistent_workers=False,
        )
        run_start = time.perf_counter()
        last_checkpoint = time.perf_counter()
        window: list[StepLosses] = []
        step_start = time.perf_counter()
        for sample in loader:
            losses = self.train_step(sample)
            self.iteration += 1
            self.scheduler.step()
            now = time.perf_counter()
            self.elapsed_s += now - step_start
            step_start = now
            if losses is not None:
                window.append(losses)
            if self.iteration % optim.log_every == 0 and window:
                self.log({
                    "iteration": self.iteration,
                    "hours": self.elapsed_s / 3600,
                    "loss_c": float(np.mean([w.coarse for w in window])),
                    "loss_f": float(np.mean([w.fine for w in window])),
                    "loss": float(np.mean([w.total for w in window])),
                    "skipped": optim.log_every - len(window),
                    "lr": self.scheduler.get_last_lr()[0],
                })
                window = []
            if self.iteration % optim.validate_every == 0:
                self.log({"iteration": self.iteration, "hours": self.elapsed_s / 3600, **self.validate()})
                step_start = time.perf_counter()  # validation time is not training time
            if now - last_checkpoint > optim.checkpoint_every_s:
                self.save()
                last_checkpoint = time.perf_counter()
            if stop_after_s is not None and now - run_start > stop_after_s:
                break
        self.save()


def run_train_base(args) -> int:
    config = ExperimentConfig.load(args.config)
    train_set = load_pair_set(args.data)
    val_set = load_pair_set(args.val) if args.val else None
    trainer = BaseTrainer(config, train_set, val_set, args.out)
    if args.resume:
        trainer.load(args.resume)
        print(f"resumed from {args.resume} at iteration {trainer.iteration}", flush=True)
    if args.optim:
        changes = dict(item.split("=", 1) for item in args.optim)
        # only the changes the checkpoint does not already carry, so re-running a resume is quiet
        current = trainer.config.to_dict()["optim"]
        changes = {k: v for k, v in changes.items() if k not in current or str(current[k]) != v
                   and type(current[k])(v) != current[k]}
        if changes:
            trainer.override_optim(**changes)
    if args.iterations:
        trainer.config = type(trainer.config).from_dict(
            {**trainer.config.to_dict(), "optim": {**trainer.config.to_dict()["optim"], "iterations": args.iterations}}
        )
    trainer.run(stop_after_s=args.max_hours * 3600 if args.max_hours else None)
    print(f"saved {trainer.out_dir / CHECKPOINT_NAME} at iteration {trainer.iteration}")
    return 0
