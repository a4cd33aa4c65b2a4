"""`amr train steps`: the AMR step models f_1..f_K (and PEAL-style and ablation variants).

Every step model is a matching head (geometric transformer with one-way attention and step
conditioning, coarse and fine matching) over the frozen backbone of a trained base model.
Since the backbone is frozen, each training scan goes through it once: `FeatureStore` keeps
the encoded scans (in memory and on disk), `PriorStore` the base model's own estimate on
every pair, and a training step costs only the head.

Step model k trains on priors of its accuracy group (`degradation`): the base estimate moved
toward the ground truth by alpha in group k. Anchors come from that prior, as at inference.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from amr.geometry import (
    LGRConfig,
    NodeCorrespondences,
    PreprocessConfig,
    invert,
    matched_point_mask,
    node_correspondences,
    patch_anchor_mask,
)
from amr.geometry.frames import REFERENCE_VOXEL, transform_to_model_units
from amr.io import write_atomically
from amr.io.pairsets import Pair, PairSet, load_pair_set, load_pair_sets
from amr.runtime.bundle import sha256_of
from amr.runtime.chain import ChainConfig, EncodedCloud, encode_cloud, run_chain
from amr.runtime.encodings import encoding_bytes, encoding_file_name, load_encoding

from ..networks import TorchStepNetworks, head_inputs, step_index_for
from ..nn.config import ModelConfig
from ..nn.losses import OverlapAwareCircleLoss, PointMatchingLoss
from ..nn.model import MatchingHead, RegistrationModel
from .config import ExperimentConfig, OptimConfig, changed_optim
from .degradation import DEGRADATION_KINDS, LEVEL_SCHEDULES, degrade, model_levels, sample_level
from .loop import CHECKPOINT_NAME, StepLosses, Trainer
from .validation import summarise_validation, validate_step

STEP_MODES = ("amr", "peal")


@dataclass(frozen=True)
class StepTrainingConfig:
    """What distinguishes AMR, PEAL and the ablations.

    num_steps: K step models (AMR; the paper uses 5); num_levels: T accuracy levels (1000).
    mode: "amr" trains model k on accuracy group k; "peal" trains one model on the prior
        itself (PEAL maps the prior to the truth), applied K times at inference.
    degradation: "slerp" (the method), "noise" or "prior" (ablations, see degradation.py).
    levels: which accuracy levels model k trains on: "groups" (the paper: uniform over group
        k) or "fixed" (AMR's released code: one level per model, most of them near the prior).
    one_way: one-way attention kinds, a subset of ("self", "cross"); PEAL uses ("self",).
    step_conditioning: add the learned step embedding (AMR) to the transformer.
    anchor_radius: fine points matched within it under the prior make anchors (AMR 0.0375 m).
    min_anchor_points: below this many matched fine points on a side, training takes the
        anchors from the ground truth instead (AMR's fallback), so a failed prior still
        teaches the head what overlap looks like.
    """

    num_steps: int = 5
    num_levels: int = 1000
    mode: str = "amr"
    degradation: str = "slerp"
    levels: str = "groups"
    one_way: tuple[str, ...] = ("self", "cross")
    step_conditioning: bool = True
    anchor_radius: float = 0.0375
    min_anchor_points: int = 100

    def __post_init__(self) -> None:
        if self.mode not in STEP_MODES:
            raise ValueError(f"mode must be one of {STEP_MODES}, got {self.mode!r}")
        if self.degradation not in DEGRADATION_KINDS:
            raise ValueError(f"degradation must be one of {DEGRADATION_KINDS}, got {self.degradation!r}")
        if self.levels not in LEVEL_SCHEDULES:
            raise ValueError(f"levels must be one of {LEVEL_SCHEDULES}, got {self.levels!r}")

    @property
    def num_models(self) -> int:
        return self.num_steps if self.mode == "amr" else 1


@dataclass(frozen=True)
class StepExperimentConfig:
    """One step model's run: which model of which chain, over which base, trained how.

    base_checkpoint / base_sha256: the frozen base model (its backbone features are cached
    under the hash); model: the head's configuration (the base's with one-way attention and
    step conditioning); preprocess: the base's; init_from: the step-model checkpoint the head
    started from (None: the base head).
    """

    name: str
    step_model: int
    steps: StepTrainingConfig
    model: ModelConfig
    preprocess: PreprocessConfig
    base_checkpoint: str
    base_sha256: str
    optim: OptimConfig = field(default_factory=OptimConfig)
    init_from: str | None = None

    def to_dict(self) -> dict:
        return {"name": self.name, "step_model": self.step_model, "steps": asdict(self.steps),
                "model": self.model.to_dict(), "preprocess": asdict(self.preprocess),
                "base_checkpoint": self.base_checkpoint, "base_sha256": self.base_sha256,
                "optim": asdict(self.optim), "init_from": self.init_from}

    @classmethod
    def from_dict(cls, data: dict) -> StepExperimentConfig:
        steps = dict(data["steps"])
        steps["one_way"] = tuple(steps.get("one_way", ()))
        preprocess = dict(data["preprocess"])
        preprocess["neighbor_limits"] = tuple(preprocess.get("neighbor_limits", ()))
        return cls(name=data["name"], step_model=data["step_model"], steps=StepTrainingConfig(**steps),
                   model=ModelConfig.from_dict(data["model"]), preprocess=PreprocessConfig(**preprocess),
                   base_checkpoint=data["base_checkpoint"], base_sha256=data["base_sha256"],
                   optim=OptimConfig(**data.get("optim", {})), init_from=data.get("init_from"))

    def with_optim(self, **changes) -> StepExperimentConfig:
        return replace(self, optim=changed_optim(self.optim, changes))


def file_sha256(path: Path) -> str:
    """sha256 of a checkpoint file (the bundle's hash function, so provenance matches manifests)."""
    return sha256_of(path)


def load_base(path: Path) -> tuple[RegistrationModel, ExperimentConfig]:
    """The base model of a checkpoint (eval mode, gradients off) and its experiment configuration."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    config = ExperimentConfig.from_dict(state["config"])
    model = RegistrationModel(config.model)
    model.load_state_dict(state["model"])
    model.eval()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model, config


def step_head_config(base: ModelConfig, steps: StepTrainingConfig) -> ModelConfig:
    """The base model configuration with the step's one-way attention and conditioning."""
    transformer = replace(base.transformer, one_way=tuple(steps.one_way),
                          num_steps=steps.num_steps if steps.step_conditioning else 0)
    return replace(base, transformer=transformer)


def init_step_head(base: RegistrationModel, config: ModelConfig, init_from: Path | None = None) -> MatchingHead:
    """A step head starting from the base model's head weights, or from another step model's
    (init_from: its latest.pt, trained over the same base); parameters the source lacks (step
    conditioning) start neutral."""
    head = MatchingHead(config)
    if init_from is None:
        source = {k: v for k, v in base.state_dict().items() if not k.startswith("backbone.")}
    else:
        state = torch.load(init_from, map_location="cpu", weights_only=False)
        source = {k: v for k, v in state["model"].items() if not k.startswith("transformer.step_conditioning.")}
    missing, unexpected = head.load_state_dict(source, strict=False)
    if unexpected or any(not k.startswith("transformer.step_conditioning.") for k in missing):
        raise ValueError(f"the initial head does not fit the step head: missing {missing}, unexpected {unexpected}")
    return head


# ---------------------------------------------------------------------- caches
class FeatureStore:
    """Encoded scans (model frame, patches, frozen backbone features) by fragment path.

    Kept in memory and on disk under cache_dir/<base hash>/features/, in the batch's format and
    key scheme (`amr.runtime.encodings`: one portable .npz per scan); a scan is encoded at most
    once per base model.
    """

    def __init__(self, base: RegistrationModel, preprocess: PreprocessConfig, base_sha256: str,
                 cache_dir: Path | None, reference_voxel: float = REFERENCE_VOXEL) -> None:
        self.networks = TorchStepNetworks(base)
        self.preprocess = preprocess
        self.reference_voxel = reference_voxel  # the base's (ExperimentConfig.reference_voxel)
        self.base_sha256 = base_sha256
        self.dir = Path(cache_dir) / base_sha256[:16] / "features" if cache_dir else None
        if self.dir:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.memory: dict[str, EncodedCloud] = {}

    def _file(self, path: Path) -> Path | None:
        if self.dir is None:
            return None
        # training scans are in metres: the data voxel is the base's reference voxel itself
        return self.dir / encoding_file_name(Path(path), f"torch-base|{self.base_sha256}", self.reference_voxel)

    def get(self, path: Path, load) -> EncodedCloud:
        key = str(path)
        if key in self.memory:
            return self.memory[key]
        file = self._file(path)
        if file is not None and file.exists():
            cloud = load_encoding(file)
        else:
            cloud = encode_cloud(self.networks, load(), self.preprocess, self.reference_voxel)
            if file is not None:
                # two trainers sharing a run (--models) may encode the same scan at once
                write_atomically(file, encoding_bytes(cloud))
        cloud.cache.clear()
        self.memory[key] = cloud
        return cloud

    def pair(self, pair: Pair) -> tuple[EncodedCloud, EncodedCloud]:
        return self.get(pair.source, pair.load_source), self.get(pair.target, pair.load_target)


class PriorStore:
    """The base model's estimate on every pair, in data units, in a JSON file per pair set."""

    def __init__(self, features: FeatureStore, chain: ChainConfig, cache_dir: Path | None, name: str) -> None:
        self.features, self.chain = features, chain
        self.file = features.dir.parent / f"priors_{name}.json" if cache_dir else None
        self.priors: dict[str, list] = {}
        if self.file is not None and self.file.exists():
            self.priors = json.loads(self.file.read_text())

    def get(self, pair: Pair) -> np.ndarray:
        if pair.id not in self.priors:
            src, tgt = self.features.pair(pair)
            result = run_chain(self.features.networks, self.chain, src, tgt, schedule=(), prior="base")
            self.priors[pair.id] = result.transform.tolist()
            for cloud in (src, tgt):
                # the chain keeps each scan's structure codes ((M, M, c), several MB) in its cache;
                # kept for every training scan they filled the memory at 2400 pairs
                cloud.cache.clear()
        return np.asarray(self.priors[pair.id], dtype=np.float64)

    def save(self) -> None:
        if self.file is not None:
            write_atomically(self.file, json.dumps(self.priors).encode())


# ---------------------------------------------------------------------- samples
@dataclass
class StepSample:
    """One step-training sample, everything in model units.

    src, tgt: encoded scans; transform: (4, 4) ground truth; prior: (4, 4) degraded prior;
    tau: its accuracy level; anchor masks (M_s,), (M_t,) bool; anchors_from_truth: the prior
    matched too few points, so the anchors came from the ground truth.
    """

    pair_id: str
    src: EncodedCloud
    tgt: EncodedCloud
    transform: np.ndarray
    prior: np.ndarray
    tau: int
    src_anchor_mask: np.ndarray
    tgt_anchor_mask: np.ndarray
    anchors_from_truth: bool
    node_corr: NodeCorrespondences


def epoch_position(seed: int, iteration: int, count: int) -> int:
    """Index into `count` items at a global iteration: a fresh permutation every epoch."""
    epoch, position = divmod(iteration, count)
    return int(np.random.default_rng([seed, epoch]).permutation(count)[position])


def anchors_for(src: EncodedCloud, tgt: EncodedCloud, transform: np.ndarray, radius: float):
    """Anchor masks (M_s,), (M_t,) bool under transform (4, 4, model units) and the numbers of
    matched fine points on each side."""
    src_matched = matched_point_mask(src.points_f, tgt.tree, transform, radius)
    tgt_matched = matched_point_mask(tgt.points_f, src.tree, invert(transform), radius)
    return (patch_anchor_mask(src.patches, src_matched), patch_anchor_mask(tgt.patches, tgt_matched),
            int(src_matched.sum()), int(tgt_matched.sum()))


class StepSampleSource:
    """Maps a global iteration to a sample for step model k (a pure function of seed, iteration, k)."""

    def __init__(self, pair_set: PairSet, features: FeatureStore, priors: PriorStore,
                 config: StepExperimentConfig, seed: int) -> None:
        self.pairs = pair_set.pairs
        self.features, self.priors, self.config, self.seed = features, priors, config, seed
        self.node_corr: dict[str, NodeCorrespondences] = {}

    def level(self, rng: np.random.Generator) -> int:
        steps = self.config.steps
        if steps.mode == "peal":
            return 0
        return sample_level(self.config.step_model, steps.num_levels, steps.num_steps, rng, steps.levels)

    def make(self, pair: Pair, tau: int, rng: np.random.Generator) -> StepSample:
        steps = self.config.steps
        src, tgt = self.features.pair(pair)
        truth = transform_to_model_units(pair.T_target_source, src.frame, tgt.frame)
        base_prior = transform_to_model_units(self.priors.get(pair), src.frame, tgt.frame)
        prior = degrade(base_prior, truth, tau, steps.num_levels, steps.degradation, rng)
        src_mask, tgt_mask, src_count, tgt_count = anchors_for(src, tgt, prior, steps.anchor_radius)
        from_truth = min(src_count, tgt_count) < steps.min_anchor_points
        if from_truth:
            src_mask, tgt_mask, _, _ = anchors_for(src, tgt, truth, steps.anchor_radius)
        if pair.id not in self.node_corr:
            self.node_corr[pair.id] = node_correspondences(
                src.points_f, tgt.points_f, src.patches, tgt.patches, truth, self.config.model.loss.positive_radius
            )
        return StepSample(pair.id, src, tgt, truth, prior, tau, src_mask, tgt_mask, from_truth,
                          self.node_corr[pair.id])

    def __getitem__(self, iteration: int) -> StepSample:
        pair = self.pairs[epoch_position(self.seed, iteration, len(self.pairs))]
        rng = np.random.default_rng([self.seed, iteration, self.config.step_model])
        return self.make(pair, self.level(rng), rng)


# ---------------------------------------------------------------------- trainer
class StepTrainer(Trainer):
    """Trains one step head over cached backbone features (see `Trainer` for the loop)."""

    def __init__(self, config: StepExperimentConfig, base: RegistrationModel, features: FeatureStore,
                 train_priors: PriorStore, train_set: PairSet, val_set: PairSet | None,
                 val_priors: PriorStore | None, out_dir: Path) -> None:
        torch.set_num_threads(config.optim.torch_threads)
        torch.manual_seed(config.optim.seed + 1000 * config.step_model)
        self.config = config
        self.base = base
        self.model = init_step_head(base, config.model, Path(config.init_from) if config.init_from else None)
        self.init_optimisation(out_dir)
        self.features, self.train_priors = features, train_priors
        self.train_set, self.val_set, self.val_priors = train_set, val_set, val_priors
        self.coarse_loss = OverlapAwareCircleLoss(config.model.loss)
        self.fine_loss = PointMatchingLoss()
        self.lgr = LGRConfig()
        self.anchors_from_truth = 0

    def check_resumable(self, saved: StepExperimentConfig) -> None:
        if saved.model != self.config.model or saved.steps != self.config.steps:
            raise ValueError("the checkpoint's step configuration differs from this run's")
        if saved.step_model != self.config.step_model:
            raise ValueError(f"the checkpoint trains step model {saved.step_model}, not {self.config.step_model}")
        if saved.base_sha256 != self.config.base_sha256:
            raise ValueError("the checkpoint was trained over another base model")

    def sample_source(self) -> StepSampleSource:
        return StepSampleSource(self.train_set, self.features, self.train_priors, self.config,
                                self.config.optim.seed)

    def samples(self):
        source = self.sample_source()
        return (source[i] for i in range(self.iteration, self.config.optim.iterations))

    def train_step(self, sample: StepSample) -> StepLosses | None:
        train_corr = self.refined_pairs(sample.node_corr)
        if len(train_corr) == 0:
            return None
        self.anchors_from_truth += int(sample.anchors_from_truth)
        self.model.train()
        (src_t, src_feats), (tgt_t, tgt_feats) = head_inputs(sample.src), head_inputs(sample.tgt)
        output = self.model.head(
            src_t, tgt_t, src_feats, tgt_feats, torch.from_numpy(train_corr),
            src_anchor_mask=torch.from_numpy(sample.src_anchor_mask),
            tgt_anchor_mask=torch.from_numpy(sample.tgt_anchor_mask),
            step_index=step_index_for(self.model, self.config.step_model),
        )
        losses = self.optimise(output, sample.node_corr, sample.transform)
        for cloud in (sample.src, sample.tgt):
            cloud.cache.clear()  # the head's tensors of a cached scan are rebuilt per use
        return losses

    def validation_level(self) -> int:
        """The accuracy level validation priors are made at: the middle of the model's levels."""
        steps = self.config.steps
        if steps.mode == "peal":
            return 0
        lowest, highest = model_levels(self.config.step_model, steps.num_levels, steps.num_steps, steps.levels)
        return (lowest + highest) // 2

    def validate(self) -> dict:
        """The head on validation pairs with priors of its own accuracy level: RR of its output
        against RR of the prior it was given, plus the ground-truth matching ratios."""
        if self.val_set is None:
            return {}
        self.model.eval()
        steps = self.config.steps
        # step model k answers to index k; the entries before it are never called
        networks = TorchStepNetworks(self.base, [self.model] * self.config.step_model)
        chain = ChainConfig(self.config.preprocess, self.lgr, anchor_radius=steps.anchor_radius)
        tau = self.validation_level()
        start = time.perf_counter()
        rows = []
        for i, pair in enumerate(self.val_set.pairs[: self.config.optim.validation_pairs]):
            src, tgt = self.features.pair(pair)
            truth = transform_to_model_units(pair.T_target_source, src.frame, tgt.frame)
            base_prior = transform_to_model_units(self.val_priors.get(pair), src.frame, tgt.frame)
            prior = degrade(base_prior, truth, tau, steps.num_levels, steps.degradation,
                            np.random.default_rng([17, i]))
            rows.append(validate_step(networks, chain, self.config.step_model, pair, src, tgt,
                                      self.config.model.loss.positive_radius, prior))
            for cloud in (src, tgt):
                cloud.cache.clear()
        self.val_priors.save()
        return {**summarise_validation(rows, time.perf_counter() - start), "val_tau": tau,
                "anchors_from_truth": self.anchors_from_truth}


# ---------------------------------------------------------------------- command
def step_model_dir(out: Path, steps: StepTrainingConfig, k: int) -> Path:
    return Path(out) / (f"step_{k}" if steps.mode == "amr" else "peal")


def pair_set_key(paths: list[Path]) -> str:
    """A short name for pair-set folders (several are trained on as one) in cache file names."""
    resolved = [Path(path).resolve() for path in paths]
    return "+".join(f"{path.name}_{hashlib.sha1(str(path).encode()).hexdigest()[:8]}" for path in resolved)


def run_train_steps(args) -> int:
    """Trains the step models one after another; finished ones are skipped, the current resumed."""
    base_path = Path(args.base)
    base, base_config = load_base(base_path)
    base_sha = file_sha256(base_path)
    one_way = () if args.one_way == "none" else tuple(k for k in args.one_way.split(",") if k)
    steps = StepTrainingConfig(
        num_steps=args.k, mode=args.mode, degradation=args.degradation, levels=args.levels, one_way=one_way,
        step_conditioning=not args.no_step_conditioning,
    )
    models = sorted(set(args.models)) if args.models else list(range(1, steps.num_models + 1))
    if not all(1 <= k <= steps.num_models for k in models):
        raise SystemExit(f"--models {models}: this run has step models 1..{steps.num_models}")
    optim = OptimConfig(**json.loads(Path(args.optim_config).read_text())) if args.optim_config else replace(
        base_config.optim, iterations=args.iterations, validate_every=max(args.iterations // 4, 1),
        learning_rate=1e-4, decay_every=10**9, num_workers=0,
    )
    if args.iterations:
        optim = replace(optim, iterations=args.iterations)
    overrides = list(args.optim or []) + [f"iterations={optim.iterations}"]
    torch.set_num_threads(optim.torch_threads)
    cache = Path(args.cache) if args.cache else None
    features = FeatureStore(base, base_config.preprocess, base_sha, cache, base_config.reference_voxel)
    chain = ChainConfig(base_config.preprocess, LGRConfig(), anchor_radius=steps.anchor_radius)
    train_set = load_pair_sets(args.data)
    if args.max_pairs:
        train_set = replace(train_set, pairs=train_set.pairs[: args.max_pairs])
    val_set = load_pair_set(args.val) if args.val else None
    train_priors = PriorStore(features, chain, cache, pair_set_key(args.data))
    val_priors = PriorStore(features, chain, cache, pair_set_key([args.val])) if val_set else None

    start = time.perf_counter()
    print(f"priors of the base model on {len(train_set.pairs)} training pairs (cached after the first run)", flush=True)
    for i, pair in enumerate(train_set.pairs):
        train_priors.get(pair)
        if (i + 1) % 50 == 0:
            train_priors.save()
            print(f"  {i + 1}/{len(train_set.pairs)} pairs, {time.perf_counter() - start:.0f} s", flush=True)
    train_priors.save()

    init_from = None
    if args.init_from:
        init_from = Path(args.init_from)
        init_config = StepExperimentConfig.from_dict(
            torch.load(init_from, map_location="cpu", weights_only=False)["config"])
        if init_config.base_sha256 != base_sha:
            # a start, not a resume: e.g. outdoor heads from the indoor ones, over a base fine-tuned from theirs
            print(f"note: {init_from} was trained over another base model than {base_path}; its weights are "
                  "only the starting point", flush=True)
    deadline = start + args.max_hours * 3600 if args.max_hours else None
    for k in models:
        config = StepExperimentConfig(
            name=f"{steps.mode}-{k}", step_model=k, steps=steps, model=step_head_config(base_config.model, steps),
            preprocess=base_config.preprocess, base_checkpoint=str(base_path), base_sha256=base_sha, optim=optim,
            init_from=str(init_from) if init_from else None,
        )
        out = step_model_dir(args.out, steps, k)
        trainer = StepTrainer(config, base, features, train_priors, train_set, val_set, val_priors, out)
        if (out / CHECKPOINT_NAME).exists():
            trainer.load(out / CHECKPOINT_NAME)
        trainer.apply_optim_arguments(overrides)
        if trainer.iteration >= trainer.config.optim.iterations:
            print(f"step model {k}: done ({trainer.iteration} iterations)", flush=True)
            continue
        remaining = None if deadline is None else deadline - time.perf_counter()
        if remaining is not None and remaining <= 0:
            break
        print(f"step model {k}: training from iteration {trainer.iteration}", flush=True)
        trainer.run(stop_after_s=remaining)
        print(f"saved {out / CHECKPOINT_NAME} at iteration {trainer.iteration}", flush=True)
        if trainer.iteration < trainer.config.optim.iterations:
            break  # out of time: the next run resumes here
    return 0


def load_step_heads(directory: Path, mode: str = "amr") -> tuple[list[MatchingHead], list[StepExperimentConfig]]:
    """The trained step heads of a `amr train steps --out` folder, in step order."""
    directory = Path(directory)
    names = sorted((p for p in directory.glob("step_*") if p.is_dir()), key=lambda p: int(p.name.split("_")[1])) \
        if mode == "amr" else [directory / "peal"]
    heads, configs = [], []
    for name in names:
        state = torch.load(name / CHECKPOINT_NAME, map_location="cpu", weights_only=False)
        config = StepExperimentConfig.from_dict(state["config"])
        head = MatchingHead(config.model)
        head.load_state_dict(state["model"])
        heads.append(head.eval())
        configs.append(config)
    if not heads:
        raise FileNotFoundError(f"no step models in {directory}; train them with `amr train steps`")
    return heads, configs
