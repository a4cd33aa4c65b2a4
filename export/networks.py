"""The torch models behind `amr.runtime.chain.StepNetworks`: the base model and its step heads.

The ONNX bundle implements the same protocol in service/, so the chain that validation,
evaluation and serving run is one piece of code.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from amr.geometry import PreparedCloud
from amr.runtime.chain import EncodedCloud, PatchMatches, cloud_structure_codes

from .nn.model import CloudTensors, MatchingHead, RegistrationModel, matching_to_numpy


def head_inputs(cloud: EncodedCloud) -> tuple[CloudTensors, tuple[torch.Tensor, torch.Tensor]]:
    """The tensors a head reads for one encoded cloud, made once and kept in cloud.cache."""
    if "torch" not in cloud.cache:
        tensors = CloudTensors.for_head(cloud.points_f, cloud.points_c, cloud.patches)
        feats = (torch.from_numpy(np.asarray(cloud.feats_c, dtype=np.float32)),
                 torch.from_numpy(np.asarray(cloud.feats_f, dtype=np.float32)))
        cloud.cache["torch"] = (tensors, feats)
    return cloud.cache["torch"]


def head_codes(head: MatchingHead, cloud: EncodedCloud) -> torch.Tensor | None:
    """The cloud's structure-embedding codes (M, M, c) for `head` (`cloud_structure_codes`: once
    per cloud, shared with every head and the ONNX networks); None when the head's embedding is
    not linear in codes."""
    embedding = head.transformer.embedding
    if not embedding.linear:
        return None
    return torch.from_numpy(cloud_structure_codes(cloud, embedding.structure))


def step_index_for(head: MatchingHead, step_model: int) -> torch.Tensor | None:
    """The () long step index a step-conditioned head reads; None for a head without conditioning."""
    return torch.tensor(step_model) if head.config.transformer.num_steps > 0 else None


def anchor_tensor(mask: np.ndarray | None) -> torch.Tensor | None:
    return None if mask is None else torch.from_numpy(np.asarray(mask, dtype=bool))


class TorchStepNetworks:
    """Base model (step model 0) and step heads f_1..f_K (step models 1..K), all in eval mode."""

    def __init__(self, base: RegistrationModel, step_heads: Sequence[MatchingHead] = ()) -> None:
        self.base = base.eval()
        self.step_heads = [head.eval() for head in step_heads]

    @property
    def num_step_models(self) -> int:
        return len(self.step_heads)

    def head(self, step_model: int) -> MatchingHead:
        return self.base if step_model == 0 else self.step_heads[step_model - 1]

    @torch.no_grad()
    def encode(self, prepared: PreparedCloud) -> tuple[np.ndarray, np.ndarray]:
        feats_c, feats_f = self.base.encode(CloudTensors.from_prepared(prepared))
        return feats_c.numpy(), feats_f.numpy()

    @torch.no_grad()
    def match(
        self,
        step_model: int,
        src: EncodedCloud,
        tgt: EncodedCloud,
        src_anchor_mask: np.ndarray | None,
        tgt_anchor_mask: np.ndarray | None,
    ) -> PatchMatches:
        head = self.head(step_model)
        (src_t, src_feats), (tgt_t, tgt_feats) = head_inputs(src), head_inputs(tgt)
        output = head.head(
            src_t, tgt_t, src_feats, tgt_feats,
            src_anchor_mask=anchor_tensor(src_anchor_mask), tgt_anchor_mask=anchor_tensor(tgt_anchor_mask),
            step_index=step_index_for(head, step_model),
            src_codes=head_codes(head, src), tgt_codes=head_codes(head, tgt),
        )
        arrays = matching_to_numpy(output.matching)
        return PatchMatches(
            src_node_corr=output.matching.src_node_corr.numpy(),
            tgt_node_corr=output.matching.tgt_node_corr.numpy(),
            node_corr_scores=output.matching.node_corr_scores.numpy(),
            **arrays,
        )
