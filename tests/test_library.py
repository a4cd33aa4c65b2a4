"""The Python API: `amr.register` on arrays and files, models by folder or by name, typed errors."""

import numpy as np
import pytest
from conftest import REPO_ROOT

import amr
from amr.geometry import relative_rotation_error

BUNNY = REPO_ROOT / "examples" / "bunny"


def test_register_takes_arrays_or_files_and_models_by_name_or_folder():
    truth = np.loadtxt(BUNNY / "T_target_source.txt")
    source, target = amr.read_point_cloud(BUNNY / "source.npy"), amr.read_point_cloud(BUNNY / "target.npy")
    by_arrays = amr.register(source, target, voxel_size=0.002, hypotheses=1)
    by_files = amr.register(BUNNY / "source.npy", str(BUNNY / "target.npy"), model="indoor", voxel_size=0.002,
                            hypotheses=1)
    assert np.array_equal(by_arrays.transform, by_files.transform)
    assert relative_rotation_error(by_arrays.transform, truth) < 5.0 and by_arrays.registered
    assert np.array_equal(by_arrays.rotation, by_arrays.transform[:3, :3]) and by_arrays.translation.shape == (3,)
    assert len(by_arrays.steps) == len(by_arrays.chain.steps) >= 2
    # one loaded model per bundle, whether named or given as a folder
    assert amr.load_model("indoor") is amr.load_model(REPO_ROOT / "models" / "indoor") is amr.load_model()


def test_the_library_raises_the_packages_own_errors():
    with pytest.raises(amr.OptionsError, match="voxle"):
        amr.register(BUNNY / "source.npy", BUNNY / "target.npy", voxle=0.002)
    with pytest.raises(amr.BundleError, match="no model 'underwater'"):
        amr.load_model("underwater")
    with pytest.raises(amr.InputError):
        amr.register(np.zeros((50, 3)), BUNNY / "target.npy", voxel_size=0.002)
