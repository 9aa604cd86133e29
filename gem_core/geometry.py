"""Quaternions, rigid transforms and pinhole camera projection: the project's one home for them.

Conventions: inside gem_core quaternions are scalar-first (w, x, y, z), as in nuScenes; ROS messages carry
them scalar-last (x, y, z, w), and every function that takes or returns a quaternion says which order in its
name (``rotation_from_quat_wxyz``, ``pose_matrix_xyzw``, ...). A rigid transform is a 4x4 homogeneous matrix
``T_a_from_b`` mapping points in frame b to frame a.

The quaternion functions take either a torch Tensor or a numpy array (or a plain sequence) and answer in
kind: tensors stay tensors (batched over leading dimensions, differentiable; used inside the model), anything
else becomes float64 numpy (poses from dataset records and ROS messages; no torch op runs, so the node's input
callbacks can use them). The rotation formula is written once, for both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

ArrayLike = np.ndarray | Sequence[float] | Sequence[Sequence[float]]
"""What the numpy paths accept: an array or nested sequences of numbers."""
_T = TypeVar("_T", Tensor, np.ndarray)


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Normalise quaternions (either order). q: [..., 4] -> unit quaternions [..., 4]; differentiable."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def _unit_quats_numpy(q: ArrayLike) -> np.ndarray:
    """[..., 4] float64 unit quaternions (either order).

    Raises:
        ValueError: not [..., 4], non-finite, or of (near) zero length, naming the quaternion.
    """
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have a last dimension of 4, got shape {a.shape}")
    n = np.sqrt((a * a).sum(-1, keepdims=True))
    if not (np.isfinite(n).all() and (n > 1e-9).all()):
        raise ValueError(f"zero-length or non-finite quaternion {a.tolist()}")
    return a / n


def _rotation_entries(w: _T, x: _T, y: _T, z: _T) -> tuple[_T, ...]:
    """The nine entries (row-major) of the rotation matrix of the unit quaternion w + xi + yj + zk (each
    component a Tensor or an array [...]; the same arithmetic for both)."""
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def wxyz_from_xyzw(q: _T) -> _T:
    """Reorder quaternions [..., 4] from ROS's (x, y, z, w) to gem_core's (w, x, y, z)."""
    return q[..., [3, 0, 1, 2]]


def xyzw_from_wxyz(q: _T) -> _T:
    """Reorder quaternions [..., 4] from gem_core's (w, x, y, z) to ROS's (x, y, z, w)."""
    return q[..., [1, 2, 3, 0]]


def rotation_from_quat_wxyz(q: Tensor | ArrayLike) -> Tensor | np.ndarray:
    """Rotation matrices R (v' = R v) from quaternions (w, x, y, z).

    Args:
        q: [..., 4] (w, x, y, z), normalised here, so any non-zero length is accepted. A Tensor (any float
            dtype and device; differentiable, a zero quaternion is clamped) or array-like (float64).

    Returns:
        [..., 3, 3]: a Tensor for a Tensor, else float64 numpy.

    Raises:
        ValueError: the last dimension is not 4; for arrays also a zero-length or non-finite quaternion.
    """
    if isinstance(q, Tensor):
        if q.shape[-1:] != (4,):
            raise ValueError(f"quaternions must have a last dimension of 4 (w, x, y, z), got shape {tuple(q.shape)}")
        w, x, y, z = quat_normalize(q).unbind(-1)
        return torch.stack(_rotation_entries(w, x, y, z), dim=-1).reshape(*q.shape[:-1], 3, 3)
    a = _unit_quats_numpy(q)
    w, x, y, z = np.moveaxis(a, -1, 0)
    return np.stack(_rotation_entries(w, x, y, z), axis=-1).reshape(*a.shape[:-1], 3, 3)


def rotation_from_quat_xyzw(q: Tensor | ArrayLike) -> Tensor | np.ndarray:
    """Rotation matrices [..., 3, 3] from ROS-order quaternions (x, y, z, w) [..., 4]; as
    :func:`rotation_from_quat_wxyz` otherwise."""
    return rotation_from_quat_wxyz(wxyz_from_xyzw(q if isinstance(q, Tensor) else np.asarray(q, dtype=np.float64)))


def pose_matrix_wxyz(translation: ArrayLike, q_wxyz: ArrayLike) -> np.ndarray:
    """[4, 4] float64 rigid transform from a translation [3] (m) and a (w, x, y, z) quaternion [4] (a nuScenes
    record's ``translation`` / ``rotation``); the quaternion is normalised here.

    Raises:
        ValueError: a zero-length or non-finite quaternion, or a translation that is not 3 numbers.
    """
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"translation must be 3 numbers (x, y, z), got {t.tolist()}")
    out = np.eye(4)
    out[:3, :3] = rotation_from_quat_wxyz(np.asarray(q_wxyz, dtype=np.float64).reshape(4))
    out[:3, 3] = t
    return out


def pose_matrix_xyzw(translation: ArrayLike, q_xyzw: ArrayLike) -> np.ndarray:
    """[4, 4] float64 rigid transform from a translation [3] (m) and a ROS (x, y, z, w) quaternion [4]
    (geometry_msgs Pose / Transform); the quaternion is normalised here.

    Raises:
        ValueError: a zero-length or non-finite quaternion, or a translation that is not 3 numbers.
    """
    return pose_matrix_wxyz(translation, wxyz_from_xyzw(np.asarray(q_xyzw, dtype=np.float64).reshape(4)))


def quat_wxyz_from_rotation(r: Tensor | ArrayLike) -> Tensor | np.ndarray:
    """Quaternions (w, x, y, z) with w >= 0 of rotation matrices.

    Args:
        r: [..., 3, 3] rotation matrices: a Tensor (batched, the best-conditioned of the four candidate
            solutions per element) or array-like (float64, Shepperd's method per matrix).

    Returns:
        [..., 4] unit quaternions (w, x, y, z), w >= 0: a Tensor for a Tensor, else float64 numpy.
    """
    if not isinstance(r, Tensor):
        m = np.asarray(r, dtype=np.float64)
        if m.shape[-2:] != (3, 3):
            raise ValueError(f"rotation matrices must be [..., 3, 3], got shape {m.shape}")
        flat = m.reshape(-1, 3, 3)
        return np.stack([_shepperd_wxyz(x) for x in flat]).reshape(*m.shape[:-2], 4) if len(flat) \
            else np.zeros((*m.shape[:-2], 4))
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be [..., 3, 3], got shape {tuple(r.shape)}")
    m = r
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate solutions; pick the numerically best-conditioned one per element.
    qw = torch.sqrt((1 + trace).clamp_min(0)) / 2
    qx = torch.sqrt((1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2]).clamp_min(0)) / 2
    qy = torch.sqrt((1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2]).clamp_min(0)) / 2
    qz = torch.sqrt((1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]).clamp_min(0)) / 2
    cands = torch.stack([
        torch.stack([qw, (m[..., 2, 1] - m[..., 1, 2]) / (4 * qw.clamp_min(1e-12)),
                     (m[..., 0, 2] - m[..., 2, 0]) / (4 * qw.clamp_min(1e-12)),
                     (m[..., 1, 0] - m[..., 0, 1]) / (4 * qw.clamp_min(1e-12))], -1),
        torch.stack([(m[..., 2, 1] - m[..., 1, 2]) / (4 * qx.clamp_min(1e-12)), qx,
                     (m[..., 0, 1] + m[..., 1, 0]) / (4 * qx.clamp_min(1e-12)),
                     (m[..., 0, 2] + m[..., 2, 0]) / (4 * qx.clamp_min(1e-12))], -1),
        torch.stack([(m[..., 0, 2] - m[..., 2, 0]) / (4 * qy.clamp_min(1e-12)),
                     (m[..., 0, 1] + m[..., 1, 0]) / (4 * qy.clamp_min(1e-12)), qy,
                     (m[..., 1, 2] + m[..., 2, 1]) / (4 * qy.clamp_min(1e-12))], -1),
        torch.stack([(m[..., 1, 0] - m[..., 0, 1]) / (4 * qz.clamp_min(1e-12)),
                     (m[..., 0, 2] + m[..., 2, 0]) / (4 * qz.clamp_min(1e-12)),
                     (m[..., 1, 2] + m[..., 2, 1]) / (4 * qz.clamp_min(1e-12)), qz], -1),
    ], dim=-2)  # [..., 4 candidates, 4]
    best = torch.stack([qw, qx, qy, qz], -1).argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = quat_normalize(q)
    return torch.where(q[..., :1] < 0, -q, q)


def _shepperd_wxyz(m: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z), w >= 0, of one rotation matrix [3, 3] float64 (Shepperd's method)."""
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    a = np.asarray(q)
    a = a / np.linalg.norm(a)
    return a if a[0] >= 0 else -a


def quat_multiply_wxyz(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a ⊗ b of quaternions [..., 4] (w, x, y, z): the rotation of ``a`` after ``b``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def quat_wxyz_from_yaw(yaw: Tensor | ArrayLike | float) -> Tensor | np.ndarray:
    """Quaternions (w, x, y, z) of rotations about +z by ``yaw`` radians: [...] -> [..., 4] (a Tensor for a
    Tensor, else float64 numpy)."""
    if isinstance(yaw, Tensor):
        half = yaw / 2
        zero = torch.zeros_like(half)
        return torch.stack([torch.cos(half), zero, zero, torch.sin(half)], dim=-1)
    half = np.asarray(yaw, dtype=np.float64) / 2
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def yaw_from_quat_wxyz(q: _T) -> _T:
    """Yaw (rotation about +z, radians, in (−π, π]) of quaternions [..., 4] (w, x, y, z) -> [...]: the heading
    of the rotated x axis, atan2(R[1, 0], R[0, 0]). A Tensor for a Tensor, numpy for an array."""
    lib = torch if isinstance(q, Tensor) else np
    w, x, y, z = (q[..., i] for i in range(4))
    r00, _, _, r10 = _rotation_entries(w, x, y, z)[:4]
    return lib.arctan2(r10, r00)


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """Homogeneous transforms [..., 4, 4] (Tensors) from rotation [..., 3, 3] (or quaternion [..., 4] (w, x, y, z))
    and translation [..., 3] m."""
    if rotation.shape[-1] == 4 and rotation.dim() == translation.dim():
        rotation = rotation_from_quat_wxyz(rotation)
    out = torch.zeros(*translation.shape[:-1], 4, 4, dtype=translation.dtype, device=translation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1
    return out


def invert_transform(t: Tensor) -> Tensor:
    """Inverse of rigid transforms t: [..., 4, 4] (uses Rᵀ, exact for rigid motions)."""
    r = t[..., :3, :3]
    p = t[..., :3, 3]
    rt = r.transpose(-1, -2)
    out = torch.zeros_like(t)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ p[..., None])[..., 0]
    out[..., 3, 3] = 1
    return out


def transform_points(t: Tensor, points: Tensor) -> Tensor:
    """Apply transforms t: [..., 4, 4] to points [..., N, 3] -> [..., N, 3] (broadcast over leading dims)."""
    return points @ t[..., :3, :3].transpose(-1, -2) + t[..., None, :3, 3]


def project_points(points_cam: Tensor, intrinsics: Tensor, eps: float = 1e-5) -> tuple[Tensor, Tensor]:
    """Pinhole projection of camera-frame points (x right, y down, z forward).

    Args:
        points_cam: [..., N, 3] metres in the camera frame.
        intrinsics: [..., 3, 3] camera matrix K (pixels).

    Returns:
        (uv [..., N, 2] pixels, valid [..., N] bool: in front of the camera, depth > eps).
        Points behind the camera get a finite but meaningless uv; use ``valid``.
    """
    z = points_cam[..., 2:3]
    valid = z[..., 0] > eps
    xy = points_cam[..., :2] / z.clamp_min(eps)
    fx = intrinsics[..., None, 0, 0]
    fy = intrinsics[..., None, 1, 1]
    cx = intrinsics[..., None, 0, 2]
    cy = intrinsics[..., None, 1, 2]
    u = xy[..., 0] * fx + cx
    v = xy[..., 1] * fy + cy
    return torch.stack([u, v], dim=-1), valid


def planar_pose_delta(t_a: Tensor, t_b: Tensor) -> Tensor:
    """Planar (x, y, yaw) of frame b expressed in frame a, from world-from-frame transforms [..., 4, 4]."""
    rel = invert_transform(t_a) @ t_b
    yaw = torch.atan2(rel[..., 1, 0], rel[..., 0, 0])
    return torch.stack([rel[..., 0, 3], rel[..., 1, 3], yaw], dim=-1)


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles (radians) to (−π, π]."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


__all__ = [
    "quat_normalize", "wxyz_from_xyzw", "xyzw_from_wxyz", "rotation_from_quat_wxyz", "rotation_from_quat_xyzw",
    "pose_matrix_wxyz", "pose_matrix_xyzw", "quat_wxyz_from_rotation", "quat_multiply_wxyz", "quat_wxyz_from_yaw",
    "yaw_from_quat_wxyz", "make_transform", "invert_transform", "transform_points", "project_points",
    "planar_pose_delta", "wrap_angle",
]
