"""Ego odometry from a sequence of ego poses: deduplication, ordering and the twist by differences.

nuScenes gives an ego pose (ego body -> global) per sample_data; those are the odometry samples. The
twist of ``nav_msgs/Odometry`` is expressed in the child frame (``base_link``): for pose i we take the
neighbours j < i < k at least ``min_baseline_s / 2`` away on each side (the first/last pose at the ends)
and use the finite differences v = R_iᵀ (p_k − p_j) / (t_k − t_j), ω = log(R_jᵀ R_k)^∨ / (t_k − t_j).
The baseline keeps poses that are microseconds apart (several sensors firing together) from giving
noisy velocities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gem_core.geometry import rotation_from_quat_wxyz


@dataclass(frozen=True)
class EgoTrack:
    """Ego poses in time order, with the body-frame twist.

    Attributes:
        stamps_ns: [P] int64 nanoseconds, strictly increasing.
        translations: [P, 3] float64 m, ego body origin in the global (odom) frame.
        rotations: [P, 4] float64 (w, x, y, z), ego body -> global.
        linear: [P, 3] float64 m/s, velocity expressed in the ego body frame.
        angular: [P, 3] float64 rad/s, angular velocity expressed in the ego body frame.
    """

    stamps_ns: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    linear: np.ndarray
    angular: np.ndarray

    def __len__(self) -> int:
        return len(self.stamps_ns)


def rotation_log(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector [3] (rad) of a rotation matrix [3, 3] (the inverse of Rodrigues' formula)."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return skew / 2.0
    if np.pi - angle < 1e-6:  # near pi: axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(r) + 1.0) / 2.0, 0.0, None))
        axis *= np.sign(np.where(skew == 0, 1.0, skew))
        return axis / np.linalg.norm(axis) * angle
    return skew * (angle / (2.0 * np.sin(angle)))


def ego_track(stamps_us: list[int], translations: list, rotations_wxyz: list,
              min_baseline_s: float = 0.05) -> EgoTrack:
    """Deduplicate (by timestamp; the first pose of a timestamp wins), sort, and differentiate ego poses.

    Args:
        stamps_us: [P] microsecond timestamps (nuScenes ``ego_pose.timestamp``).
        translations: [P, 3] m; rotations_wxyz: [P, 4] (w, x, y, z).
        min_baseline_s: the least time span of the finite differences, s.
    """
    if not (len(stamps_us) == len(translations) == len(rotations_wxyz)):
        raise ValueError("stamps, translations and rotations must have the same length")
    first: dict[int, int] = {}
    for i, ts in enumerate(stamps_us):
        first.setdefault(int(ts), i)
    order = sorted(first)
    idx = [first[ts] for ts in order]
    stamps_ns = np.array(order, dtype=np.int64) * 1000
    trans = np.asarray(translations, dtype=np.float64).reshape(-1, 3)[idx]
    rots = np.asarray(rotations_wxyz, dtype=np.float64).reshape(-1, 4)[idx]
    rots /= np.linalg.norm(rots, axis=1, keepdims=True)
    mats = rotation_from_quat_wxyz(rots) if len(rots) else np.zeros((0, 3, 3))
    n = len(stamps_ns)
    linear = np.zeros((n, 3))
    angular = np.zeros((n, 3))
    t_s = stamps_ns.astype(np.float64) * 1e-9
    half = min_baseline_s / 2.0
    for i in range(n):
        j = int(np.searchsorted(t_s, t_s[i] - half, side="right")) - 1
        k = int(np.searchsorted(t_s, t_s[i] + half, side="left"))
        j, k = max(j, 0), min(k, n - 1)
        if k == j:
            continue
        dt = t_s[k] - t_s[j]
        linear[i] = mats[i].T @ (trans[k] - trans[j]) / dt
        angular[i] = rotation_log(mats[j].T @ mats[k]) / dt
    return EgoTrack(stamps_ns, trans, rots, linear, angular)


__all__ = ["EgoTrack", "ego_track", "rotation_log"]
