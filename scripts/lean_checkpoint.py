"""Writes a checkpoint without its optimizer state (Adam's moments: two thirds of a step model's
file), for committing: enough to re-export the bundle, and to train on from the weights
(`Trainer.load` then restarts the moments).

    python scripts/lean_checkpoint.py runs/s10/amr/step_1/latest.pt export/checkpoints/indoor-amr/step_1/latest.pt
"""

import sys
from pathlib import Path

import torch


def main(source: str, target: str) -> None:
    state = torch.load(source, map_location="cpu", weights_only=False)
    state.pop("optimizer", None)
    Path(target).parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, target)
    print(f"{target}: {Path(target).stat().st_size / 1e6:.1f} MB (from {Path(source).stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main(*sys.argv[1:3])
