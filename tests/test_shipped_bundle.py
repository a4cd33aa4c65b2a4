"""The shipped bundle (models/indoor) on real inputs: what a fresh checkout does with no training.

These run the real product model through the torch-free runtime, on the committed example
pairs: a real Stanford bunny pair and a synthetic indoor pair from the held-out test split.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.geometry import relative_rotation_error, relative_translation_error
from service.runtime.bundle import DEFAULT_BUNDLE, load_manifest
from service.runtime.runtime import RegistrationOptions, Runtime

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def runtime():
    return Runtime.load()


def load_example(name: str):
    folder = EXAMPLES / name
    return (np.load(folder / "source.npy"), np.load(folder / "target.npy"),
            np.loadtxt(folder / "T_target_source.txt"))


def test_the_default_bundle_is_the_shipped_one_and_verifies():
    manifest = load_manifest(DEFAULT_BUNDLE)
    assert manifest.name == "indoor" and manifest.default_steps >= 1
    assert set(manifest.files) >= {"backbone.onnx", "step_0.onnx", "MODEL_CARD.md"}


def test_shipped_bundle_registers_the_synthetic_room_pair(runtime):
    src, tgt, truth = load_example("synth_room")
    result = runtime.register(src, tgt)
    assert len(result.chain.steps) >= 2  # the base estimate and at least one AMR step
    assert relative_rotation_error(result.transform, truth) < 3.0
    assert relative_translation_error(result.transform, truth) < 0.1  # metres
    assert result.quality["inlier_ratio"] > 0.2 and result.quality["estimated_overlap"] > 0.3


def test_shipped_bundle_registers_the_real_bunny_pair_at_its_scale(runtime):
    src, tgt, truth = load_example("bunny")
    # The bunny is 0.15 m across: a 2 mm voxel maps it to a room-sized cloud in model units.
    result = runtime.register(src, tgt, RegistrationOptions(voxel_size=0.002))
    assert relative_rotation_error(result.transform, truth) < 5.0
    assert relative_translation_error(result.transform, truth) < 0.005  # metres: 5 mm on a 15 cm object
    refined = runtime.register(src, tgt, RegistrationOptions(voxel_size=0.002, refine="icp"))
    assert relative_rotation_error(refined.transform, truth) < 1.0
    assert relative_translation_error(refined.transform, truth) < 0.002
