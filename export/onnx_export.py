"""ONNX graphs of the trained models: the backbone (once per cloud) and one head per step model.

Graph contracts (the runtime in service/runtime/onnx_networks.py feeds them by name):

backbone.onnx: FlatInputKPConvFPN's inputs (feats, points_i, neighbors_i, subsampling_i,
    upsampling_i) -> feats_c (S_last, C_c), feats_f (S_fine, C_f).
step_k.onnx (k = 0 the base head, 1..K the step heads; step index baked in):
    src_/tgt_ codes (M, M, c) f32 (the weight-free structure-embedding codes, computed once per
    cloud in numpy by `amr.geometry.structure.structure_codes`: every head folds its own
    projection of them into attention, so no graph computes the N^2 k sinusoids), feats_c (M, C_c) f32, points_f (N, 3) f32,
    feats_f (N, C_f) f32, node_knn_indices (M, K) i64 (shadow N), node_knn_masks (M, K) bool,
    node_masks (M,) bool, and for k >= 1 anchor_mask (M,) bool
    -> src_node_corr (P,) i64, tgt_node_corr (P,) i64, node_corr_scores (P,) f32,
       score_matrices (P, K, K) f32, src_/tgt_patch_points (P, K, 3) f32,
       src_/tgt_patch_masks (P, K) bool; P = num_correspondences (fixed).
Point and superpoint counts are dynamic axes; widths, P and the patch size are fixed.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from .nn.backbone import FlatInputKPConvFPN
from .nn.model import CloudTensors, MatchingHead, RegistrationModel

OPSET = 17
CLOUD_INPUTS = ("codes", "feats_c", "points_f", "feats_f", "node_knn_indices", "node_knn_masks", "node_masks")
HEAD_OUTPUTS = ("src_node_corr", "tgt_node_corr", "node_corr_scores", "score_matrices",
                "src_patch_points", "tgt_patch_points", "src_patch_masks", "tgt_patch_masks")


def head_input_names(with_anchors: bool) -> list[str]:
    names = [f"{side}_{name}" for side in ("src", "tgt") for name in CLOUD_INPUTS]
    if with_anchors:
        names += ["src_anchor_mask", "tgt_anchor_mask"]
    return names


def head_dynamic_axes(with_anchors: bool) -> dict[str, dict[int, str]]:
    axes = {}
    for side, nodes, points in (("src", "M_s", "N_s"), ("tgt", "M_t", "N_t")):
        axes |= {f"{side}_codes": {0: nodes, 1: nodes}, f"{side}_feats_c": {0: nodes}, f"{side}_points_f": {0: points},
                 f"{side}_feats_f": {0: points}, f"{side}_node_knn_indices": {0: nodes},
                 f"{side}_node_knn_masks": {0: nodes}, f"{side}_node_masks": {0: nodes}}
        if with_anchors:
            axes[f"{side}_anchor_mask"] = {0: nodes}
    return axes


class ExportableHead(nn.Module):
    """A matching head with flat tensor inputs and outputs (see the module docstring).

    step_index: the step index a step-conditioned head reads, fixed in the graph.
    """

    def __init__(self, head: MatchingHead, step_index: int | None, with_anchors: bool) -> None:
        super().__init__()
        self.head = head
        self.with_anchors = with_anchors
        conditioned = head.config.transformer.num_steps > 0
        self.register_buffer("step_index", torch.tensor(step_index if conditioned else 0), persistent=False)
        self.conditioned = conditioned

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        n = len(CLOUD_INPUTS)
        clouds, feats, codes_by_side = [], [], []
        for side in range(2):
            codes, feats_c, points_f, feats_f, knn, knn_masks, node_masks = inputs[side * n : (side + 1) * n]
            # points_c is read only through the structure embedding, which the codes replace
            clouds.append(CloudTensors(None, None, points_f, None, knn, knn_masks, node_masks))
            feats.append((feats_c, feats_f))
            codes_by_side.append(codes)
        anchors = inputs[2 * n :] if self.with_anchors else (None, None)
        output = self.head.head(
            clouds[0], clouds[1], feats[0], feats[1],
            src_anchor_mask=anchors[0], tgt_anchor_mask=anchors[1],
            step_index=self.step_index if self.conditioned else None,
            src_codes=codes_by_side[0], tgt_codes=codes_by_side[1],
        )
        m = output.matching
        return (m.src_node_corr, m.tgt_node_corr, m.node_corr_scores, m.log_assignment[:, :-1, :-1].exp(),
                m.src_patch_points, m.tgt_patch_points, m.src_patch_masks, m.tgt_patch_masks)

    @staticmethod
    def example_inputs(src: CloudTensors, tgt: CloudTensors, src_backbone, tgt_backbone, src_codes: Tensor,
                       tgt_codes: Tensor, anchors: tuple[Tensor, Tensor] | None) -> tuple[Tensor, ...]:
        flat = []
        for cloud, (feats_c, feats_f), codes in ((src, src_backbone, src_codes), (tgt, tgt_backbone, tgt_codes)):
            flat += [codes, feats_c, cloud.points_f, feats_f, cloud.node_knn_indices,
                     cloud.node_knn_masks, cloud.node_masks]
        return (*flat, *(anchors or ()))


def _export(module: nn.Module, args: tuple, path: Path, input_names: list[str], output_names: list[str],
            dynamic_axes: dict) -> None:
    # The TorchScript exporter: seconds here, where the dynamo one takes minutes on these graphs.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, input_names=input_names,
                          output_names=output_names, dynamic_axes=dynamic_axes, opset_version=OPSET)


@torch.no_grad()
def export_backbone(base: RegistrationModel, example: CloudTensors, path: Path) -> list[str]:
    """Writes backbone.onnx traced on one example cloud; returns its input names."""
    flat = FlatInputKPConvFPN(base.backbone).eval()
    _export(flat, flat.flat_inputs(example.feats, example.pyramid), path, flat.input_names(),
            flat.output_names(), flat.dynamic_axes())
    return flat.input_names()


@torch.no_grad()
def export_head(head: MatchingHead, step_index: int, src: CloudTensors, tgt: CloudTensors,
                src_backbone, tgt_backbone, path: Path) -> None:
    """Writes step_k.onnx for head (step 0 = the base head, without anchor inputs), traced on one
    example pair (codes computed here from its superpoints)."""
    if not head.transformer.embedding.linear:
        raise ValueError("the bundle format needs a structure embedding linear in its codes (reduction 'mean')")
    with_anchors = step_index > 0
    module = ExportableHead(head.eval(), step_index, with_anchors).eval()
    anchors = None
    if with_anchors:
        anchors = (torch.arange(len(src.points_c)) % 2 == 0, torch.arange(len(tgt.points_c)) % 3 == 0)
    args = ExportableHead.example_inputs(src, tgt, src_backbone, tgt_backbone, head.structure_codes(src.points_c),
                                         head.structure_codes(tgt.points_c), anchors)
    _export(module, args, path, head_input_names(with_anchors), list(HEAD_OUTPUTS), head_dynamic_axes(with_anchors))
