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
    base.add_argument("--data", type=Path, nargs="+", required=True,
                      help="training pair set(s) (amr synth --split train); several are trained on as one")
    base.add_argument("--val", type=Path, help="validation pair set, for validation RR in the log")
    base.add_argument("--out", type=Path, required=True, help="run folder: latest.pt and log.jsonl")
    base.add_argument("--resume", type=Path, help="checkpoint to resume from (exactly)")
    base.add_argument("--init-from", type=Path,
                      help="start a new run (iteration 0, this --config) from another run's weights, e.g. "
                           "an outdoor model fine-tuned from the indoor base; the networks must be the same")
    base.add_argument("--iterations", type=int, help="override the configured total iterations")
    base.add_argument("--optim", action="append", metavar="KEY=VALUE",
                      help="change an optim setting (on resume: from here on), e.g. learning_rate=1e-3")
    base.add_argument("--model", action="append", metavar="SECTION.KEY=VALUE",
                      help="change a parameter-free model setting (matching.*, loss.*) from here on, "
                           "e.g. matching.sinkhorn_iterations=20")
    base.add_argument("--max-hours", type=float, help="stop (with a checkpoint) after this much wall time")

    def run(args):
        from .train.base import run_train_base

        return run_train_base(args)

    base.set_defaults(func=run)

    steps = kinds.add_parser("steps", help="train the AMR step models f_1..f_K over a frozen base model")
    steps.add_argument("--base", type=Path, required=True, help="base checkpoint (amr train base)")
    steps.add_argument("--data", type=Path, nargs="+", required=True,
                       help="training pair set(s); several are trained on as one")
    steps.add_argument("--val", type=Path, help="validation pair set")
    steps.add_argument("--out", type=Path, required=True, help="folder of step_1..step_K/ (or peal/) runs")
    steps.add_argument("--k", type=int, default=5, help="number of step models K (default 5)")
    steps.add_argument("--mode", choices=("amr", "peal"), default="amr",
                       help="amr: model k on accuracy group k; peal: one model on the prior itself")
    steps.add_argument("--degradation", choices=("slerp", "noise", "prior"), default="slerp",
                       help="how training priors are made (slerp is the method; the others are ablations)")
    steps.add_argument("--levels", choices=("groups", "fixed"), default="groups",
                       help="accuracy levels of model k: groups (the paper: uniform over group k) or "
                            "fixed (AMR's released code: one level per model, 0.006..0.81 of the way)")
    steps.add_argument("--one-way", default="self,cross",
                       help="one-way attention kinds: self,cross (AMR), self (PEAL), cross, or none")
    steps.add_argument("--no-step-conditioning", action="store_true", help="leave out the step embedding")
    steps.add_argument("--iterations", type=int, default=1000, help="iterations per step model")
    steps.add_argument("--max-pairs", type=int, help="train on the first N pairs only (pilots, tests)")
    steps.add_argument("--init-from", type=Path,
                       help="start every step head from this step-model checkpoint (a peal run's latest.pt, "
                            "usually over the same base; over another, e.g. the indoor heads for an outdoor base "
                            "fine-tuned from theirs, it is only the starting point) instead of the base head")
    steps.add_argument("--optim-config", type=Path, help="JSON of OptimConfig fields (else from the base run)")
    steps.add_argument("--optim", action="append", metavar="KEY=VALUE", help="change an optim setting")
    steps.add_argument("--cache", type=Path, default=Path("runs/cache"),
                       help="where encoded scans and base priors are kept (default runs/cache)")
    steps.add_argument("--max-hours", type=float, help="stop (with a checkpoint) after this much wall time")
    steps.add_argument("--models", type=int, nargs="+", metavar="K",
                       help="train only these step models (default all). Each model trains on its own levels "
                            "only, so processes given disjoint models can train one run side by side (start the "
                            "second once the first has cached the priors)")

    def run_steps(args):
        from .train.steps import run_train_steps

        return run_train_steps(args)

    steps.set_defaults(func=run_steps)


def add_export_command(subparsers) -> None:
    from pathlib import Path

    parser = subparsers.add_parser("export", help="export trained checkpoints to an ONNX model bundle")
    parser.add_argument("--base", type=Path, help="base checkpoint (amr train base); required unless --card-only")
    parser.add_argument("--steps", type=Path, help="folder of step models (amr train steps --out); none: K = 0")
    parser.add_argument("--card-only", action="store_true",
                        help="rewrite MODEL_CARD.md of the bundle at --out from --results (the graphs stay)")
    parser.add_argument("--mode", choices=("amr", "peal"), default="amr", help="which step models to export")
    parser.add_argument("--peal-steps", type=int, default=5, help="default steps of a peal bundle")
    parser.add_argument("--out", type=Path, required=True, help="bundle folder, e.g. models/indoor")
    parser.add_argument("--name", default="indoor", help="bundle name (default indoor)")
    parser.add_argument("--version", help="bundle version (default: the export date)")
    parser.add_argument("--domain", choices=("indoor", "outdoor"), default="indoor",
                        help="what the networks were trained on, for the model card (default indoor)")
    parser.add_argument("--level-clouds", action="store_true",
                        help="the networks were trained on upright scans (outdoor): the runtime turns a tilted "
                             "scan upright by its ground before they read it (Manifest.level_clouds)")
    parser.add_argument("--val", type=Path, help="pairs for the torch/onnxruntime parity checks")
    parser.add_argument("--parity-pairs", type=int, default=10, help="how many of them (default 10)")
    parser.add_argument("--results", type=Path, help="markdown of measured results for the model card")

    def run(args):
        from .bundle import export_bundle, rewrite_model_card

        if args.card_only:
            if not args.results:
                parser.error("--card-only needs --results")
            return rewrite_model_card(args.out, args.results)
        if not args.base:
            parser.error("--base is required")
        return export_bundle(args)

    parser.set_defaults(func=run)
