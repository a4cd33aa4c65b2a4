"""Registration methods backed by torch checkpoints, registered for `amr eval` via entry points."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.evaluation.methods import MethodOptions, MethodResult

DEFAULT_BASE_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "base" / "latest.pt"


def build_base_method(options: MethodOptions):
    """the base network (torch checkpoint) + numpy LGR; --option checkpoint=PATH"""
    import torch

    from service.geometry import LGRConfig

    from .inference import register_with_model
    from .nn.model import RegistrationModel
    from .train.config import ExperimentConfig

    path = Path(options.extra.get("checkpoint", DEFAULT_BASE_CHECKPOINT))
    if not path.exists():
        raise FileNotFoundError(f"no base checkpoint at {path}; train one with `amr train base`")
    torch.set_num_threads(int(options.extra.get("threads", 1)))
    state = torch.load(path, map_location="cpu", weights_only=False)
    config = ExperimentConfig.from_dict(state["config"])
    model = RegistrationModel(config.model)
    model.load_state_dict(state["model"])
    model.eval()
    lgr = LGRConfig()

    def run(src_points: np.ndarray, tgt_points: np.ndarray) -> MethodResult:
        transform, info = register_with_model(model, config.preprocess, lgr, src_points, tgt_points,
                                              options.voxel_size)
        return MethodResult(transform, info)

    return run
