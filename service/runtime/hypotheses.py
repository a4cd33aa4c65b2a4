"""Several priors, one chain each, chosen by verification.

Most failures at low overlap are gross: the base's prior lands on a symmetric wall or corner,
60-180 degrees off, and the steps refine it faithfully. The backbone is not rotation invariant,
so encoding the source again in a turned frame gives the base a genuinely different view of it.
The search:

1. runs today's chain (the caller's prior, or the base's) and verifies it; a result the
   calibration is confident in is returned at once, so easy pairs cost what they cost before;
2. otherwise encodes the source under each further rotation of a well-spread set (only the
   backbone runs again; the target is encoded once, the structure codes are shared), screens
   each with the base head alone and verifies its estimate, and, when asked, the base LGR's
   distinct runners-up in every frame too (the first chain's included: at low overlap the
   right pose is often the second or third distinct hypothesis, behind a symmetric wall); the
   calibration's screening model ranks them all (without one: by the base head's LGR inliers);
3. refines the best `refine_top` of them with the K-step chain, verifies each, and stops as soon
   as one is confidently right;
4. returns the candidate with the highest score (without a calibration: the most inliers).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from amr.errors import OptionsError
from amr.geometry.frames import transform_to_model_units
from amr.options import MAX_HYPOTHESES

from .chain import (
    ChainConfig,
    ChainResult,
    EncodedCloud,
    StepNetworks,
    rotate_encoded_cloud,
    run_chain,
)
from .verification import Calibration, encoded_free_space, last_network_step, verification_features


def _greedy_order(rotations: Rotation, start: Sequence[int] = ()) -> list[int]:
    """Indices of rotations in farthest-first order (each next one as far as possible, in
    geodesic angle, from all taken so far), beginning with `start` (or the identity)."""
    matrices = rotations.as_matrix()
    taken = list(start) or [int(np.argmin(rotations.magnitude()))]
    while len(taken) < len(matrices):
        gaps = np.full(len(matrices), np.inf)
        for index in taken:
            gaps = np.minimum(gaps, (Rotation.from_matrix(matrices[index]).inv() * rotations).magnitude())
        gaps[taken] = -1.0
        taken.append(int(np.argmax(gaps)))
    return taken


def rotation_hypotheses(count: int) -> np.ndarray:
    """(count, 3, 3) well-spread rotations, the identity first: the tetrahedral group (12) in
    farthest-first order, then the rest of the octahedral group (24). count in 1..24."""
    if not 1 <= count <= MAX_HYPOTHESES:
        raise OptionsError(f"hypotheses must be in 1..{MAX_HYPOTHESES}, got {count}")
    tetrahedral = Rotation.create_group("T").as_matrix()
    octahedral = Rotation.create_group("O").as_matrix()
    in_tetrahedral = [any(np.allclose(o, t, atol=1e-9) for t in tetrahedral) for o in octahedral]
    ordered_t = [tetrahedral[i] for i in _greedy_order(Rotation.from_matrix(tetrahedral))]
    rest = octahedral[~np.array(in_tetrahedral)]
    combined = Rotation.from_matrix(np.concatenate([ordered_t, rest]))
    order = _greedy_order(combined, start=list(range(len(ordered_t))))
    return combined.as_matrix()[order][:count]


@dataclass(frozen=True)
class Candidate:
    """One hypothesis. rotation_index: the source's frame turn (0: none); alternative: 0 for the
    base LGR's winner in that frame, k for its k-th distinct runner-up; screen_inliers,
    screen_transform, screen_features, screen_score: the base head's estimate in that frame and its
    verification (None for the first candidate, which is not screened); chain: the refined chain
    (None when screened only); features, score: its verification and the calibration's candidate
    score (P(right) by the verdict model), which the search picks by."""

    rotation_index: int
    screen_inliers: int | None
    screen_transform: np.ndarray | None
    chain: ChainResult | None
    features: dict[str, float] | None
    score: float | None
    screen_features: dict[str, float] | None = None
    screen_score: float | None = None
    alternative: int = 0

    @property
    def num_inliers(self) -> int:
        if self.chain is None:
            return int(self.screen_inliers or 0)
        return int(last_network_step(self.chain).num_inliers or 0)

    def to_dict(self) -> dict:
        return {
            "rotation_index": self.rotation_index, "alternative": self.alternative,
            "screen_inliers": self.screen_inliers,
            "refined": self.chain is not None, "num_inliers": self.num_inliers,
            "score": self.score, "features": self.features,
            "transform": None if self.chain is None else self.chain.transform.tolist(),
            # what the refined chain started from: its base step's estimate
            "prior_transform": None if self.chain is None else self.chain.steps[0].transform.tolist(),
            "screen_transform": None if self.screen_transform is None else self.screen_transform.tolist(),
            "screen_features": self.screen_features, "screen_score": self.screen_score,
        }


@dataclass(frozen=True)
class HypothesisSearch:
    """candidates in the order they were made; chosen: the index of the one returned."""

    candidates: tuple[Candidate, ...]
    chosen: int
    stopped_early: bool
    timings: dict[str, float]

    @property
    def best(self) -> Candidate:
        return self.candidates[self.chosen]

    def summary(self) -> dict:
        refined = sum(c.chain is not None for c in self.candidates)
        return {"tried": len(self.candidates), "refined": refined, "chosen": self.chosen,
                "chosen_rotation_index": self.best.rotation_index, "chosen_alternative": self.best.alternative,
                "stopped_after_first": self.stopped_early,
                "candidates": [c.to_dict() for c in self.candidates]}


def _verify(src: EncodedCloud, tgt: EncodedCloud, chain: ChainResult, config: ChainConfig,
            calibration: Calibration | None, unturned_src: EncodedCloud | None = None, workers: int = 1
            ) -> tuple[dict[str, float], float | None]:
    """A candidate's features and score. src is the encoding the chain ran on (perhaps turned);
    with unturned_src (the caller's encoding) and a calibration that reads them, the free-space
    checks are added, computed in the unturned frames where each cloud's sensor is known."""
    transform_model = transform_to_model_units(chain.transform, src.frame, tgt.frame)
    features = verification_features(src, tgt, transform_model, last_network_step(chain), config.anchor_radius,
                                     workers)
    if calibration is not None and unturned_src is not None and calibration.uses_free_space:
        features.update(encoded_free_space(unturned_src, tgt, transform_to_model_units(
            chain.transform, unturned_src.frame, tgt.frame)) or {})
    return features, None if calibration is None else calibration.candidate_score(features)


def _runner_up_chains(chain: ChainResult) -> list[ChainResult]:
    """A screened chain's base runners-up as chains of their own (the base step with the
    runner-up's transform and inliers), so that refining one resumes it like the winner."""
    base = chain.steps[0]
    return [ChainResult(transform, (dataclasses.replace(base, transform=transform, num_inliers=inliers,
                                                        inlier_ratio=ratio, alternatives=()),),
                        float("nan"), False, {})  # the overlap of a prior is never read
            for transform, inliers, ratio in base.alternatives]


def _rank_key(candidate: Candidate) -> tuple[float, int]:
    score = -1.0 if candidate.score is None else candidate.score
    return score, candidate.num_inliers


def search_hypotheses(
    networks: StepNetworks,
    config: ChainConfig,
    src: EncodedCloud,
    tgt: EncodedCloud,
    schedule: Sequence[int],
    prior: str | np.ndarray,
    hypotheses: int,
    refine_top: int,
    calibration: Calibration | None,
    fine_stage: int,
    exhaustive: bool = False,
    alternatives: int = 0,
) -> HypothesisSearch:
    """See the module docstring. hypotheses: rotations tried, the unturned frame included (1:
    today's single chain); refine_top: screened priors refined with the chain; exhaustive:
    never stop early and refine every screened prior (for measuring the oracle); alternatives:
    distinct base-LGR runners-up screened beside each frame's winner (0: the winners alone)."""
    timings: dict[str, float] = {}
    start = time.perf_counter()
    workers = int(getattr(networks, "threads", 1))  # the networks' threads also run the verification
    alternatives = alternatives if hypotheses > 1 else 0
    first_chain = run_chain(networks, config, src, tgt, schedule, prior, alternatives=alternatives)
    features, score = _verify(src, tgt, first_chain, config, calibration, src, workers)
    candidates = [Candidate(0, None, None, first_chain, features, score)]
    timings["first_s"] = time.perf_counter() - start

    accept = None if (calibration is None or exhaustive) else calibration.accept_threshold
    if hypotheses <= 1 or (accept is not None and score >= accept):
        return HypothesisSearch(tuple(candidates), 0, hypotheses > 1, timings)

    start = time.perf_counter()
    screened = []

    def screen(index: int, alternative: int, turned: EncodedCloud, base_chain: ChainResult) -> None:
        screen_features, _ = _verify(turned, tgt, base_chain, config, calibration, src, workers)
        inliers = int(base_chain.steps[0].num_inliers or 0)
        screen_score = None if calibration is None else calibration.screen_score(screen_features)
        screen_score = float(inliers) if screen_score is None else screen_score
        screened.append((screen_score, index, alternative, turned, base_chain, screen_features))

    if first_chain.steps[0].model == 0:  # the first chain's own prior came from the base head
        for rank, runner_up in enumerate(_runner_up_chains(first_chain), start=1):
            screen(0, rank, src, runner_up)
    for index, rotation in enumerate(rotation_hypotheses(hypotheses)[1:], start=1):
        turned = rotate_encoded_cloud(networks, src, rotation, fine_stage)
        base_chain = run_chain(networks, config, turned, tgt, (), "base", alternatives=alternatives)
        for rank, chain in enumerate([base_chain, *_runner_up_chains(base_chain)]):
            screen(index, rank, turned, chain)
    screened.sort(key=lambda item: (-item[0], item[1], item[2]))
    timings["screen_s"] = time.perf_counter() - start

    start = time.perf_counter()
    stopped = False
    for rank, (screen_score, index, alternative, turned, base_chain, screen_features) in enumerate(screened):
        screen_inliers = int(base_chain.steps[0].num_inliers or 0)
        if rank >= (len(screened) if exhaustive else refine_top) or stopped:
            candidates.append(Candidate(index, screen_inliers, base_chain.transform, None, None, None,
                                        screen_features, screen_score, alternative))
            continue
        chain = run_chain(networks, config, turned, tgt, schedule, resume=base_chain)
        features, score = _verify(turned, tgt, chain, config, calibration, src, workers)
        candidates.append(Candidate(index, screen_inliers, base_chain.transform, chain, features, score,
                                    screen_features, screen_score, alternative))
        stopped = accept is not None and score >= accept
    timings["refine_s"] = time.perf_counter() - start

    refined = [i for i, c in enumerate(candidates) if c.chain is not None]
    chosen = max(refined, key=lambda i: _rank_key(candidates[i]))
    return HypothesisSearch(tuple(candidates), chosen, False, timings)
