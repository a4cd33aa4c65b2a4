"""The methods every install has: the classical baselines and an identity reference."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import OptionsError
from .methods import MethodOptions, MethodResult, register_method


@register_method("identity", "returns the identity: the floor any method must clear")
def _identity(options: MethodOptions):
    def run(src_points: np.ndarray, tgt_points: np.ndarray) -> MethodResult:
        return MethodResult(np.eye(4))

    return run


def _classical_factory(global_method: str, refine: str | None):
    def factory(options: MethodOptions):
        from ..baselines import ClassicalConfig, ClassicalPipeline

        known = {f.name for f in dataclasses.fields(ClassicalConfig)}
        unknown = set(options.extra) - known
        if unknown:  # a typo in --option must not be ignored silently
            raise OptionsError(f"unknown options for a classical method: {sorted(unknown)}; known: {sorted(known)}")
        config = ClassicalConfig.from_options(options)
        pipeline = ClassicalPipeline(config, global_method, refine)

        def run(src_points: np.ndarray, tgt_points: np.ndarray) -> MethodResult:
            transform, info = pipeline(src_points, tgt_points)
            return MethodResult(transform, info)

        return run

    return factory


for _global, _global_label in (("ransac", "fpfh-ransac"), ("fgr", "fgr")):
    for _refine, _refine_label in ((None, ""), ("icp", "-icp"), ("gicp", "-gicp")):
        _name = _global_label + _refine_label
        _text = {"ransac": "open3d FPFH + RANSAC", "fgr": "open3d FPFH + FGR"}[_global]
        if _refine == "icp":
            _text += ", then point-to-plane ICP"
        elif _refine == "gicp":
            _text += ", then small_gicp VGICP"
        register_method(_name, _text)(_classical_factory(_global, _refine))


@register_method("amr-onnx-K", "the shipped bundle through onnxruntime, K steps (amr-onnx-5; --option bundle=DIR, "
                 "hypotheses=N, exhaustive=true)")
def _amr_onnx(options: MethodOptions):
    from ..options import RegistrationOptions
    from ..runtime.runtime import Runtime

    # --option keys of the evaluation itself; every other key is a registration option, checked
    # (unknown names included) by the one contract
    evaluation = {key: options.extra[key] for key in ("bundle", "threads", "exhaustive") if key in options.extra}
    registration = RegistrationOptions(
        voxel_size=options.voxel_size,
        **{key: value for key, value in options.extra.items() if key not in evaluation})
    runtime = Runtime.load(evaluation.get("bundle"), threads=int(evaluation.get("threads", 1)))
    exhaustive = bool(evaluation.get("exhaustive", False))

    def run(src_points: np.ndarray, tgt_points: np.ndarray) -> MethodResult:
        result = runtime.register(src_points, tgt_points, registration, exhaustive=exhaustive)
        info = {"steps_run": len(result.chain.steps) - 1, "stopped_early": result.chain.stopped_early,
                "registered": result.registered, "confidence": result.confidence,
                **result.quality, "step_transforms": [s.transform.tolist() for s in result.chain.steps],
                "step_times_s": [s.time_s for s in result.chain.steps],
                "hypotheses": None if result.search is None else result.search.summary(),
                "scale": None if result.scale is None else result.scale.to_dict(),
                **{f"time_{k}": v for k, v in result.timings.items()}}
        return MethodResult(result.transform, info)

    return run
