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
