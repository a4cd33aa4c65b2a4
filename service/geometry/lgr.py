"""Local-to-global registration (GeoTransformer's LGR) from patch correspondences, in numpy.

Each patch pair proposes a transform from its own fine correspondences; the
hypothesis with the most inliers over all correspondences wins and is then
refined by re-solving on its inliers. On request the runners-up are kept too:
the next best hypotheses, refined the same way, that differ from the winner and
from each other (at low overlap the right pose is often the second or third
distinct one, behind a symmetric wall or corner).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kabsch import weighted_kabsch_batch
from .transforms import apply, rotation_error_deg


@dataclass(frozen=True)
class LGRConfig:
    """Defaults follow GeoTransformer's 3DMatch model (units: metres at a 2.5 cm voxel).

    acceptance_radius: a correspondence is an inlier within this distance.
    min_correspondences: a patch pair needs this many to propose a hypothesis.
    num_refinement_steps: re-weighted re-solves after the best hypothesis.
    mutual_top_k / score_threshold: fine correspondence extraction from the
        per-patch score matrices.
    """

    acceptance_radius: float = 0.1
    min_correspondences: int = 3
    num_refinement_steps: int = 5
    mutual_top_k: int = 3
    score_threshold: float = 0.05


@dataclass(frozen=True)
class Correspondences:
    """C fine correspondences grouped by patch pair.

    src_points, tgt_points: (C, 3); scores: (C,) >= 0; patch_ids: (C,) int64
    index of the patch pair each came from.
    """

    src_points: np.ndarray
    tgt_points: np.ndarray
    scores: np.ndarray
    patch_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


# Runners-up count as distinct from the winner and from each other beyond either bound (model
# units: metres at the 2.5 cm reference voxel): closer ones refine to the same pose.
ALTERNATIVE_MIN_ROTATION_DEG = 10.0
ALTERNATIVE_MIN_TRANSLATION = 0.5
# Hypotheses examined (by raw inlier count) when looking for runners-up.
ALTERNATIVE_SEARCH_LIMIT = 64
# A hypothesis that shares more than this share of its inliers with a kept pose is that pose
# again (refining re-solves on those inliers) and is passed over without refining.
ALTERNATIVE_MAX_SHARED = 0.5


@dataclass(frozen=True)
class Alternative:
    """A runner-up hypothesis: transform (4, 4) refined, with its inliers over all correspondences."""

    transform: np.ndarray
    num_inliers: int
    inlier_ratio: float


@dataclass(frozen=True)
class LGRResult:
    """transform: (4, 4) source into target; num_inliers / inlier_ratio over all
    correspondences under it; num_hypotheses tried; alternatives: the distinct runners-up
    asked for, best first (fewer when the hypotheses hold fewer distinct poses)."""

    transform: np.ndarray
    num_inliers: int
    inlier_ratio: float
    num_hypotheses: int
    alternatives: tuple[Alternative, ...] = ()


def extract_patch_correspondences(
    score_matrices: np.ndarray,
    src_patch_points: np.ndarray,
    tgt_patch_points: np.ndarray,
    src_patch_masks: np.ndarray,
    tgt_patch_masks: np.ndarray,
    config: LGRConfig = LGRConfig(),
) -> Correspondences:
    """Mutual top-k fine correspondences inside each of P matched patch pairs.

    Args:
        score_matrices: (P, K_s, K_t) matching probabilities (Sinkhorn output,
            dustbins removed) between the points of the source and target patch.
        src_patch_points: (P, K_s, 3) source patch points.
        tgt_patch_points: (P, K_t, 3) target patch points.
        src_patch_masks / tgt_patch_masks: (P, K_s) / (P, K_t) bool, real points.

    A pair (i, j) is kept when j is among the top-k of row i, i is among the
    top-k of column j, its score exceeds the threshold and both points are real.
    """
    scores = np.where(src_patch_masks[:, :, None] & tgt_patch_masks[:, None, :], score_matrices, 0.0)
    k_row = min(config.mutual_top_k, scores.shape[2])
    k_col = min(config.mutual_top_k, scores.shape[1])
    row_kth = -np.partition(-scores, k_row - 1, axis=2)[:, :, k_row - 1 : k_row]
    col_kth = -np.partition(-scores, k_col - 1, axis=1)[:, k_col - 1 : k_col, :]
    selected = (scores >= row_kth) & (scores >= col_kth) & (scores > config.score_threshold)
    patch_ids, src_rows, tgt_cols = np.nonzero(selected)
    return Correspondences(
        src_points=src_patch_points[patch_ids, src_rows],
        tgt_points=tgt_patch_points[patch_ids, tgt_cols],
        scores=scores[patch_ids, src_rows, tgt_cols],
        patch_ids=patch_ids.astype(np.int64),
    )


def _group_by_patch(correspondences: Correspondences, min_count: int):
    """Pads each patch pair's correspondences into (H, L, 3) arrays with (H, L) weights."""
    patch_ids = correspondences.patch_ids
    unique_ids, inverse, counts = np.unique(patch_ids, return_inverse=True, return_counts=True)
    valid = counts >= min_count
    if not np.any(valid):
        return None
    order = np.argsort(inverse, kind="stable")
    sorted_groups = inverse[order]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ranks = np.arange(len(order)) - starts[sorted_groups]
    width = int(counts.max())
    src = np.zeros((len(unique_ids), width, 3))
    tgt = np.zeros((len(unique_ids), width, 3))
    weights = np.zeros((len(unique_ids), width))
    src[sorted_groups, ranks] = correspondences.src_points[order]
    tgt[sorted_groups, ranks] = correspondences.tgt_points[order]
    weights[sorted_groups, ranks] = correspondences.scores[order]
    return src[valid], tgt[valid], weights[valid]


