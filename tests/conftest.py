import os
from pathlib import Path

import numpy as np
import pytest

# Keep the shared 2-core machine responsive and results repeatable.
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data" / "real"
# The project's real scans live beside the checkout (CI has them); a user's clone does not.
requires_shared = pytest.mark.skipif(
    not SHARED_DATA.is_dir(), reason=f"needs the project's real scans in {SHARED_DATA}, absent beside this clone")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def structured_cloud(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """A non-symmetric scene (N, 3) in metres: floor, two walls and a box, so registration is well posed."""
    parts = [
        np.c_[rng.uniform(0, 3, (n // 4, 2)), np.zeros(n // 4)],  # floor
        np.c_[rng.uniform(0, 3, n // 4), np.zeros(n // 4), rng.uniform(0, 2, n // 4)],  # wall y=0
        np.c_[np.zeros(n // 4), rng.uniform(0, 2, n // 4), rng.uniform(0, 2, n // 4)],  # wall x=0
    ]
    size = np.array([0.6, 0.4, 0.8])
    box = rng.uniform(0, 1, (n - 3 * (n // 4), 3)) * size
    face = rng.integers(0, 3, len(box))  # put each point on one of the box's faces
    box[np.arange(len(box)), face] = np.where(rng.random(len(box)) < 0.5, 0.0, size[face])
    parts.append(box + [1.5, 1.0, 0.0])
    return np.concatenate(parts)


def write_sliding_scans(folder: Path, seed: int, count: int) -> Path:
    """`count` overlapping crops of one 1.5 m room sliding along x, each moved by its own random
    pose, written as folder/scan_NN.npy: a small scan folder for batch and map tests."""
    from amr.geometry import apply, random_transform

    rng = np.random.default_rng(seed)
    scene = structured_cloud(rng, 12000) * 0.5
    for i in range(count):
        crop = scene[(scene[:, 0] >= 0.15 * i) & (scene[:, 0] < 0.15 * i + 0.9)]
        np.save(folder / f"scan_{i:02d}.npy", apply(random_transform(rng, 30, 0.3), crop))
    return folder


@pytest.fixture
def scene(rng) -> np.ndarray:
    """A structured scene (3000, 3) in metres."""
    return structured_cloud(rng)


@pytest.fixture(scope="session")
def shared_tiny_bundle(tmp_path_factory):
    """One real tiny bundle (tests/tiny.py) for every module that needs one; treat it as read-only."""
    from tiny import build_tiny_bundle

    return build_tiny_bundle(tmp_path_factory.mktemp("shared_bundle"))
