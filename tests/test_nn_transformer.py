"""Structure embedding, attention layers and the geometric transformer (export/nn)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from amr.export.nn.attention import (  # noqa: E402
    MASK_VALUE,
    MultiHeadAttention,
    RPEMultiHeadAttention,
    RPETransformerLayer,
    TransformerLayer,
)
from amr.export.nn.config import TransformerConfig  # noqa: E402
from amr.export.nn.embedding import GeometricStructureEmbedding  # noqa: E402
from amr.export.nn.transformer import (  # noqa: E402
    BLOCK_KINDS,
    GeometricTransformer,
    TransformerBlock,
    register_block_kind,
)
from amr.geometry.structure import sinusoids  # noqa: E402

torch.set_num_threads(1)

SMALL_CONFIG = TransformerConfig(input_dim=16, hidden_dim=32, output_dim=24, num_heads=4)


def random_rotation(generator: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def rigid_motion(points: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """R p + t in float64, returned as float32 (so only the input rounding differs)."""
    generator = torch.Generator().manual_seed(seed)
    rotation = random_rotation(generator)
    translation = torch.tensor([3.0, -2.0, 5.0], dtype=torch.float64)
    return (points.double() @ rotation.T + translation).float()


def superpoints(n: int, seed: int = 0) -> torch.Tensor:
    """(n, 3) points in a 3 m box with well-separated distances (no k-NN ties)."""
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=generator) * 3.0


# ----------------------------------------------------------------------------- embedding


@pytest.mark.parametrize("n", [1, 2, 3, 4, 17])
def test_embedding_shape_for_any_size(n):
    embedding = GeometricStructureEmbedding(32, 0.2, 15.0, angle_k=3)
    out = embedding(superpoints(n))
    assert out.shape == (n, n, 32)
    assert torch.isfinite(out).all()


def test_small_cloud_equals_clamped_k():
    """N <= angle_k gives the embedding with k = N - 1 (the clamp), under max and mean."""
    points = superpoints(3, seed=5)
    for reduction in ("max", "mean"):
        torch.manual_seed(0)
        with_k3 = GeometricStructureEmbedding(32, 0.2, 15.0, 3, reduction)
        with_k2 = GeometricStructureEmbedding(32, 0.2, 15.0, 2, reduction)
        with_k2.load_state_dict(with_k3.state_dict())
        assert torch.allclose(with_k3(points), with_k2(points), atol=1e-6)
    # N == 1: no neighbour, so only the distance part (d_ii = 0) remains.
    embedding = GeometricStructureEmbedding(32, 0.2, 15.0, 3)
    distance_only = embedding.proj_d(torch.from_numpy(sinusoids(np.zeros((1, 1)), 32)))
    assert torch.allclose(embedding(points[:1]), distance_only)


@pytest.mark.parametrize("reduction", ["max", "mean"])
def test_structure_embedding_is_rigid_invariant(reduction):
    torch.manual_seed(0)
    embedding = GeometricStructureEmbedding(64, 0.2, 15.0, 3, reduction)
    points = superpoints(60)
    with torch.no_grad():
        original = embedding(points)
        moved = embedding(rigid_motion(points))
    assert (original - moved).abs().max() < 1e-4


def test_chunked_embedding_matches_and_backpropagates():
    torch.manual_seed(0)
    points = superpoints(25)
    for reduction in ("max", "mean"):
        embedding = GeometricStructureEmbedding(32, 0.2, 15.0, 3, reduction)
        full = embedding(points)
        full.square().sum().backward()
        grads = [p.grad.clone() for p in embedding.parameters()]
        embedding.zero_grad()
        embedding.chunk_size = 7
        chunked = embedding(points)
        chunked.square().sum().backward()
        assert torch.allclose(full, chunked, atol=1e-6)
        for grad, param in zip(grads, embedding.parameters(), strict=True):
            assert torch.allclose(grad, param.grad, rtol=1e-4, atol=1e-4)
        with torch.no_grad():  # the preallocated-output path
            assert torch.allclose(embedding(points), full, atol=1e-6)


# ----------------------------------------------------------------------------- attention


def test_key_mask_ignores_masked_keys():
    torch.manual_seed(0)
    attention = MultiHeadAttention(32, 4).eval()
    rpe = RPEMultiHeadAttention(32, 4).eval()
    queries, keys, positions = torch.randn(6, 32), torch.randn(9, 32), torch.randn(6, 9, 32)
    key_mask = torch.tensor([True, False, True, True, False, False, True, True, False])
    changed = keys.clone()
    changed[~key_mask] = 100.0 * torch.randn(int((~key_mask).sum()), 32)
    changed_positions = positions.clone()
    changed_positions[:, ~key_mask] = 50.0
    additive = torch.where(key_mask, 0.0, MASK_VALUE)
    per_query = key_mask.expand(6, 9)
    for mask in (key_mask, additive, per_query):
        out, weights = attention(queries, keys, keys, key_mask=mask)
        out_changed, _ = attention(queries, changed, changed, key_mask=mask)
        assert torch.allclose(out, out_changed, atol=1e-6)
        assert torch.all(weights[:, :, ~key_mask] == 0)
        out, _ = rpe(queries, keys, keys, positions, key_mask=mask)
        out_changed, _ = rpe(queries, changed, changed, changed_positions, key_mask=mask)
        assert torch.allclose(out, out_changed, atol=1e-6)


def test_fully_masked_row_is_finite_and_gets_no_message():
    torch.manual_seed(0)
    attention = MultiHeadAttention(32, 4)
    queries, keys = torch.randn(4, 32), torch.randn(5, 32, requires_grad=True)
    per_query = torch.ones(4, 5, dtype=torch.bool)
    per_query[1] = False  # query 1 may attend nothing
    out, weights = attention(queries, keys, keys, key_mask=per_query)
    assert torch.isfinite(out).all()
    assert torch.all(weights[:, 1] == 0)
    assert torch.allclose(out[1], attention.proj_v.bias.new_zeros(32))
    out.sum().backward()
    assert torch.isfinite(keys.grad).all()
    # Every key masked: the whole layer stays finite.
    layer = TransformerLayer(32, 4)
    result = layer(queries, keys.detach(), key_mask=torch.zeros(5, dtype=torch.bool))
    assert torch.isfinite(result).all()


def test_rpe_scores_equal_explicit_projection():
    torch.manual_seed(0)
    rpe = RPEMultiHeadAttention(32, 4)
    queries, keys, positions = torch.randn(7, 32), torch.randn(8, 32), torch.randn(7, 8, 32)
    _, weights = rpe(queries, keys, keys, positions)
    q = rpe.split_heads(rpe.proj_q(queries))
    k = rpe.split_heads(rpe.proj_k(keys))
    p = rpe.proj_p(positions).unflatten(-1, (4, 8))  # (N, M, H, d/H)
    explicit = (q @ k.transpose(-1, -2) + torch.einsum("hnc,nmhc->hnm", q, p)) / math.sqrt(8)
    assert torch.allclose(weights, explicit.softmax(-1), atol=1e-6)


def test_update_mask_keeps_rows():
    torch.manual_seed(0)
    layer = RPETransformerLayer(32, 4)
    states, positions = torch.randn(6, 32), torch.randn(6, 6, 32)
    anchors = torch.tensor([True, True, False, False, True, False])
    out = layer(states, states, positions, key_mask=anchors, update_mask=~anchors)
    full = layer(states, states, positions, key_mask=anchors)
    assert torch.equal(out[anchors], states[anchors])
    assert torch.allclose(out[~anchors], full[~anchors])


# ----------------------------------------------------------------------------- transformer


def transformer_inputs(n: int, m: int, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    return (
        superpoints(n, seed),
        superpoints(m, seed + 1),
        torch.randn(n, 16, generator=generator),
        torch.randn(m, 16, generator=generator),
    )


def test_transformer_shapes_and_precomputed_embeddings():
    torch.manual_seed(0)
    model = GeometricTransformer(SMALL_CONFIG).eval()
    src_points, tgt_points, src_feats, tgt_feats = transformer_inputs(20, 13)
    with torch.no_grad():
        src_out, tgt_out = model(src_points, tgt_points, src_feats, tgt_feats)
        cached = model(
            src_points,
            tgt_points,
            src_feats,
            tgt_feats,
            src_embedding=model.compute_embedding(src_points),
            tgt_embedding=model.compute_embedding(tgt_points),
        )
    assert src_out.shape == (20, 24) and tgt_out.shape == (13, 24)
    assert torch.allclose(src_out, cached[0]) and torch.allclose(tgt_out, cached[1])
    assert [type(block).__name__ for block in model.blocks] == [
        "SelfAttentionBlock",
        "CrossAttentionBlock",
    ] * 3


def test_transformer_is_invariant_to_rigid_motion_of_a_cloud():
    torch.manual_seed(0)
    model = GeometricTransformer(SMALL_CONFIG).eval()
    src_points, tgt_points, src_feats, tgt_feats = transformer_inputs(40, 35)
    with torch.no_grad():
        original = model(src_points, tgt_points, src_feats, tgt_feats)
        moved = model(rigid_motion(src_points, 1), tgt_points, src_feats, tgt_feats)
        both = model(rigid_motion(src_points, 2), rigid_motion(tgt_points, 3), src_feats, tgt_feats)
    for out in (moved, both):
        assert (out[0] - original[0]).abs().max() < 1e-4
        assert (out[1] - original[1]).abs().max() < 1e-4


def test_cross_block_updates_source_first():
    """tgt attends to the *updated* src: changing tgt's input changes src, and the order shows."""
    torch.manual_seed(0)
    config = TransformerConfig(input_dim=16, hidden_dim=32, output_dim=32, blocks=("cross",))
    model = GeometricTransformer(config).eval()
    src_points, tgt_points, src_feats, tgt_feats = transformer_inputs(5, 6)
    with torch.no_grad():
        src_out, tgt_out = model(src_points, tgt_points, src_feats, tgt_feats)
        layer = model.blocks[0].layer
        src_hidden = layer(model.in_proj(src_feats), model.in_proj(tgt_feats))
        tgt_hidden = layer(model.in_proj(tgt_feats), src_hidden)
    assert torch.allclose(src_out, model.out_proj(src_hidden), atol=1e-6)
    assert torch.allclose(tgt_out, model.out_proj(tgt_hidden), atol=1e-6)


