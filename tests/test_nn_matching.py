"""Matching heads (superpoint top-k, Sinkhorn in log and scaling domains) and the training losses (export/nn)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from amr.export.nn.config import LossConfig  # noqa: E402
from amr.export.nn.losses import (  # noqa: E402
    OverlapAwareCircleLoss,
    PointMatchingLoss,
    fine_matching_labels,
)
from amr.export.nn.matching import (  # noqa: E402
    LearnableLogOptimalTransport,
    SuperPointMatching,
    pairwise_sq_distance,
    patch_match_scores,
)

torch.set_num_threads(1)


def normalized(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1)


# ----------------------------------------------------------------------------- distances


def test_pairwise_sq_distance_matches_brute_force():
    generator = torch.Generator().manual_seed(0)
    x, y = torch.randn(7, 5, generator=generator), torch.randn(9, 5, generator=generator)
    brute = ((x[:, None] - y[None]) ** 2).sum(-1)
    assert torch.allclose(pairwise_sq_distance(x, y), brute, atol=1e-5)
    xn, yn = normalized(x), normalized(y)
    assert torch.allclose(
        pairwise_sq_distance(xn, yn, normalized=True),
        ((xn[:, None] - yn[None]) ** 2).sum(-1),
        atol=1e-5,
    )
    assert (pairwise_sq_distance(x, x) >= 0).all()
    batched = pairwise_sq_distance(x.expand(2, 7, 5), y.expand(2, 9, 5))
    assert batched.shape == (2, 7, 9) and torch.allclose(batched[1], brute, atol=1e-5)


# ----------------------------------------------------------------------------- coarse matching


def test_superpoint_matching_finds_constructed_pairs():
    generator = torch.Generator().manual_seed(1)
    tgt = normalized(torch.randn(12, 32, generator=generator))
    pairs = torch.tensor([[0, 5], [3, 1], [4, 9], [7, 0], [8, 11]])
    src = normalized(torch.randn(10, 32, generator=generator))
    src[pairs[:, 0]] = tgt[pairs[:, 1]]  # identical features for the known pairs
    for dual in (True, False):
        matching = SuperPointMatching(num_correspondences=5, dual_normalization=dual)
        src_idx, tgt_idx, scores = matching(src, tgt)
        assert scores.shape == (5,) and torch.all(scores[:-1] >= scores[1:])
        found = {(int(i), int(j)) for i, j in zip(src_idx, tgt_idx, strict=True)}
        assert found == {tuple(p) for p in pairs.tolist()}


def test_superpoint_matching_masks_and_pads_k():
    generator = torch.Generator().manual_seed(2)
    src = normalized(torch.randn(3, 8, generator=generator))
    tgt = src.clone()
    src_masks = torch.tensor([True, False, True])
    matching = SuperPointMatching(num_correspondences=256)
    src_idx, tgt_idx, scores = matching(src, tgt, src_masks, torch.ones(3, dtype=torch.bool))
    assert scores.shape == (256,)  # fixed k: the 247 entries past N * M are padding
    assert torch.all(scores[:6] > 0) and torch.all(scores[6:] == 0)  # 2 valid x 3 nodes score
    assert torch.all(src_idx < 3) and torch.all(tgt_idx < 3)  # padding points at a real pair
    assert torch.all(scores[src_idx == 1] == 0)  # masked node scores 0
    assert {(int(i), int(j)) for i, j in zip(src_idx[:2], tgt_idx[:2], strict=True)} == {
        (0, 0),
        (2, 2),
    }


# ----------------------------------------------------------------------------- Sinkhorn


def padded_problem(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    scores = torch.randn(3, 6, 5, generator=generator) * 3.0
    src_masks = torch.ones(3, 6, dtype=torch.bool)
    tgt_masks = torch.ones(3, 5, dtype=torch.bool)
    src_masks[1, 4:] = False
    tgt_masks[1, 3:] = False
    src_masks[2, 1:] = False  # a single valid source point
    return scores, src_masks, tgt_masks


def test_sinkhorn_marginals_and_padding():
    scores, src_masks, tgt_masks = padded_problem()
    ot = LearnableLogOptimalTransport(num_iterations=200)
    with torch.no_grad():
        log_assignment = ot(scores, src_masks, tgt_masks)
    assert log_assignment.shape == (3, 7, 6)
    assignment = log_assignment.exp()
    num_src, num_tgt = src_masks.sum(1).float(), tgt_masks.sum(1).float()
    row_sums, col_sums = assignment.sum(2), assignment.sum(1)
    for b in range(3):
        assert torch.allclose(
            row_sums[b, :-1][src_masks[b]], torch.ones(int(num_src[b])), atol=1e-4
        )
        assert torch.allclose(
            col_sums[b, :-1][tgt_masks[b]], torch.ones(int(num_tgt[b])), atol=1e-4
        )
        assert torch.allclose(row_sums[b, -1], num_tgt[b], atol=1e-3)
        assert torch.allclose(col_sums[b, -1], num_src[b], atol=1e-3)
        assert torch.all(assignment[b, :-1][~src_masks[b]] < 1e-12)
        assert torch.all(assignment[b, :, :-1][:, ~tgt_masks[b]] < 1e-12)
    assert torch.isfinite(log_assignment).all()


def test_sinkhorn_padding_does_not_disturb_valid_points():
    scores, src_masks, tgt_masks = padded_problem(1)
    ot = LearnableLogOptimalTransport(num_iterations=50)
    with torch.no_grad():
        ot.alpha.fill_(0.3)
        padded = ot(scores, src_masks, tgt_masks)[1]
        cropped = ot(scores[1:2, :4, :3])[0]
    rows = [0, 1, 2, 3, 6]
    cols = [0, 1, 2, 5]
    assert torch.allclose(padded[rows][:, cols], cropped, atol=1e-5)


def test_sinkhorn_gradients_are_finite_with_padding():
    scores, src_masks, tgt_masks = padded_problem(2)
    scores.requires_grad_(True)
    ot = LearnableLogOptimalTransport(num_iterations=20)
    log_assignment = ot(scores, src_masks, tgt_masks)
    labels = torch.zeros_like(log_assignment, dtype=torch.bool)
    labels[0, 0, 0] = labels[1, 2, 1] = labels[2, 0, 5] = True
    PointMatchingLoss()(log_assignment, labels).backward()
    assert torch.isfinite(scores.grad).all() and torch.isfinite(ot.alpha.grad)


@pytest.mark.parametrize("scale", [1.0, 8.0])
def test_scaling_sinkhorn_of_the_export_equals_the_log_domain_loop(monkeypatch, scale):
    """The exported graph runs Sinkhorn in the scaling domain; its log assignment must be the
    log-domain one, padded entries included, over score spans up to about 50."""
    import amr.export.nn.matching as matching

    scores, src_masks, tgt_masks = padded_problem(4)
    scores = scores * scale
    ot = LearnableLogOptimalTransport(num_iterations=20)
    with torch.no_grad():
        ot.alpha.fill_(0.9)
        expected = ot(scores, src_masks, tgt_masks)
        monkeypatch.setattr(matching, "is_exporting", lambda: True)
        scaled = ot(scores, src_masks, tgt_masks)
    valid = expected > -1e11
    assert valid.sum() > 0 and torch.equal(valid, scaled > -1e11)
    assert torch.allclose(scaled[valid], expected[valid], atol=1e-4)
    assert torch.isfinite(scaled).all()


def test_patch_match_scores():
    generator = torch.Generator().manual_seed(3)
    src, tgt = (
        torch.randn(2, 4, 16, generator=generator),
        torch.randn(2, 5, 16, generator=generator),
    )
    scores = patch_match_scores(src, tgt)
    assert scores.shape == (2, 4, 5)
    assert torch.allclose(scores[1, 2, 3], (src[1, 2] * tgt[1, 3]).sum() / 4.0)


def test_sinkhorn_exports_to_onnx(tmp_path):
    pytest.importorskip("onnx")
    ot = LearnableLogOptimalTransport(num_iterations=100)
    with torch.no_grad():
        ot.alpha.fill_(0.7)
    path = tmp_path / "sinkhorn.onnx"
    scores, src_masks, tgt_masks = padded_problem()
    names = ["scores", "src_masks", "tgt_masks"]
    axes = {"scores": {0: "B", 1: "Ks", 2: "Kt"}, "src_masks": {0: "B", 1: "Ks"}}
    axes |= {"tgt_masks": {0: "B", 1: "Kt"}, "log_assignment": {0: "B", 1: "Ks1", 2: "Kt1"}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            ot,
            (scores, src_masks, tgt_masks),
            str(path),
            dynamo=False,
            input_names=names,
            output_names=["log_assignment"],
            dynamic_axes=axes,
            opset_version=17,
        )
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    generator = torch.Generator().manual_seed(9)
    scores = torch.randn(4, 9, 7, generator=generator)
    src_masks = torch.rand(4, 9, generator=generator) > 0.3
    tgt_masks = torch.rand(4, 7, generator=generator) > 0.3
    src_masks[:, 0] = tgt_masks[:, 0] = True
    with torch.no_grad():
        expected = ot(scores, src_masks, tgt_masks)
    (out,) = session.run(
        None,
        {"scores": scores.numpy(), "src_masks": src_masks.numpy(), "tgt_masks": tgt_masks.numpy()},
    )
    valid = (
        torch.cat([src_masks, torch.ones(4, 1, dtype=torch.bool)], 1)[:, :, None]
        & torch.cat([tgt_masks, torch.ones(4, 1, dtype=torch.bool)], 1)[:, None, :]
    )
    assert out.shape == tuple(expected.shape)
    assert np.abs(out - expected.numpy())[valid.numpy()].max() < 1e-4
    assert np.all(out[~valid.numpy()] < -1e11)  # padded entries stay ~ -inf


# ----------------------------------------------------------------------------- circle loss


def circle_problem(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    src = torch.randn(12, 16, generator=generator)
    tgt = torch.randn(10, 16, generator=generator)
    indices = torch.tensor([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4], [5, 5], [5, 6], [6, 7]])
    overlaps = torch.tensor([0.9, 0.6, 0.5, 0.3, 0.05, 0.8, 0.2, 0.4])
    return src, tgt, indices, overlaps


def reference_circle_loss(src, tgt, indices, overlaps, config):
    """Row/column loops in float64, straight from the definition."""
    src, tgt = normalized(src).double(), normalized(tgt).double()
    dists = torch.cdist(src, tgt)
    overlap = torch.zeros_like(dists)
    overlap[indices[:, 0], indices[:, 1]] = overlaps.double()

    def one_side(d, o):
        losses = []
        for row, row_overlap in zip(d, o, strict=True):
            pos, neg = row_overlap > config.positive_overlap, row_overlap == 0
            if not pos.any() or not neg.any():
                continue
            wp = torch.relu(row[pos] - config.positive_optimal) * row_overlap[pos].sqrt()
            wn = torch.relu(config.negative_optimal - row[neg])
            lp = torch.logsumexp(config.log_scale * (row[pos] - config.positive_margin) * wp, 0)
            ln = torch.logsumexp(config.log_scale * (config.negative_margin - row[neg]) * wn, 0)
            losses.append(torch.nn.functional.softplus(lp + ln) / config.log_scale)
        return torch.stack(losses).mean()

    return (one_side(dists, overlap) + one_side(dists.T, overlap.T)) / 2


def test_circle_loss_matches_reference():
    config = LossConfig()
    src, tgt, indices, overlaps = circle_problem()
    loss = OverlapAwareCircleLoss(config)(normalized(src), normalized(tgt), indices, overlaps)
    assert torch.allclose(
        loss.double(), reference_circle_loss(src, tgt, indices, overlaps, config), atol=1e-5
    )


def test_circle_loss_decreases_when_positives_move_together():
    src, tgt, indices, overlaps = circle_problem(1)
    src, tgt = src.clone().requires_grad_(True), tgt.clone().requires_grad_(True)
    criterion = OverlapAwareCircleLoss(LossConfig())
    positives = indices[overlaps > 0.1]

    def positive_distance():
        return (
            (normalized(src)[positives[:, 0]] - normalized(tgt)[positives[:, 1]]).norm(dim=1).mean()
        )

    optimizer = torch.optim.Adam([src, tgt], lr=0.05)
    start_loss, start_distance = None, float(positive_distance().detach())
    for _ in range(30):
        optimizer.zero_grad()
        loss = criterion(normalized(src), normalized(tgt), indices, overlaps)
        if start_loss is None:
            start_loss = float(loss.detach())
        loss.backward()
        optimizer.step()
    final = float(criterion(normalized(src), normalized(tgt), indices, overlaps).detach())
    assert final < 0.5 * start_loss
    assert float(positive_distance().detach()) < start_distance


def test_circle_loss_without_positives_is_zero_with_grad():
    src, tgt, _, _ = circle_problem(2)
    src.requires_grad_(True)
    criterion = OverlapAwareCircleLoss(LossConfig())
    for indices, overlaps in (
        (torch.zeros(0, 2, dtype=torch.long), torch.zeros(0)),
        (torch.tensor([[0, 0]]), torch.tensor([0.05])),  # below positive_overlap
    ):
        loss = criterion(normalized(src), normalized(tgt), indices, overlaps)
        assert float(loss.detach()) == 0.0 and loss.requires_grad
        loss.backward()
        assert torch.isfinite(src.grad).all()


# ----------------------------------------------------------------------------- point matching


def test_fine_matching_labels_on_constructed_case():
    angle = 0.3
    rotation = torch.tensor(
        [
            [np.cos(angle), -np.sin(angle), 0.0],
            [np.sin(angle), np.cos(angle), 0.0],
            [0.0, 0.0, 1.0],
        ],
        dtype=torch.float32,
    )
    transform = torch.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = torch.tensor([0.5, -0.2, 0.1])
    src = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [5.0, 5, 5]]])  # (1, 4, 3)
    moved = src[0] @ rotation.T + transform[:3, 3]
    tgt = torch.stack(
        [
            moved[1] + torch.tensor([0.01, 0, 0]),  # t0 <- s1
            moved[0] + torch.tensor([0, 0.02, 0]),  # t1 <- s0 (nearest)
            moved[0] + torch.tensor([0, 0.04, 0]),  # t2: near s0 but not its nearest -> no label
            torch.tensor([9.0, 9, 9]),  # t3: far from everything -> dustbin row
            moved[2],  # t4: padded, although it sits on s2
        ]
    )[None]
    src_masks = torch.tensor([[True, True, True, False]])
    tgt_masks = torch.tensor([[True, True, True, True, False]])
    labels = fine_matching_labels(src, tgt, src_masks, tgt_masks, transform, positive_radius=0.05)
    expected = torch.zeros(1, 5, 6, dtype=torch.bool)
    expected[0, 0, 1] = True  # s0 -> t1
    expected[0, 1, 0] = True  # s1 -> t0
    expected[0, 2, 5] = True  # s2: only the padded t4 is near -> dustbin column
    expected[0, 4, 3] = True  # t3 unmatched -> dustbin row
    assert torch.equal(labels, expected)


def test_point_matching_loss_value_and_empty_labels():
    generator = torch.Generator().manual_seed(4)
    log_assignment = torch.randn(2, 4, 5, generator=generator).requires_grad_(True)
    labels = torch.zeros(2, 4, 5, dtype=torch.bool)
    labels[0, 1, 2] = labels[1, 3, 0] = labels[1, 0, 4] = True
    loss = PointMatchingLoss()(log_assignment, labels)
    expected = -(log_assignment[0, 1, 2] + log_assignment[1, 3, 0] + log_assignment[1, 0, 4]) / 3
    assert torch.allclose(loss, expected)
    assert torch.allclose(PointMatchingLoss()(log_assignment, labels.float()), expected)
    empty = PointMatchingLoss()(log_assignment, torch.zeros_like(labels))
    assert float(empty.detach()) == 0.0 and empty.requires_grad
    empty.backward()
    assert torch.isfinite(log_assignment.grad).all()
