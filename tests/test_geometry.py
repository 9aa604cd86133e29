"""gem_core.geometry: quaternions in both orders, numpy and torch alike, against known rotations and each
other (round trips), and the poses built from dataset records and ROS messages."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.testing import assert_close

from gem_core.geometry import (make_transform, pose_matrix_wxyz, pose_matrix_xyzw, quat_multiply_wxyz,
                               quat_wxyz_from_rotation, quat_wxyz_from_yaw, rotation_from_quat_wxyz,
                               rotation_from_quat_xyzw, wxyz_from_xyzw, xyzw_from_wxyz, yaw_from_quat_wxyz)

S = math.sqrt(0.5)
KNOWN = [  # (w, x, y, z), rotation matrix
    ((1.0, 0.0, 0.0, 0.0), np.eye(3)),
    ((S, 0.0, 0.0, S), np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])),   # +90° about z
    ((S, S, 0.0, 0.0), np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])),   # +90° about x
    ((S, 0.0, S, 0.0), np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])),   # +90° about y
    ((0.0, 1.0, 0.0, 0.0), np.diag([1.0, -1.0, -1.0])),                                    # 180° about x
]


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@pytest.mark.parametrize("q_wxyz, r", KNOWN)
def test_known_rotations_in_both_orders_and_both_backends(q_wxyz, r):
    q_xyzw = (q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0])
    np.testing.assert_allclose(rotation_from_quat_wxyz(q_wxyz), r, atol=1e-12)
    np.testing.assert_allclose(rotation_from_quat_xyzw(q_xyzw), r, atol=1e-12)
    assert_close(rotation_from_quat_wxyz(torch.tensor(q_wxyz, dtype=torch.float64)), torch.from_numpy(r))
    assert_close(rotation_from_quat_xyzw(torch.tensor(q_xyzw, dtype=torch.float64)), torch.from_numpy(r))


def test_the_orders_are_not_interchangeable():
    q = (S, 0.0, 0.0, S)  # +90° about z, (w, x, y, z)
    assert not np.allclose(rotation_from_quat_xyzw(q), rotation_from_quat_wxyz(q))


def test_numpy_and_torch_agree_and_rotations_are_orthonormal():
    q = _random_quats(64) * 3.0  # any non-zero length
    r_np = rotation_from_quat_wxyz(q)
    r_t = rotation_from_quat_wxyz(torch.from_numpy(q))
    assert isinstance(r_np, np.ndarray) and isinstance(r_t, torch.Tensor) and r_np.shape == (64, 3, 3)
    assert_close(r_t, torch.from_numpy(r_np))
    np.testing.assert_allclose(r_np @ np.swapaxes(r_np, 1, 2), np.broadcast_to(np.eye(3), (64, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r_np), 1.0, atol=1e-12)
    # batched over several leading dimensions
    assert rotation_from_quat_wxyz(q.reshape(4, 16, 4)).shape == (4, 16, 3, 3)


def test_rotation_to_quaternion_round_trips_with_w_non_negative():
    q = _random_quats(200, seed=1)
    q = np.where(q[:, :1] < 0, -q, q)
    r = rotation_from_quat_wxyz(q)
    back_np = quat_wxyz_from_rotation(r)
    back_t = quat_wxyz_from_rotation(torch.from_numpy(r))
    np.testing.assert_allclose(back_np, q, atol=1e-12)
    assert_close(back_t, torch.from_numpy(q))
    assert (back_np[:, 0] >= 0).all()
    for _, known in KNOWN:  # near-180° rotations take the other branches
        np.testing.assert_allclose(rotation_from_quat_wxyz(quat_wxyz_from_rotation(known)), known, atol=1e-12)


def test_reordering_round_trips():
    q = _random_quats(5)
    np.testing.assert_array_equal(wxyz_from_xyzw(xyzw_from_wxyz(q)), q)
    np.testing.assert_array_equal(xyzw_from_wxyz(q)[:, 3], q[:, 0])


def test_gradients_flow_through_the_torch_path():
    q = torch.tensor(_random_quats(3), requires_grad=True)
    torch.autograd.gradcheck(rotation_from_quat_wxyz, (q,))


def test_poses_from_records_and_messages():
    q_wxyz = np.array([0.9, 0.1, -0.3, 0.2])
    t = [1.0, -2.0, 0.5]
    a = pose_matrix_wxyz(t, q_wxyz)
    b = pose_matrix_xyzw(t, xyzw_from_wxyz(q_wxyz))
    np.testing.assert_allclose(a, b, atol=0)
    np.testing.assert_allclose(a[:3, 3], t)
    np.testing.assert_allclose(a[3], [0, 0, 0, 1])
    np.testing.assert_allclose(a[:3, :3], rotation_from_quat_wxyz(q_wxyz))
    torch_pose = make_transform(torch.tensor(q_wxyz), torch.tensor(t, dtype=torch.float64))
    assert_close(torch_pose, torch.from_numpy(a))


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 1.0)])
def test_unusable_quaternions_are_refused_by_the_numpy_path(bad):
    with pytest.raises(ValueError, match="quaternion"):
        pose_matrix_xyzw((0.0, 0.0, 0.0), bad)
    with pytest.raises(ValueError, match="quaternion"):
        rotation_from_quat_wxyz(bad)
    with pytest.raises(ValueError, match="last dimension of 4"):
        rotation_from_quat_wxyz(torch.zeros(3))


def test_yaw_round_trips_and_composes():
    yaw = np.array([-3.0, -1.0, 0.0, 0.4, 3.1])
    q = quat_wxyz_from_yaw(yaw)
    np.testing.assert_allclose(yaw_from_quat_wxyz(q), yaw, atol=1e-12)
    assert_close(yaw_from_quat_wxyz(quat_wxyz_from_yaw(torch.from_numpy(yaw))), torch.from_numpy(yaw))
    r = rotation_from_quat_wxyz(q)
    np.testing.assert_allclose(np.arctan2(r[:, 1, 0], r[:, 0, 0]), yaw, atol=1e-12)
    # Hamilton product: rotation of a after b = R(a) R(b)
    a, b = torch.from_numpy(_random_quats(4, seed=2)), torch.from_numpy(_random_quats(4, seed=3))
    r_ab = rotation_from_quat_wxyz(quat_multiply_wxyz(a, b))
    assert_close(r_ab, rotation_from_quat_wxyz(a) @ rotation_from_quat_wxyz(b))
