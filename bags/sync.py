"""Pure-python approximate-time synchronisation of the six cameras and the bounded keyframe history.

``KeyframeSynchroniser`` groups one message per camera whose stamps lie within ``slop_ns`` of each other
(nuScenes cameras fire a few tens of ms apart within a sweep) and emits them as a ``SyncedFrame``
stamped with the newest camera stamp of the group. ``FrameHistory`` keeps the last ``span`` seconds of
synchronised frames and picks the frames at ``now - k * frame_dt`` (k = T-1 ... 0) for the model.
No ROS imports: the node can reuse (or move) this as it is.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class SyncedFrame:
    """One synchronised multi-camera observation.

    Attributes:
        stamp_ns: the newest camera stamp of the group (the frame's time).
        stamps_ns: channel -> that camera's stamp.
        payloads: channel -> whatever was added (e.g. a decoded image and its CameraInfo).
    """

    stamp_ns: int
    stamps_ns: dict[str, int]
    payloads: dict[str, Any]


class KeyframeSynchroniser:
    """Approximate-time grouping of one message per channel.

    Args:
        channels: the channels that make a frame (all must be present).
        slop_ns: the largest allowed spread of stamps inside a frame.
        queue_size: messages kept per channel while waiting.
    """

    def __init__(self, channels: Sequence[str], slop_ns: int = 80_000_000, queue_size: int = 30) -> None:
        if not channels:
            raise ValueError("KeyframeSynchroniser needs at least one channel")
        self.channels = tuple(channels)
        self.slop_ns = int(slop_ns)
        self.queues: dict[str, deque[tuple[int, Any]]] = {c: deque(maxlen=queue_size) for c in self.channels}

    def add(self, channel: str, stamp_ns: int, payload: Any) -> SyncedFrame | None:
        """Add a message; returns a frame when one completes (older unmatched messages are dropped)."""
        if channel not in self.queues:
            raise KeyError(f"channel {channel!r} is not synchronised (channels: {self.channels})")
        q = self.queues[channel]
        if q and stamp_ns < q[-1][0]:  # time went backwards (a looped bag): start over
            self.reset()
        q.append((int(stamp_ns), payload))
        return self._try_match()

    def reset(self) -> None:
        for q in self.queues.values():
            q.clear()

    def _try_match(self) -> SyncedFrame | None:
        while all(self.queues.values()):
            pivot = max(q[0][0] for q in self.queues.values())
            chosen: dict[str, tuple[int, Any]] = {}
            for c, q in self.queues.items():
                chosen[c] = min(q, key=lambda item: abs(item[0] - pivot))
            stamps = [s for s, _ in chosen.values()]
            if max(stamps) - min(stamps) <= self.slop_ns:
                for c, q in self.queues.items():  # consume everything up to the chosen message
                    while q and q[0][0] <= chosen[c][0]:
                        q.popleft()
                return SyncedFrame(max(stamps), {c: s for c, (s, _) in chosen.items()},
                                   {c: p for c, (_, p) in chosen.items()})
            # the oldest head cannot be matched within the slop any more: drop it
            oldest = min(self.channels, key=lambda c: self.queues[c][0][0])
            self.queues[oldest].popleft()
        return None


class FrameHistory:
    """The last ``(num_frames - 1) * frame_dt + tolerance`` seconds of synchronised frames.

    Args:
        num_frames: T frames handed to the model (5 for 2 s at 2 Hz).
        frame_dt: s between the model's frames.
        tolerance: s, how far a frame may lie from its target time.
    """

    def __init__(self, num_frames: int = 5, frame_dt: float = 0.5, tolerance: float = 0.1) -> None:
        if num_frames < 1 or frame_dt <= 0 or tolerance < 0:
            raise ValueError(f"bad history: num_frames {num_frames}, frame_dt {frame_dt}, tolerance {tolerance}")
        self.num_frames = num_frames
        self.frame_dt_ns = int(round(frame_dt * 1e9))
        self.tolerance_ns = int(round(tolerance * 1e9))
        self.frames: deque[SyncedFrame] = deque()

    @property
    def span_ns(self) -> int:
        return (self.num_frames - 1) * self.frame_dt_ns + self.tolerance_ns

    def push(self, frame: SyncedFrame) -> None:
        """Add the newest frame; a stamp older than the last one (a looped bag) clears the history."""
        if self.frames and frame.stamp_ns <= self.frames[-1].stamp_ns:
            self.frames.clear()
        self.frames.append(frame)
        while self.frames and frame.stamp_ns - self.frames[0].stamp_ns > self.span_ns:
            self.frames.popleft()

    def select(self) -> list[SyncedFrame] | None:
        """The T frames nearest to newest - k * frame_dt (oldest first), or None if one is missing."""
        if not self.frames:
            return None
        now = self.frames[-1].stamp_ns
        picked = []
        for k in range(self.num_frames - 1, -1, -1):
            target = now - k * self.frame_dt_ns
            best = min(self.frames, key=lambda f: abs(f.stamp_ns - target))
            if abs(best.stamp_ns - target) > self.tolerance_ns:
                return None
            picked.append(best)
        return picked


__all__ = ["SyncedFrame", "KeyframeSynchroniser", "FrameHistory"]
