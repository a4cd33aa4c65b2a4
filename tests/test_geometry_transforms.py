import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amr.geometry import (
    apply,
    compose,
    interpolate_transform,
    invert,
    is_rigid,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_transform,
    rotation_error_deg,
    slerp_quaternion,
    translation_error,
)

seeds = st.integers(min_value=0, max_value=2**31 - 1)


@given(seeds)
@settings(max_examples=50, deadline=None)
def test_invert_and_compose_are_consistent(seed):
    rng = np.random.default_rng(seed)
    a, b = random_transform(rng), random_transform(rng)
    assert np.allclose(compose(a, invert(a)), np.eye(4), atol=1e-12)
    assert np.allclose(invert(compose(a, b)), compose(invert(b), invert(a)), atol=1e-12)
    points = rng.normal(size=(20, 3))
    assert np.allclose(apply(compose(a, b), points), apply(a, apply(b, points)), atol=1e-12)
    assert is_rigid(compose(a, b))


@given(seeds)
@settings(max_examples=50, deadline=None)
def test_quaternion_round_trip(seed):
    rng = np.random.default_rng(seed)
    rotation = random_transform(rng)[:3, :3]
    quaternion = matrix_to_quaternion(rotation)
    assert quaternion[3] >= 0 and np.isclose(np.linalg.norm(quaternion), 1.0)
    assert np.allclose(quaternion_to_matrix(quaternion), rotation, atol=1e-12)
    # q and -q are the same rotation
    assert np.allclose(quaternion_to_matrix(-quaternion), rotation, atol=1e-12)


def test_quaternion_known_value():
    # 90 degrees about z, scalar last
    quaternion = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    expected = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.allclose(quaternion_to_matrix(quaternion), expected, atol=1e-12)
    with pytest.raises(ValueError):
        quaternion_to_matrix(np.zeros(4))


def test_slerp_endpoints_and_midpoint(rng):
    rot0, rot1 = random_transform(rng, max_angle_deg=170)[:3, :3], random_transform(rng)[:3, :3]
    q0, q1 = matrix_to_quaternion(rot0), matrix_to_quaternion(rot1)
    assert np.allclose(quaternion_to_matrix(slerp_quaternion(q0, q1, 0.0)), rot0, atol=1e-10)
    assert np.allclose(quaternion_to_matrix(slerp_quaternion(q0, q1, 1.0)), rot1, atol=1e-10)
    mid = quaternion_to_matrix(slerp_quaternion(q0, q1, 0.5))
    total = rotation_error_deg(rot0, rot1)
    # the midpoint lies on the geodesic: half the angle to either end
    assert np.isclose(rotation_error_deg(mid, rot0), total / 2, atol=1e-8)
    assert np.isclose(rotation_error_deg(mid, rot1), total / 2, atol=1e-8)


def test_slerp_of_equal_quaternions_is_stable():
    q = np.array([0.1, 0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    assert np.allclose(slerp_quaternion(q, q, 0.37), q)


def test_interpolate_transform_error_is_monotone(rng):
    prior, gt = random_transform(rng, 60, 1.0), random_transform(rng, 60, 1.0)
    alphas = np.linspace(0, 1, 11)
    rre = [rotation_error_deg(interpolate_transform(prior, gt, a)[:3, :3], gt[:3, :3]) for a in alphas]
    rte = [translation_error(interpolate_transform(prior, gt, a)[:3, 3], gt[:3, 3]) for a in alphas]
    assert np.allclose(interpolate_transform(prior, gt, 0.0), prior, atol=1e-10)
    assert np.allclose(interpolate_transform(prior, gt, 1.0), gt, atol=1e-10)
    assert np.all(np.diff(rre) < 0) and np.all(np.diff(rte) < 0)
    # Slerp is linear in angle
    assert np.allclose(rre, rre[0] * (1 - alphas), atol=1e-6)


def test_rotation_error_of_known_rotation():
    angle = np.radians(30)
    rz = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    assert np.isclose(rotation_error_deg(rz, np.eye(3)), 30.0)
    assert np.isclose(translation_error(np.array([3.0, 4.0, 0.0]), np.zeros(3)), 5.0)


def test_is_rigid_rejects_bad_matrices():
    assert is_rigid(np.eye(4))
    assert not is_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))  # reflection
    assert not is_rigid(np.diag([2.0, 1.0, 1.0, 1.0]))
    bad = np.eye(4)
    bad[0, 0] = np.nan
    assert not is_rigid(bad)
    assert not is_rigid(make_transform(np.eye(3), [1, 2, 3])[:3])
