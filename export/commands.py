"""`amr` subcommands of the training side, registered through the `amr.commands` entry points.

Each adder imports only argparse-level code; the heavy work is imported when
the subcommand runs, so `amr --help` stays fast and torch-free.
"""

from __future__ import annotations


def add_synth_command(subparsers) -> None:
    from .data.synth.cli import add_synth_arguments, run_synth

    parser = subparsers.add_parser("synth", help="generate synthetic indoor scan pairs and benchmarks")
    add_synth_arguments(parser)
    parser.set_defaults(func=run_synth)


def add_train_command(subparsers) -> None:
    from pathlib import Path

    parser = subparsers.add_parser("train", help="train the networks (torch)")
    kinds = parser.add_subparsers(dest="kind", required=True)
    base = kinds.add_parser("base", help="train the base registration network")
    base.add_argument("--config", type=Path, required=True, help="experiment JSON (export/configs/)")
    base.add_argument("--data", type=Path, required=True, help="training pair set (amr synth --split train)")
    base.add_argument("--val", type=Path, help="validation pair set, for validation RR in the log")
    base.add_argument("--out", type=Path, required=True, help="run folder: latest.pt and log.jsonl")
    base.add_argument("--resume", type=Path, help="checkpoint to resume from (exactly)")
    base.add_argument("--iterations", type=int, help="override the configured total iterations")
    base.add_argument("--optim", action="append", metavar="KEY=VALUE",
                      help="change an optim setting (on resume: from here on), e.g. learning_rate=1e-3")
    base.add_argument("--max-hours", type=float, help="stop (with a checkpoint) after this much wall time")

    def run(args):
        from .train.base import run_train_base

        return run_train_base(args)

    base.set_defaults(func=run)