def test_block_registry_and_one_way_option():
    with pytest.raises(ValueError):
        GeometricTransformer(TransformerConfig(blocks=("self", "bogus")))
    with pytest.raises(ValueError, match="one-way"):
        GeometricTransformer(SMALL_CONFIG, one_way=("sideways",))

    @register_block_kind("test_identity")
    class IdentityBlock(TransformerBlock):
        def forward(self, src_feats, tgt_feats, context):
            assert context.src_anchor_mask is not None
            return src_feats, tgt_feats

    try:
        config = TransformerConfig(
            input_dim=16, hidden_dim=32, output_dim=32, blocks=("test_identity",)
        )
        model = GeometricTransformer(config)
        src_points, tgt_points, src_feats, tgt_feats = transformer_inputs(4, 5)
        anchors = torch.tensor([True, False, True, False])
        out, _ = model(src_points, tgt_points, src_feats, tgt_feats, src_anchor_mask=anchors)
        assert torch.allclose(out, model.out_proj(model.in_proj(src_feats)))
    finally:
        del BLOCK_KINDS["test_identity"]


# ----------------------------------------------------------------------------- ONNX export


def _onnx_export(module, args, path, input_names, output_names, dynamic_axes):
    """Legacy (TorchScript) exporter: a few seconds, where the dynamo one takes ~20 s here."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            dynamo=False,
            input_names=input_names,
            output_names=output_names,
            dynamic_axes=dynamic_axes,
            opset_version=17,
        )


class _TransformerOnCodes(torch.nn.Module):
    """The transformer as a head graph sees it: features and weight-free codes in, no points."""

    def __init__(self, model: GeometricTransformer) -> None:
        super().__init__()
        self.model = model

    def forward(self, src_feats_c, tgt_feats_c, src_codes, tgt_codes):
        return self.model(None, None, src_feats_c, tgt_feats_c,
                          src_embedding=self.model.compute_embedding(None, src_codes),
                          tgt_embedding=self.model.compute_embedding(None, tgt_codes))


def test_transformer_exports_to_onnx_with_dynamic_sizes(tmp_path):
    pytest.importorskip("onnx")
    torch.manual_seed(0)
    model = GeometricTransformer(dataclasses.replace(SMALL_CONFIG, reduction="mean", sinusoid_dim=8)).eval()

    def inputs(n, m, seed=0):
        src_points, tgt_points, src_feats, tgt_feats = transformer_inputs(n, m, seed)
        return src_feats, tgt_feats, model.embedding.codes(src_points), model.embedding.codes(tgt_points)

    names = ["src_feats_c", "tgt_feats_c", "src_codes", "tgt_codes"]
    axes = {"src_feats_c": {0: "N"}, "src_codes": {0: "N", 1: "N"}, "src_feats": {0: "N"}}
    axes |= {"tgt_feats_c": {0: "M"}, "tgt_codes": {0: "M", 1: "M"}, "tgt_feats": {0: "M"}}
    path = tmp_path / "transformer.onnx"
    wrapper = _TransformerOnCodes(model)
    _onnx_export(wrapper, inputs(20, 25), path, names, ["src_feats", "tgt_feats"], axes)
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n, m in [(33, 7), (3, 2), (1, 4)]:  # none is the trace size; 3 and 1 are below angle_k + 1
        args = inputs(n, m, seed=n)
        with torch.no_grad():
            expected = wrapper(*args)
        outputs = session.run(None, {name: x.numpy() for name, x in zip(names, args, strict=True)})
        for out, ref in zip(outputs, expected, strict=True):
            assert out.shape == tuple(ref.shape)
            assert np.abs(out - ref.numpy()).max() < 1e-4


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit.trace's own
def test_the_numpy_structure_embedding_refuses_to_be_traced():
    embedding = GeometricStructureEmbedding(16, 0.2, 15.0, 3)
    with pytest.raises(RuntimeError, match="numpy"):
        torch.jit.trace(embedding, (superpoints(5),))


def test_factored_structure_embedding_equals_the_materialised_one_with_gradients():
    torch.manual_seed(0)
    config = TransformerConfig(input_dim=16, hidden_dim=32, output_dim=32, num_heads=4, reduction="mean",
                               sinusoid_dim=8, blocks=("self", "cross", "self"))
    model = GeometricTransformer(config)
    src_points, tgt_points, src_feats, tgt_feats = transformer_inputs(11, 2)  # 2 < angle_k + 1 too
    factored = model.compute_embedding(src_points)
    assert factored.codes.shape == (11, 11, 2 * 8 + 1)
    assert torch.allclose(factored.materialise(), model.embedding(src_points), atol=1e-5)
    out_factored = model(src_points, tgt_points, src_feats, tgt_feats)
    out_plain = model(src_points, tgt_points, src_feats, tgt_feats, model.embedding(src_points),
                      model.embedding(tgt_points))
    for a, b in zip(out_factored, out_plain, strict=True):
        assert torch.allclose(a, b, atol=1e-5)
    grads = []
    for outputs in (out_factored, out_plain):
        model.zero_grad()
        (outputs[0].square().sum() + outputs[1].sum()).backward(retain_graph=True)
        grads.append(torch.cat([p.grad.flatten() for p in model.embedding.parameters()]))
    assert torch.allclose(grads[0], grads[1], atol=1e-4)
    rows = torch.tensor([0, 5, 10, 3])
    assert torch.equal(model.embedding.codes(src_points, rows), factored.codes[rows])
    with pytest.raises(ValueError, match="mean"):
        GeometricTransformer(dataclasses.replace(config, reduction="max")).embedding.codes(src_points)
