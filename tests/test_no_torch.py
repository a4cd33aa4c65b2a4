"""The runtime must import and run with torch absent: check it in a fresh interpreter."""

import subprocess
import sys
import textwrap

from conftest import REPO_ROOT

PROBE = textwrap.dedent(
    """
    import importlib, pkgutil, sys

    class BlockTorch:
        # Makes any attempt to import torch fail loudly, installed or not.
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError("torch is blocked in this test")
            return None

    sys.meta_path.insert(0, BlockTorch())
    import amr
    for module in pkgutil.walk_packages(amr.__path__, "amr."):
        importlib.import_module(module.name)

    import numpy as np
    from amr.cli import main
    from amr.geometry import PyramidConfig, build_pyramid, grid_subsample, random_transform
    from amr.evaluation.methods import available_methods

    rng = np.random.default_rng(0)
    points = grid_subsample(rng.uniform(0, 1, (2000, 3)), 0.05)
    build_pyramid(points, PyramidConfig(0.05, 3, (20, 20, 20)))
    assert available_methods()
    assert main(["methods"]) == 0
    assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules), "torch got imported"
    print("NO_TORCH_OK")
    """
)


def test_service_imports_and_runs_without_torch():
    result = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "NO_TORCH_OK" in result.stdout
