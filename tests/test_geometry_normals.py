import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from amr.geometry.normals import pca_normals, smallest_eigenvectors


def _symmetric(eigenvalues: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj,nkj->nik", rotations, eigenvalues, rotations)


def test_the_closed_form_gives_eighs_smallest_axis_on_well_separated_matrices():
    rng = np.random.default_rng(3)
    rotations = Rotation.random(2000, random_state=4).as_matrix()
    eigenvalues = np.sort(rng.uniform(0, 1, (2000, 3)), axis=1)
    eigenvalues[:1000, 0] *= 1e-4  # planar neighbourhoods: a tiny smallest eigenvalue
    eigenvalues[:, 1] = np.maximum(eigenvalues[:, 1], eigenvalues[:, 0] + 0.05 * eigenvalues[:, 2])
    matrices = _symmetric(eigenvalues, rotations) * 10.0 ** rng.uniform(-6, 3, (2000, 1, 1))  # any units
    vectors = smallest_eigenvectors(matrices)
    assert vectors.dtype == np.float64 and vectors.shape == (2000, 3)
    truth = rotations[:, :, 0]
    assert np.abs(np.abs(np.einsum("ni,ni->n", vectors, truth)) - 1).max() < 1e-9
    assert np.abs(np.linalg.norm(vectors, axis=1) - 1).max() < 1e-12


@pytest.mark.parametrize("eigenvalues", [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.2, 0.2, 3.0), (0.0, 1e-9, 1.0)])
def test_an_ill_defined_smallest_axis_still_gets_a_unit_eigenvector_of_the_smallest_eigenvalue(eigenvalues):
    rotation = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()[None]
    matrix = _symmetric(np.array([eigenvalues]), rotation)
    vector = smallest_eigenvectors(matrix)[0]
    assert np.linalg.norm(vector) == pytest.approx(1.0)
    assert np.allclose(matrix[0] @ vector, min(eigenvalues) * vector, atol=1e-9)


def test_float32_matrices_give_float32_axes_at_float32_precision():
    rng = np.random.default_rng(5)
    local = rng.normal(size=(500, 10, 3)).astype(np.float32) * np.float32([1.0, 0.8, 0.01])
    matrices = np.einsum("nki,nkj->nij", local, local)
    vectors = smallest_eigenvectors(matrices)
    reference = np.linalg.eigh(matrices.astype(np.float64))[1][:, :, 0]
    assert vectors.dtype == np.float32
    assert np.abs(np.abs(np.einsum("ni,ni->n", vectors.astype(np.float64), reference)) - 1).max() < 1e-6


def test_pca_normals_of_a_tilted_plane_are_its_normal():
    rng = np.random.default_rng(6)
    plane = np.c_[rng.uniform(-1, 1, (400, 2)), rng.normal(0, 1e-4, 400)]
    rotation = Rotation.from_euler("xyz", [30, 10, -70], degrees=True).as_matrix()
    points = plane @ rotation.T
    _, neighbours = cKDTree(points).query(points, k=10)
    normals = pca_normals(points, neighbours)
    assert np.abs(normals @ rotation[:, 2]).min() > 0.999


def test_matrices_of_another_shape_are_refused():
    with pytest.raises(ValueError, match="N, 3, 3"):
        smallest_eigenvectors(np.zeros((4, 2, 2)))
