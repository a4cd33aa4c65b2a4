"""Seeding: every scene owns a random stream derived from (split, seed, index).

The stream is `np.random.SeedSequence([SPLIT_CODES[split], seed, index])`.
Different splits have different first entropy words, so a train scene can
never be a val or test scene, whatever seeds the runs use; inside a split,
(seed, index) names the scene. Sub-streams (scene layout, walk, each
fragment's sensor noise) are spawned from it in a fixed order, so one scene
is reproduced exactly whether it is generated alone, in a worker process or
as part of a larger run.
"""

from __future__ import annotations

import numpy as np

SPLIT_CODES = {"train": 0x7A11, "val": 0x7A12, "test": 0x7A13}


def split_code(split: str) -> int:
    try:
        return SPLIT_CODES[split]
    except KeyError:
        raise ValueError(f"split must be one of {sorted(SPLIT_CODES)}, got {split!r}") from None


def scene_key(split: str, seed: int, index: int) -> tuple[int, int, int]:
    """The entropy (split code, seed, index) of a scene; unique per scene across splits."""
    if seed < 0 or index < 0:
        raise ValueError("seed and index must be non-negative")
    return (split_code(split), int(seed), int(index))


def scene_id(split: str, seed: int, index: int) -> str:
    """A readable, unique scene name, e.g. 'test-s3-0007'."""
    scene_key(split, seed, index)
    return f"{split}-s{seed}-{index:04d}"


def scene_streams(split: str, seed: int, index: int, n_fragments: int) -> dict:
    """Independent generators of one scene: 'layout', 'walk', 'windows', 'sensor' and 'fragments' (a list)."""
    root = np.random.SeedSequence(list(scene_key(split, seed, index)))
    layout, walk, windows, fragments, sensor = root.spawn(5)
    return {
        "layout": np.random.default_rng(layout),
        "sensor": np.random.default_rng(sensor),
        "walk": np.random.default_rng(walk),
        "windows": np.random.default_rng(windows),
        "fragments": [np.random.default_rng(s) for s in fragments.spawn(n_fragments)],
    }