class ResidualTest:
    """Which correspondences (C, 3) -> (C, 3) rigid transforms map within a radius.

    |R p + t - q|^2 = |p|^2 + |q|^2 + |t|^2 + 2 (R^T t) . p - 2 t . q - 2 vec(R) . vec(q p^T) for a
    rotation R: one (H, 16) @ (16, C) product in float64 instead of moving every point under
    every hypothesis ((H, C, 3) arrays: 6-8x the time). The correspondences' side, (16, C) and
    |p|^2 + |q|^2, is made once and serves every hypothesis an LGR tests. The expansion is off by
    about 1e-14 in squared model units (|p|^2 ~ 25 at most), far below radius^2."""

    def __init__(self, src_points: np.ndarray, tgt_points: np.ndarray) -> None:
        src, tgt = np.asarray(src_points, dtype=np.float64), np.asarray(tgt_points, dtype=np.float64)
        self.right = np.empty((16, len(src)))
        self.right[:9] = -2.0 * (tgt[:, :, None] * src[:, None, :]).reshape(-1, 9).T
        self.right[9:12] = 2.0 * src.T
        self.right[12:15] = -2.0 * tgt.T
        self.right[15] = 1.0
        self.norms = np.einsum("ci,ci->c", src, src) + np.einsum("ci,ci->c", tgt, tgt)

    def masks(self, transforms: np.ndarray, radius: float) -> np.ndarray:
        """(H, C) bool for transforms (H, 4, 4)."""
        rotations, translations = transforms[:, :3, :3], transforms[:, :3, 3]
        left = np.empty((len(transforms), 16))
        left[:, :9] = rotations.reshape(-1, 9)
        left[:, 9:12] = np.einsum("hji,hj->hi", rotations, translations)
        left[:, 12:15] = translations
        left[:, 15] = np.einsum("hi,hi->h", translations, translations)
        squared = left @ self.right
        squared += self.norms
        return squared < radius * radius


def inlier_masks(
    transforms: np.ndarray, src_points: np.ndarray, tgt_points: np.ndarray, radius: float
) -> np.ndarray:
    """(H, C) bool: which correspondences (C, 3) -> (C, 3) each of the rigid transforms (H, 4, 4)
    maps within radius (see ResidualTest)."""
    return ResidualTest(src_points, tgt_points).masks(transforms, radius)


def count_inliers(
    transforms: np.ndarray, src_points: np.ndarray, tgt_points: np.ndarray, radius: float
) -> np.ndarray:
    """Inlier counts (H,) of transforms (H, 4, 4) over correspondences (C, 3) -> (C, 3)."""
    return inlier_masks(transforms, src_points, tgt_points, radius).sum(axis=1)


