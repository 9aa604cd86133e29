"""gem_node's compute thread: the one thread that runs every torch call of the node.

libgomp (torch's OpenMP) gives every thread that starts a parallel region its own team of worker threads, and
once a process has more such threads than CPUs it stops spinning between regions (each op then waits to wake
its team: measured 1.5-2x slower encoder, refiner and splat on the 2-core CI machine). So one thread builds the
:class:`~gem_core.streaming.StreamingEngine`, infers, and answers the query service's slices (handed over with
:meth:`ComputeWorker.submit`); the input callbacks only decode with OpenCV / numpy.

The node hands work over as typed items: :class:`InferenceWork` (T frames and the calibration to forecast
from) or :class:`EncodeAhead` (the newest keyframe, encoded while the history is still too short, so that the
first forecast does not encode five frames at once). No ROS here: the node supplies the callables that take
work from its feed and publish.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from gem_core.ingest.lidar import LidarCloud
from gem_core.ingest.sync import SyncedFrame
from gem_core.streaming import SourceCamera, StreamingEngine


@dataclass(frozen=True)
class InferenceWork:
    """One forecast to make and publish.

    Attributes:
        frames: the T history frames, oldest first, each with its pose.
        cam_to_ego: [N, 4, 4] float64 camera (optical) -> base transforms at the time of the trigger.
        cameras: per camera its CameraInfo calibration at the time of the trigger (None: none yet).
        ready_wall: monotonic s at which the newest frame was complete (for the output latency).
        lidar: the LiDAR cloud nearest the newest frame (points in the ego frame at its stamp) for a
            LiDAR-initialised model; None = the learned anchors.
    """

    frames: list[SyncedFrame]
    cam_to_ego: np.ndarray
    cameras: list[SourceCamera | None]
    ready_wall: float
    lidar: LidarCloud | None = None


@dataclass(frozen=True)
class EncodeAhead:
    """Encode a decoded keyframe now (the history is not full yet)."""

    frame: SyncedFrame


WorkItem = InferenceWork | EncodeAhead


class ComputeWorker:
    """The compute thread and its hand-over (see the module docstring).

    Args:
        lock: the node's lock; the worker's state (pending trigger, jobs) is guarded by it too.
        make_engine: builds the engine, on the compute thread (its errors are raised by :meth:`start`).
        take_work: called with ``lock`` held after a trigger: the next item, or None (nothing new).
        run: runs one item (compute thread, lock not held); it may call :meth:`run_jobs` between its steps.
        on_error: called (lock not held) with the item (None: ``take_work`` failed) and the exception of a
            failed item; returns False to stop the thread (the process is shutting down).
    """

    def __init__(self, lock: threading.Lock, make_engine: Callable[[], StreamingEngine],
                 take_work: Callable[[], WorkItem | None], run: Callable[[WorkItem], None],
                 on_error: Callable[[WorkItem | None, Exception], bool]) -> None:
        self.lock = lock
        self._wake = threading.Condition(lock)
        self._make_engine, self._take_work, self._run, self._on_error = make_engine, take_work, run, on_error
        self._jobs: list[tuple[Callable[[], Any], Future]] = []
        self._pending = False
        self._stopping = False
        self._started: Future = Future()
        self.engine: StreamingEngine | None = None
        self._thread = threading.Thread(target=self._loop, name="gem_compute", daemon=True)

    def start(self) -> StreamingEngine:
        """Start the thread and wait for the engine; re-raises its construction error (bad checkpoint, ...)."""
        self._thread.start()
        self._started.result()
        assert self.engine is not None
        return self.engine

    def trigger(self) -> bool:
        """Ask for the next item (call with ``lock`` held); returns True when a trigger was still pending (the
        worker is busy: the earlier one is superseded, the caller counts INFERENCE_BUSY)."""
        busy = self._pending
        self._pending = True
        self._wake.notify()
        return busy

    def submit(self, fn: Callable[[], Any]) -> Future:
        """Run ``fn`` on the compute thread, before its next inference step; returns its Future."""
        future: Future = Future()
        with self.lock:
            if self._stopping:
                future.set_exception(RuntimeError("gem_node is shutting down"))
                return future
            self._jobs.append((fn, future))
            self._wake.notify()
        return future

    def run_jobs(self) -> None:
        """Run the submitted jobs (compute thread only). Called between inference steps, so that a query waits
        for at most one step (an encode, the refiner or one horizon's splat), not a whole inference."""
        with self.lock:
            jobs, self._jobs = self._jobs, []
        for fn, future in jobs:
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn())
                except BaseException as exc:
                    future.set_exception(exc)

    def close(self, timeout: float = 10.0) -> None:
        """Stop the thread (waits for a running item to finish; pending jobs fail)."""
        with self.lock:
            self._stopping = True
            self._wake.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=timeout)

    def _loop(self) -> None:
        try:
            self.engine = self._make_engine()
            self.engine.warm_up()
        except BaseException as exc:  # handed to start(), which raises it
            self._started.set_exception(exc)
            return
        self._started.set_result(None)
        while True:
            with self.lock:
                while not self._pending and not self._jobs and not self._stopping:
                    self._wake.wait(timeout=0.5)
                if self._stopping:
                    break
                item, failure = None, None
                if self._pending and not self._jobs:
                    self._pending = False
                    try:
                        item = self._take_work()
                    except Exception as exc:  # a bug here must not end the compute thread
                        failure = exc
            if failure is not None:
                self._on_error(None, failure)
            self.run_jobs()
            if item is None:
                continue
            try:
                self._run(item)
            except Exception as exc:  # the node must keep running; on_error counts and logs
                if not self._on_error(item, exc):
                    break
        with self.lock:
            jobs, self._jobs = self._jobs, []
            self._stopping = True
        for _, future in jobs:
            future.set_exception(RuntimeError("gem_node is shutting down"))


__all__ = ["ComputeWorker", "InferenceWork", "EncodeAhead", "WorkItem"]
