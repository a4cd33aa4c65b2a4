"""Registration methods backed by torch checkpoints, registered for `amr eval` via entry points."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from amr.evaluation.methods import MethodOptions, MethodResult

CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_BASE_CHECKPOINT = CHECKPOINTS / "base" / "latest.pt"
DEFAULT_STEPS_DIR = CHECKPOINTS / "steps"


def build_base_method(options: MethodOptions):
    """the base network (torch checkpoint) + numpy LGR; --option checkpoint=PATH"""
    return _chain_method(options, "base")


def _chain_method(options: MethodOptions, mode: str):
    import torch

    from amr.geometry import LGRConfig
    from amr.runtime.chain import ChainConfig, register_pair

    from .networks import TorchStepNetworks
    from .train.steps import file_sha256, load_base, load_step_heads

    steps = int(options.extra.get("steps", 5))
    base_path = Path(options.extra.get("checkpoint", DEFAULT_BASE_CHECKPOINT))
    steps_dir = Path(options.extra.get("steps_dir", DEFAULT_STEPS_DIR))
    if not base_path.exists():
        raise FileNotFoundError(f"no base checkpoint at {base_path}; train one with `amr train base`")
    torch.set_num_threads(int(options.extra.get("threads", 1)))
    base, base_config = load_base(base_path)
    heads, configs, schedule = [], [], ()
    if mode != "base":
        heads, configs = load_step_heads(steps_dir, mode)
        base_sha = file_sha256(base_path)
        if any(c.base_sha256 != base_sha for c in configs):
            raise ValueError(f"the step models in {steps_dir} were trained over another base model than {base_path}")
        if mode == "amr" and steps > len(heads):
            raise ValueError(f"amr-{steps} needs {steps} step models; {steps_dir} has {len(heads)}")
        schedule = tuple(range(1, steps + 1)) if mode == "amr" else (1,) * steps
    networks = TorchStepNetworks(base, heads)
    anchor_radius = configs[0].steps.anchor_radius if configs else 0.0375
    chain = ChainConfig(base_config.preprocess, LGRConfig(), anchor_radius=anchor_radius)
    chain = dataclasses.replace(chain, **{name: float(options.extra[name])
                                          for name in ("stop_rotation_deg", "stop_translation")
                                          if name in options.extra})
    prior = options.extra.get("prior", "base")
    if prior not in ("base", "identity", "fpfh"):
        raise ValueError(f"prior must be base, identity or fpfh, got {prior!r}")
    fpfh = None
    if prior == "fpfh":
        from amr.evaluation.methods import build_method

        fpfh = build_method("fpfh-ransac", MethodOptions(options.sampling_voxel, options.seed))

    def run(src_points: np.ndarray, tgt_points: np.ndarray) -> MethodResult:
        initial = fpfh(src_points, tgt_points).transform if fpfh is not None else prior
        result = register_pair(networks, chain, src_points, tgt_points, schedule, initial, options.sampling_voxel)
        info = {
            "steps_run": len(result.steps) - 1,
            "stopped_early": result.stopped_early,
            "inlier_ratio": result.inlier_ratio,
            "estimated_overlap": result.estimated_overlap,
            "step_transforms": [step.transform.tolist() for step in result.steps],
            "step_inlier_ratios": [step.inlier_ratio for step in result.steps],
            "step_times_s": [step.time_s for step in result.steps],
            **{f"time_{k}": v for k, v in result.timings.items()},
        }
        return MethodResult(result.transform, info)

    return run


def build_amr_method(options: MethodOptions):
    """AMR: base prior, then step models f_1..f_K (amr-K; --option steps_dir=, prior=base|identity|fpfh)"""
    return _chain_method(options, "amr")


def build_peal_method(options: MethodOptions):
    """PEAL-style baseline: one step model applied K times (peal-K; --option steps_dir=)"""
    return _chain_method(options, "peal")
