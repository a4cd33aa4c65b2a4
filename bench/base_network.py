"""Measures the base network on this machine: parameters, training step and inference times.

    OMP_NUM_THREADS=1 .venv/bin/python bench/base_network.py --config export/configs/base_cpu.json \
        --train data/synth/train --pairs data/benchmarks/synth-match/test [--checkpoint CKPT]

Prints medians over a few repetitions, one thread. Inference runs on test pairs
of the benchmark (3DMatch-size fragments: 2.5 cm input, the model voxelises
them to its own 5 cm grid itself), with the stage split (preprocess, network,
LGR) measured in one run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from amr.export.networks import TorchStepNetworks
from amr.export.nn.backbone import count_parameters
from amr.export.train.base import BaseTrainer
from amr.export.train.config import ExperimentConfig
from amr.geometry import LGRConfig, grid_subsample
from amr.io.pairsets import load_pair_set
from amr.runtime.chain import ChainConfig, encode_cloud, run_chain


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", required=True)
    parser.add_argument("--train", required=True)
    parser.add_argument("--pairs", required=True)
    parser.add_argument("--checkpoint")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = ExperimentConfig.load(args.config)
    trainer = BaseTrainer(config, load_pair_set(args.train), None, "/tmp/bench_base_network")
    if args.checkpoint:
        trainer.load(args.checkpoint)
    model = trainer.model
    model.eval()
    print(f"parameters: total {count_parameters(model):,}, backbone {count_parameters(model.backbone):,}, "
          f"transformer {count_parameters(model.transformer):,}")
    print(f"neighbour limits: {trainer.config.preprocess.neighbor_limits}")

    source = trainer.sample_source()
    data_times, step_times = [], []
    for i in range(args.repeats + 1):
        start = time.perf_counter()
        sample = source[1000 + i]
        data_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        trainer.train_step(sample)
        step_times.append(time.perf_counter() - start)
    print(f"training: sample preparation {statistics.median(data_times[1:]):.2f} s, "
          f"forward+backward+step {statistics.median(step_times[1:]):.2f} s per pair (median of {args.repeats})")

    pairs = load_pair_set(args.pairs).pairs[: args.repeats]
    networks = TorchStepNetworks(model)
    chain = ChainConfig(trainer.config.preprocess, LGRConfig())
    rows = []
    for pair in pairs:
        src, tgt = pair.load_source(), pair.load_target()
        n_src = len(grid_subsample(src, 0.025))
        start = time.perf_counter()
        src_encoded = encode_cloud(networks, src, trainer.config.preprocess)
        tgt_encoded = encode_cloud(networks, tgt, trainer.config.preprocess)
        encode_s = time.perf_counter() - start
        result = run_chain(networks, chain, src_encoded, tgt_encoded, schedule=())
        rows.append((n_src, time.perf_counter() - start, encode_s, result.timings["chain_s"],
                     len(src_encoded.points_c)))
    rows = np.array(rows)
    median = np.median(rows, axis=0)
    print(f"inference on {len(rows)} test pairs ({median[0]:.0f} points per cloud at 2.5 cm, "
          f"{median[4]:.0f} superpoints): total {median[1]:.2f} s = preprocess + backbone of both clouds "
          f"{median[2]:.2f} + head and LGR {median[3]:.2f} (medians)")


if __name__ == "__main__":
    main()
