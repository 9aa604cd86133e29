"""Quaternions (w, x, y, z), rigid transforms and pinhole camera projection.

Conventions: quaternions are scalar-first (w, x, y, z) as in nuScenes; a rigid transform is a
4x4 homogeneous matrix ``T_a_from_b`` mapping points in frame b to frame a. All functions are
batched over leading dimensions and differentiable.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Normalise quaternions. q: [..., 4] (w, x, y, z) -> unit quaternions [..., 4]."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions.

    Args:
        q: [..., 4] quaternions (w, x, y, z); normalised here, so any non-zero length is accepted.

    Returns:
        [..., 3, 3] rotation matrices R such that v' = R v.
    """
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have a last dimension of 4 (w, x, y, z), got shape {tuple(q.shape)}")
    w, x, y, z = quat_normalize(q).unbind(-1)
    r00 = 1 - 2 * (y * y + z * z)
    r01 = 2 * (x * y - w * z)
    r02 = 2 * (x * z + w * y)
    r10 = 2 * (x * y + w * z)
    r11 = 1 - 2 * (x * x + z * z)
    r12 = 2 * (y * z - w * x)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return torch.stack([r00, r01, r02, r10, r11, r12, r20, r21, r22], dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(r: Tensor) -> Tensor:
    """Quaternions (w, x, y, z) with w >= 0 from rotation matrices r: [..., 3, 3]."""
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


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a ⊗ b of quaternions [..., 4] (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def yaw_to_quat(yaw: Tensor) -> Tensor:
    """Quaternions (w, x, y, z) of rotations about +z by ``yaw`` radians: [...] -> [..., 4]."""
    half = yaw / 2
    zero = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zero, zero, torch.sin(half)], dim=-1)


def quat_to_yaw(q: Tensor) -> Tensor:
    """Yaw (rotation about +z, radians) of quaternions [..., 4] (w, x, y, z) -> [...]."""
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """Homogeneous transforms from rotation [..., 3, 3] (or quaternion [..., 4]) and translation [..., 3]."""
    if rotation.shape[-1] == 4 and rotation.dim() == translation.dim():
        rotation = quat_to_rotmat(rotation)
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
    "quat_normalize", "quat_to_rotmat", "rotmat_to_quat", "quat_multiply", "yaw_to_quat", "quat_to_yaw",
    "make_transform", "invert_transform", "transform_points", "project_points", "planar_pose_delta",
    "wrap_angle",
]
