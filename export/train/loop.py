"""The training loop every trainer shares: Adam with step decay, checkpoints every few minutes,
exact resume, optimisation overrides, a JSON-lines log, periodic validation.

A trainer subclasses `Trainer` and supplies the trainable module, the samples (a pure
function of the global iteration, so a resumed run sees what it would have seen), one
optimisation step and a validation.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from amr.geometry import NodeCorrespondences

CHECKPOINT_NAME = "latest.pt"


@dataclass
class StepLosses:
    coarse: float
    fine: float
    total: float


def sample_train_node_corr(
    node_corr: NodeCorrespondences, max_count: int, min_overlap: float, rng: np.random.Generator
) -> np.ndarray:
    """(P, 2) superpoint pairs to refine in training: up to max_count GT pairs above min_overlap."""
    candidates = np.flatnonzero(node_corr.overlaps > min_overlap)
    if len(candidates) > max_count:
        candidates = rng.choice(candidates, max_count, replace=False)
    return node_corr.indices[np.sort(candidates)]


class Trainer:
    """Owns the optimiser, schedule, checkpoints and log of a run over `self.model`.

    Subclasses set `self.config` (with an `optim: OptimConfig`, `to_dict`, `from_dict` and
    `with_optim`) and `self.model` before calling `init_optimisation`, and implement
    `samples`, `train_step` and `validate`.
    """

    out_dir: Path
    config: object
    model: torch.nn.Module

    def init_optimisation(self, out_dir: Path) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        optim = self.config.optim
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(trainable, lr=optim.learning_rate, weight_decay=optim.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=optim.decay_every, gamma=optim.lr_decay
        )
        self.iteration = 0
        self.elapsed_s = 0.0
        self.history: list[dict] = []

    # ------------------------------------------------------------------ to implement
    def samples(self) -> Iterable:
        """Samples for iterations self.iteration, self.iteration + 1, ... up to optim.iterations."""
        raise NotImplementedError

    def train_step(self, sample) -> StepLosses | None:
        """One optimisation step; None (and no step) when the sample gives no supervision."""
        raise NotImplementedError

    def validate(self) -> dict:
        return {}

    def check_resumable(self, saved_config) -> None:
        """Raises when a checkpoint's configuration cannot continue this run."""

    def state_extra(self) -> dict:
        """What a subclass adds to the checkpoint."""
        return {}

    # ------------------------------------------------------------------ shared step parts
    def refined_pairs(self, node_corr, rng_tag: int = 7) -> np.ndarray:
        """(P, 2) ground-truth superpoint pairs whose patches this step refines (sampled per iteration)."""
        matching = self.config.model.matching
        rng = np.random.default_rng([self.config.optim.seed, self.iteration, rng_tag])
        return sample_train_node_corr(node_corr, matching.max_train_correspondences, matching.positive_overlap, rng)

    def optimise(self, output, node_corr, transform: np.ndarray) -> StepLosses:
        """Coarse and fine losses of a forward `output` (ModelOutput) against the ground truth
        (node_corr: NodeCorrespondences; transform (4, 4) model units), then one Adam step."""
        from ..nn.losses import fine_matching_labels

        loss_config = self.config.model.loss
        loss_c = self.coarse_loss(output.src_feats_c, output.tgt_feats_c, torch.from_numpy(node_corr.indices),
                                  torch.from_numpy(node_corr.overlaps).float())
        m = output.matching
        labels = fine_matching_labels(m.src_patch_points, m.tgt_patch_points, m.src_patch_masks, m.tgt_patch_masks,
                                      torch.from_numpy(transform).float(), loss_config.positive_radius)
        loss_f = self.fine_loss(m.log_assignment, labels)
        loss = loss_config.weight_coarse * loss_c + loss_config.weight_fine * loss_f
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip_norm)
        self.optimizer.step()
        return StepLosses(float(loss_c.detach()), float(loss_f.detach()), float(loss.detach()))

    # ------------------------------------------------------------------ checkpoints
    def trainable_state(self) -> dict:
        return self.model.state_dict()

    def state(self) -> dict:
        return {
            "config": self.config.to_dict(),
            "model": self.trainable_state(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "iteration": self.iteration,
            "elapsed_s": self.elapsed_s,
            "torch_rng": torch.get_rng_state(),
            "history": self.history,
            **self.state_extra(),
        }

    def save(self, path: Path | None = None) -> Path:
        path = Path(path or self.out_dir / CHECKPOINT_NAME)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        os.replace(tmp, path)  # never leave a half-written checkpoint behind
        return path

    def load(self, path: Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=False)
        saved = type(self.config).from_dict(state["config"])
        self.check_resumable(saved)
        self.config = saved  # keeps what the run calibrated, recorded or overrode
        self.sync_model_settings()
        self.model.load_state_dict(state["model"])
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        else:  # a lean committed checkpoint (scripts/lean_checkpoint.py): the weights go on, Adam's moments restart
            print(f"{path}: no optimizer state; training goes on from the weights with fresh Adam moments",
                  flush=True)
        self.scheduler.load_state_dict(state["scheduler"])
        self.iteration = state["iteration"]
        self.elapsed_s = state["elapsed_s"]
        torch.set_rng_state(state["torch_rng"])
        self.history = state["history"]

    def init_weights(self, path: Path) -> None:
        """Starts this run from another run's weights only: its configuration, optimiser state,
        schedule and iteration are this run's own (a fine-tune, not a resume)."""
        state = torch.load(path, map_location="cpu", weights_only=False)
        self.check_resumable(type(self.config).from_dict(state["config"]))
        self.model.load_state_dict(state["model"])
        self.log({"iteration": self.iteration, "event": "init_from", "checkpoint": str(path),
                  "checkpoint_iteration": state["iteration"]})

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

    def apply_optim_arguments(self, items: list[str] | None) -> None:
        """`--optim KEY=VALUE` items: applies those the run does not already carry."""
        if not items:
            return
        current = self.config.to_dict()["optim"]
        changes = {}
        for item in items:
            if "=" not in item:
                raise ValueError(f"--optim takes KEY=VALUE, got {item!r}")
            key, value = item.split("=", 1)
            if key in current and type(current[key])(value) == current[key]:
                continue
            changes[key] = value
        if changes:
            self.override_optim(**changes)

    # Model settings a run may change on resume: they shape no parameter.
    MODEL_OVERRIDABLE = {"matching": ("num_correspondences", "sinkhorn_iterations", "max_train_correspondences",
                                      "positive_overlap"),
                         "loss": ("positive_margin", "negative_margin", "positive_optimal", "negative_optimal",
                                  "log_scale", "positive_overlap", "positive_radius", "weight_coarse",
                                  "weight_fine")}

    def sync_model_settings(self) -> None:
        """Puts the configuration's parameter-free model settings into the modules holding them."""
        from ..nn.losses import OverlapAwareCircleLoss

        model_config = self.config.model
        self.model.config = model_config
        self.model.optimal_transport.num_iterations = model_config.matching.sinkhorn_iterations
        self.model.coarse_matching.num_correspondences = model_config.matching.num_correspondences
        self.coarse_loss = OverlapAwareCircleLoss(model_config.loss)

    def apply_model_arguments(self, items: list[str] | None) -> None:
        """`--model SECTION.KEY=VALUE` items (matching.* and loss.* only): applied from this
        iteration on, to the configuration and the modules that hold them, and logged."""
        if not items:
            return
        from dataclasses import replace

        model_config = self.config.model
        changes = {}
        for item in items:
            key, sep, value = item.partition("=")
            section, _, field_name = key.partition(".")
            if not sep or field_name not in self.MODEL_OVERRIDABLE.get(section, ()):
                raise ValueError(f"--model takes SECTION.KEY=VALUE with one of {self.MODEL_OVERRIDABLE}, got {item!r}")
            part = getattr(model_config, section)
            cast = type(getattr(part, field_name))(value)
            if cast != getattr(part, field_name):
                model_config = replace(model_config, **{section: replace(part, **{field_name: cast})})
                changes[key] = cast
        if not changes:
            return
        self.config = replace(self.config, model=model_config)
        self.sync_model_settings()
        self.log({"iteration": self.iteration, "hours": self.elapsed_s / 3600, "event": "model_override", **changes})

    # ------------------------------------------------------------------ loop
    def log(self, record: dict) -> None:
        self.history.append(record)
        with open(self.out_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        print(json.dumps(record), flush=True)

    def run(self, stop_after_s: float | None = None) -> None:
        """Trains to the configured iteration count, or until stop_after_s of wall time have passed."""
        optim = self.config.optim
        run_start = last_checkpoint = step_start = time.perf_counter()
        window: list[StepLosses] = []
        window_steps = 0  # iterations since the last log (fewer than log_every right after a resume)
        for sample in self.samples():
            losses = self.train_step(sample)
            self.iteration += 1
            window_steps += 1
            self.scheduler.step()
            now = time.perf_counter()
            self.elapsed_s += now - step_start
            step_start = now
            if losses is not None:
                window.append(losses)
            if self.iteration % optim.log_every == 0:
                if window:
                    self.log({
                        "iteration": self.iteration,
                        "hours": self.elapsed_s / 3600,
                        "loss_c": float(np.mean([w.coarse for w in window])),
                        "loss_f": float(np.mean([w.fine for w in window])),
                        "loss": float(np.mean([w.total for w in window])),
                        "skipped": window_steps - len(window),
                        "lr": self.scheduler.get_last_lr()[0],
                    })
                window, window_steps = [], 0
            if self.iteration % optim.validate_every == 0:
                self.log({"iteration": self.iteration, "hours": self.elapsed_s / 3600, **self.validate()})
                step_start = time.perf_counter()  # validation time is not training time
            if now - last_checkpoint > optim.checkpoint_every_s:
                self.save()
                last_checkpoint = time.perf_counter()
            if stop_after_s is not None and now - run_start > stop_after_s:
                break
            if self.iteration >= optim.iterations:
                break
        self.save()