def refine_transform(
    transform: np.ndarray, correspondences: Correspondences, config: LGRConfig
) -> np.ndarray:
    """Re-solves weighted Kabsch on the inliers of `transform` (4, 4), num_refinement_steps times."""
    for _ in range(config.num_refinement_steps):
        residuals = np.linalg.norm(
            apply(transform, correspondences.src_points) - correspondences.tgt_points, axis=1
        )
        inliers = residuals < config.acceptance_radius
        if inliers.sum() < 3:
            break
        transform = weighted_kabsch_batch(
            correspondences.src_points[None],
            correspondences.tgt_points[None],
            (correspondences.scores * inliers)[None],
        )[0]
    return transform


def _distinct(transform: np.ndarray, kept: list[np.ndarray]) -> bool:
    return all(float(rotation_error_deg(transform[:3, :3], other[:3, :3])) > ALTERNATIVE_MIN_ROTATION_DEG
               or float(np.linalg.norm(transform[:3, 3] - other[:3, 3])) > ALTERNATIVE_MIN_TRANSLATION
               for other in kept)


def _alternatives(hypotheses: np.ndarray, inlier_counts: np.ndarray, best: np.ndarray, best_mask: np.ndarray,
                  correspondences: Correspondences, config: LGRConfig, count: int, test: ResidualTest
                  ) -> tuple[Alternative, ...]:
    """Up to `count` runners-up: hypotheses in order of raw inliers, each refined, kept when
    distinct from the refined winner `best` (inliers `best_mask`) and from those kept before it.
    A hypothesis whose inliers are mostly a kept pose's is passed over unrefined: on a
    well-matched pair most hypotheses are the winner's, and refining each of them cost 3-7x the
    LGR itself."""
    radius = config.acceptance_radius
    order = np.argsort(-inlier_counts, kind="stable")[1:ALTERNATIVE_SEARCH_LIMIT]
    masks = test.masks(hypotheses[order], radius)
    kept, kept_masks, out = [best], [best_mask], []
    for index, mask in zip(order, masks, strict=True):
        if len(out) == count:
            break
        inliers = int(mask.sum())
        if inliers == 0 or any((mask & other).sum() > ALTERNATIVE_MAX_SHARED * inliers for other in kept_masks):
            continue
        refined = refine_transform(hypotheses[int(index)], correspondences, config)
        if _distinct(refined, kept):
            refined_mask = test.masks(refined[None], radius)[0]
            kept.append(refined)
            kept_masks.append(refined_mask)
            num_inliers = int(refined_mask.sum())
            out.append(Alternative(refined, num_inliers, num_inliers / max(len(correspondences), 1)))
    return tuple(out)


def local_to_global_registration(
    correspondences: Correspondences, config: LGRConfig = LGRConfig(), chunk_size: int = 64,
    alternatives: int = 0,
) -> LGRResult | None:
    """Best transform from patch-wise hypotheses, refined; None when no patch pair has enough matches.

    chunk_size bounds the (hypotheses x correspondences) residual matrix in memory;
    alternatives: how many distinct runners-up to keep as well (0: none, the winner's cost alone).
    """
    grouped = _group_by_patch(correspondences, config.min_correspondences)
    if grouped is None:
        return None
    hypotheses = weighted_kabsch_batch(*grouped)
    test = ResidualTest(correspondences.src_points, correspondences.tgt_points)
    inlier_counts = np.concatenate(
        [
            test.masks(hypotheses[i : i + chunk_size], config.acceptance_radius).sum(axis=1)
            for i in range(0, len(hypotheses), chunk_size)
        ]
    )
    best = hypotheses[int(np.argmax(inlier_counts))]
    refined = refine_transform(best, correspondences, config)
    refined_mask = test.masks(refined[None], config.acceptance_radius)[0]
    num_inliers = int(refined_mask.sum())
    runners_up = (_alternatives(hypotheses, inlier_counts, refined, refined_mask, correspondences, config,
                                alternatives, test) if alternatives > 0 else ())
    return LGRResult(refined, num_inliers, num_inliers / max(len(correspondences), 1), len(hypotheses),
                     runners_up)
