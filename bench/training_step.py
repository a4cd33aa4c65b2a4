"""Where a base training step goes, side by side in one process: the factored structure embedding
against the materialised one, and how far Sinkhorn has converged after n iterations.

    OMP_NUM_THREADS=1 .venv/bin/python bench/training_step.py --config export/configs/base_cpu.json \\
        --train data/synth/train --checkpoint export/checkpoints/base/latest.pt [--samples 6]

Prints the median train-step time with each embedding form (factored, materialised, factored
again, so drift in machine load shows), then the largest and mean difference of the fine
assignment probabilities after n Sinkhorn iterations against 100, on one training sample.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from amr.export.nn.matching import LearnableLogOptimalTransport, patch_match_scores
from amr.export.nn.model import CloudTensors, gather_patches
from amr.export.nn.transformer import GeometricTransformer
from amr.export.train.base import BaseTrainer
from amr.export.train.config import ExperimentConfig
from amr.io.pairsets import load_pair_set


def step_times(trainer: BaseTrainer, samples) -> float:
    times = []
    for sample in samples:
        start = time.perf_counter()
        trainer.train_step(sample)
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])  # the first step pays one-off allocations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True)
    parser.add_argument("--train", required=True)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--samples", type=int, default=6)
    args = parser.parse_args()
    torch.set_num_threads(1)
    trainer = BaseTrainer(ExperimentConfig.load(args.config), load_pair_set(args.train), None, "/tmp/bench_training_step")
    trainer.load(args.checkpoint)
    source = trainer.sample_source()
    samples = [source[3000 + i] for i in range(args.samples)]
    print("superpoints per source cloud:", [len(s.src.points_c) for s in samples])

    factored = GeometricTransformer.compute_embedding
    first = step_times(trainer, samples)
    GeometricTransformer.compute_embedding = lambda self, points, codes=None: self.embedding(points)
    materialised = step_times(trainer, samples)
    GeometricTransformer.compute_embedding = factored
    again = step_times(trainer, samples)
    print(f"train step (median): factored {first:.2f} s, materialised {materialised:.2f} s, "
          f"factored again {again:.2f} s")

    model = trainer.model.eval()
    sample = samples[0]
    with torch.no_grad():
        src, tgt = CloudTensors.from_prepared(sample.src), CloudTensors.from_prepared(sample.tgt)
        output = model(src, tgt)
        m = output.matching
        _, src_feats, src_masks = gather_patches(src, model.encode(src)[1], m.src_node_corr)
        _, tgt_feats, tgt_masks = gather_patches(tgt, model.encode(tgt)[1], m.tgt_node_corr)
        scores = patch_match_scores(src_feats, tgt_feats)
        valid = src_masks.unsqueeze(2) & tgt_masks.unsqueeze(1)

        def assignment(iterations: int) -> torch.Tensor:
            transport = LearnableLogOptimalTransport(iterations)
            transport.alpha.data = model.optimal_transport.alpha.data
            return transport(scores, src_masks, tgt_masks).exp()[:, :-1, :-1][valid]

        reference = assignment(100)
        print(f"Sinkhorn, against 100 iterations (mean probability {float(reference.mean()):.3g}):")
        for iterations in (5, 10, 20, 30, 50):
            difference = (assignment(iterations) - reference).abs()
            print(f"  {iterations:>3} iterations: max {float(difference.max()):.2g}, mean {float(difference.mean()):.2g}")


if __name__ == "__main__":
    main()
