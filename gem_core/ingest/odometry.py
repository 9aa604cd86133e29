"""Physically implausible odometry: rejected before it reaches the model.

A finite odometry pose can still be garbage: a localiser that jumps 100 km, a driver that writes 1e15 m,
a yaw that flips by π between two samples. Fed to GEM such a pose becomes an ego speed of 200 km/s, a
plan of hundreds of kilometres and a forecast that is all free. :class:`OdometryGate` compares each
pose with the last accepted one:

- |x|, |y|, |z| above ``max_position`` m: always rejected;
- the implied speed (distance / Δt) above ``max_speed`` m/s or the implied yaw rate above
  ``max_yaw_rate`` rad/s: rejected (Δt is taken as at least :data:`MIN_DT_S`, so that jitter between
  samples a few ms apart is not a jump);
- a jump that *persists* (the rejected poses agree with each other for ``relocalise_after`` s: the
  localiser re-initialised, the vehicle was moved) is a relocalisation: :meth:`OdometryGate.check`
  returns True and the node resets its history, so that no forecast mixes poses from both sides of the
  jump; the pose then becomes the new reference.

Plain Python / numpy on integer-nanosecond stamps, no ROS calls (like :mod:`gem_core.ingest.sync`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.sync import NS
MIN_DT_S = 0.1
"""Shortest Δt the speed and yaw-rate limits are applied over, s."""


@dataclass(frozen=True)
class OdometryLimits:
    """Plausibility limits (node parameters ``odom_max_position``, ``odom_max_speed``, ``odom_max_yaw_rate``,
    ``odom_relocalise_after``)."""

    max_position: float = 1.0e6
    max_speed: float = 70.0
    max_yaw_rate: float = 3.0
    relocalise_after: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_position", "max_speed", "max_yaw_rate", "relocalise_after"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"odometry limit {name} must be a positive finite number, got {value!r}")


def _yaw(pose: np.ndarray) -> float:
    return math.atan2(float(pose[1, 0]), float(pose[0, 0]))


def _motion(a: tuple[int, np.ndarray], b: tuple[int, np.ndarray]) -> tuple[float, float, float]:
    """(distance m, yaw change rad, Δt s) from pose a to pose b (b later)."""
    dist = float(np.linalg.norm(b[1][:3, 3] - a[1][:3, 3]))
    dyaw = abs(math.remainder(_yaw(b[1]) - _yaw(a[1]), math.tau))
    return dist, dyaw, (b[0] - a[0]) / NS


class OdometryGate:
    """Checks each odometry pose against the last accepted one (see the module docstring).

    Use: ``relocalise = gate.check(stamp_ns, pose)`` (raises InputRejected ODOM_IMPLAUSIBLE for a pose to
    drop); after the pose was stored, ``gate.accept(stamp_ns, pose)``.

    Args:
        limits: the plausibility limits.
    """

    def __init__(self, limits: OdometryLimits) -> None:
        self.limits = limits
        self.reference: tuple[int, np.ndarray] | None = None   # last accepted (stamp ns, [4, 4] pose)
        self.candidate: list[tuple[int, np.ndarray]] = []       # rejected poses that agree with each other
        self.relocalisations = 0

    def reset(self) -> None:
        """Forget the reference (after a time jump or a history reset)."""
        self.reference = None
        self.candidate.clear()

    def _implausible(self, a: tuple[int, np.ndarray], b: tuple[int, np.ndarray]) -> str | None:
        """Why the motion from a to b is implausible, or None."""
        dist, dyaw, dt = _motion(a, b)
        span = max(dt, MIN_DT_S)
        lim = self.limits
        if dist / span > lim.max_speed:
            return (f"position jumps {dist:.4g} m in {dt:.3f} s ({dist / span:.4g} m/s > odom_max_speed "
                    f"{lim.max_speed:g} m/s)")
        if dyaw / span > lim.max_yaw_rate:
            return (f"yaw turns {dyaw:.3f} rad in {dt:.3f} s ({dyaw / span:.3g} rad/s > odom_max_yaw_rate "
                    f"{lim.max_yaw_rate:g} rad/s)")
        return None

    def check(self, stamp_ns: int, pose: np.ndarray) -> bool:
        """Whether ``pose`` (base -> odom, [4, 4]) at ``stamp_ns`` may be used.

        Returns:
            False: plausible, use it. True: a jump that persisted for ``relocalise_after`` s: reset the
            history, then use it (counted in ``relocalisations``).

        Raises:
            InputRejected: ODOM_IMPLAUSIBLE, with the measured motion and the limit in the detail.
        """
        position = pose[:3, 3]
        if not np.all(np.abs(position) <= self.limits.max_position):
            raise InputRejected(RejectReason.ODOM_IMPLAUSIBLE,
                                f"odometry position {position.tolist()} is beyond odom_max_position "
                                f"{self.limits.max_position:g} m")
        sample = (stamp_ns, pose)
        if self.reference is None or stamp_ns <= self.reference[0]:
            return False  # the first pose, or out of order (the pose buffer rejects that)
        why = self._implausible(self.reference, sample)
        if why is None:
            self.candidate.clear()
            return False
        if self.candidate and (stamp_ns <= self.candidate[-1][0] or self._implausible(self.candidate[-1], sample)):
            self.candidate.clear()  # not even consistent with the previous rejected pose: start over
        self.candidate.append(sample)
        if (stamp_ns - self.candidate[0][0]) / NS >= self.limits.relocalise_after:
            self.candidate.clear()
            self.relocalisations += 1
            return True
        raise InputRejected(RejectReason.ODOM_IMPLAUSIBLE,
                            f"{why}; dropped (a jump that persists {self.limits.relocalise_after:g} s "
                            "resets the history)")

    def accept(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Make ``pose`` the reference (call once it is stored)."""
        self.reference = (stamp_ns, pose)


__all__ = ["OdometryLimits", "OdometryGate", "MIN_DT_S"]
