"""gem_node's diagnostic levels, by diagnostic_updater's conventions: a status says how things are *now*.

Counters (rejected inputs, busy drops, history resets) only grow; a level computed from them would stay WARN
forever after one bag loop. :class:`CounterWindow` turns the cumulative counters into what happened in the last
``window_s`` seconds, and :func:`pipeline_level` / :func:`rate_level` map the present onto OK / WARN / ERROR /
STALE. :class:`NodeDiagnostics` builds gem_node's statuses (pipeline, output rate, one per camera, output
freshness) from a :class:`PipelineSnapshot` the node takes under its lock; the node only turns them into a
``diagnostic_msgs/DiagnosticArray``. ROS-free (levels are diagnostic_msgs' byte values, given here as constants).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

from gem_core.ingest.errors import RejectReason

OK, WARN, ERROR, STALE = 0, 1, 2, 3  # diagnostic_msgs/DiagnosticStatus levels


class CounterWindow:
    """The increase of cumulative counters over the last ``window_s`` seconds.

    Args:
        window_s: seconds looked back (> 0).
    """

    def __init__(self, window_s: float) -> None:
        if not window_s > 0:
            raise ValueError(f"CounterWindow: window_s must be > 0 s, got {window_s}")
        self.window_s = float(window_s)
        self._snapshots: deque[tuple[float, dict[str, int]]] = deque()

    def update(self, now_s: float, totals: Mapping[str, int]) -> dict[str, int]:
        """Record the totals at ``now_s`` (monotonic seconds); returns each counter's increase in the window
        (only counters that increased). Counters start at zero: before a whole window has passed, everything
        counted so far is recent."""
        current = {k: int(v) for k, v in totals.items()}
        start = now_s - self.window_s
        # keep the newest snapshot at or before the window's start (the base) and every newer one
        while len(self._snapshots) > 1 and self._snapshots[1][0] <= start:
            self._snapshots.popleft()
        base = self._snapshots[0][1] if self._snapshots and self._snapshots[0][0] <= start else {}
        self._snapshots.append((now_s, current))
        return {k: v - base.get(k, 0) for k, v in current.items() if v - base.get(k, 0) > 0}


class LogThrottle:
    """At most one log line per key (a rejection's source and reason) every ``period_s`` seconds.

    rclpy's ``throttle_duration_sec`` throttles a logging *call site*: with one call site for every rejected
    input, a flood of one kind (a camera's bad JPEGs) hid the first line of any other kind (a bad LiDAR cloud)
    for the period. Keyed, each kind of fault is named as soon as it first happens. ROS-free: the node logs
    when :meth:`ready` says so.

    Args:
        period_s: seconds between two lines of the same key (>= 0; 0 logs everything).
    """

    def __init__(self, period_s: float) -> None:
        if not period_s >= 0:
            raise ValueError(f"LogThrottle: period_s must be >= 0 s, got {period_s}")
        self.period_s = float(period_s)
        self._last: dict[object, float] = {}

    def ready(self, key: object, now_s: float) -> bool:
        """True (and the key's clock restarted) when ``key`` was never logged or last logged at least
        ``period_s`` before ``now_s`` (monotonic seconds)."""
        last = self._last.get(key)
        if last is not None and now_s - last < self.period_s:
            return False
        self._last[key] = now_s
        return True


def pipeline_level(stale_cameras: list[str], num_cameras: int, recent_rejects: Mapping[str, int],
                   has_forecast: bool, window_s: float) -> tuple[int, str]:
    """(level, message) of the pipeline status.

    STALE: every camera stopped (no input at all); ERROR: some cameras stopped, so no forecast can be made;
    WARN: inputs were rejected in the last ``window_s`` s (recovers to OK once a window passes without);
    OK otherwise (message says whether a forecast exists yet).
    """
    if stale_cameras and len(stale_cameras) >= num_cameras:
        return STALE, "inputs stopped: no camera messages"
    if stale_cameras:
        return ERROR, f"no forecast possible: stale cameras {', '.join(stale_cameras)}"
    if recent_rejects:
        return WARN, f"inputs rejected in the last {window_s:g} s: " + ", ".join(
            f"{k}={v}" for k, v in sorted(recent_rejects.items()))
    return OK, "running" if has_forecast else "running: waiting for 2 s of history"


def rate_level(outputs_in_window: int, window_s: float, expected_hz: float, inputs_alive: bool) -> tuple[int, str, float]:
    """(level, message, measured Hz) of the output rate (forecasts per second over the window), as
    diagnostic_updater's FrequencyStatus: WARN below half the expected rate while inputs arrive, STALE when
    inputs stopped."""
    hz = outputs_in_window / window_s
    if not inputs_alive:
        return STALE, "no inputs", hz
    if hz < 0.5 * expected_hz:
        return WARN, f"forecasts at {hz:.2f} Hz, expected {expected_hz:g} Hz", hz
    return OK, f"forecasts at {hz:.2f} Hz", hz


@dataclass(frozen=True)
class Status:
    """One diagnostic status (a ``diagnostic_msgs/DiagnosticStatus`` without ROS).

    Attributes:
        level: OK, WARN, ERROR or STALE.
        name: e.g. "gem_node: pipeline".
        message: the present state, a sentence.
        hardware_id: what it is about.
        values: key -> value, in order.
    """

    level: int
    name: str
    message: str
    hardware_id: str
    values: dict[str, str]


@dataclass(frozen=True)
class DiagnosticLimits:
    """The node parameters its statuses are judged against (seconds, Hz).

    Attributes:
        window_s: diagnostics_window. camera_timeout: a camera without messages this long is stale.
        sync_tolerance: s. expected_hz: the forecast rate expected (keyframe_rate or inference_rate).
        max_world_age: s; an older world is refused (ERROR). max_output_latency: s; later outputs WARN.
    """

    window_s: float
    camera_timeout: float
    sync_tolerance: float
    expected_hz: float
    max_world_age: float
    max_output_latency: float


@dataclass(frozen=True)
class PipelineSnapshot:
    """The node's state at one moment, as diagnostics report it (taken under the node's lock).

    Attributes:
        now: monotonic s. uptime: s since the node started.
        stale_cameras: labels of the cameras without messages for camera_timeout.
        all_cameras_seen: every camera sent at least one message.
        rejected: reason -> count since start (the synchroniser's UNSYNCHRONISED drops included).
        rejected_by_camera: (camera index, reason) -> count since start.
        out_of_sync: camera index -> its stamp offset ns, for the cameras that keep frames from forming.
        sync_offsets_ns: per camera, its offset from the others (ns), None before the first frame attempt.
        since_sync: s since the last synchronised frame (or since start).
        inferences: forecasts made. has_forecast: a world is kept.
        world_age: s (wall clock) since the kept world's newest frame was complete; None before one.
        last_latency: s, frame complete -> outputs published, of the last inference; None before one.
        stale_world: the refusal a query on the kept world would get ("" when it is fresh enough).
        values: the pipeline status's other key/values, already formatted (inferences, checkpoint, ...).
    """

    now: float
    uptime: float
    stale_cameras: list[str]
    all_cameras_seen: bool
    rejected: dict[RejectReason, int]
    rejected_by_camera: dict[tuple[int, RejectReason], int]
    out_of_sync: dict[int, int]
    sync_offsets_ns: list[int | None]
    since_sync: float
    inferences: int
    has_forecast: bool
    world_age: float | None
    last_latency: float | None
    stale_world: str
    values: dict[str, str]


class NodeDiagnostics:
    """gem_node's statuses from snapshots; keeps the counter windows between calls.

    Args:
        camera_labels: per camera, its name in statuses (the frame without ``_optical_frame``).
        window_s: diagnostics_window, s.
    """

    def __init__(self, camera_labels: list[str], window_s: float) -> None:
        self.camera_labels = list(camera_labels)
        self.reject_window = CounterWindow(window_s)
        self.output_window = CounterWindow(window_s)
        self.camera_window = CounterWindow(window_s)

    def statuses(self, snap: PipelineSnapshot, limits: DiagnosticLimits) -> list[Status]:
        """The pipeline, output rate, per-camera and freshness statuses of one snapshot, in that order."""
        return [*self._pipeline_and_rate(snap, limits), *self._cameras(snap, limits), freshness(snap, limits)]

    def _pipeline_and_rate(self, snap: PipelineSnapshot, limits: DiagnosticLimits) -> list[Status]:
        values = dict(snap.values)
        for reason in RejectReason:
            values[f"rejected.{reason.value}"] = str(snap.rejected.get(reason, 0))
        recent = self.reject_window.update(snap.now, {r.value: c for r, c in snap.rejected.items()})
        num_cameras = len(self.camera_labels)
        level, message = pipeline_level(snap.stale_cameras, num_cameras, recent, snap.has_forecast, limits.window_s)
        if not snap.stale_cameras and snap.since_sync > limits.camera_timeout and snap.all_cameras_seen:
            # every camera sends, yet no frame forms: their stamps disagree (named when one camera is off)
            level, message = max(level, WARN), (
                f"no synchronised frame for {snap.since_sync:.1f} s: " + (", ".join(
                    f"{self.camera_labels[c]} stamps {off / 1e6:+.0f} ms off the others"
                    for c, off in snap.out_of_sync.items()) or "the camera stamps do not agree")
                + f" (sync_tolerance {limits.sync_tolerance * 1e3:.0f} ms)")
        produced = self.output_window.update(snap.now, {"forecasts": snap.inferences}).get("forecasts", 0)
        window = min(limits.window_s, max(snap.uptime, 1e-3))
        rate, rate_message, hz = rate_level(produced, window, limits.expected_hz,
                                            len(snap.stale_cameras) < num_cameras)
        return [Status(level, "gem_node: pipeline", message, "gem_node", values),
                Status(rate, "gem_node: output rate", rate_message, "gem_node",
                       {"forecast_hz": f"{hz:.2f}", "expected_hz": f"{limits.expected_hz:g}",
                        "window_s": f"{window:g}"})]

    def _cameras(self, snap: PipelineSnapshot, limits: DiagnosticLimits) -> list[Status]:
        by_camera = snap.rejected_by_camera
        recent_by_camera = self.camera_window.update(snap.now, {f"{ci}:{r.value}": c
                                                                 for (ci, r), c in by_camera.items()})
        out = []
        for cam, name in enumerate(self.camera_labels):
            cam_counts = {r.value: c for (ci, r), c in by_camera.items() if ci == cam and c}   # since start
            cam_recent = [k for k in recent_by_camera if k.startswith(f"{cam}:")]
            is_stale = name in snap.stale_cameras
            off = snap.out_of_sync.get(cam)
            message = ("stale: no messages" if is_stale else
                       f"out of sync: stamps {off / 1e6:+.0f} ms from the others (sync_tolerance "
                       f"{limits.sync_tolerance * 1e3:.0f} ms)" if off is not None else
                       f"inputs rejected in the last {limits.window_s:g} s" if cam_recent else "ok")
            level = STALE if is_stale else (WARN if (cam_recent or off is not None) else OK)
            offset = snap.sync_offsets_ns[cam]
            values = {f"rejected.{k}": str(v) for k, v in cam_counts.items()}
            values["stale"] = str(is_stale).lower()
            values["sync_offset_ms"] = "" if offset is None else f"{offset / 1e6:+.1f}"
            out.append(Status(level, f"gem_node: camera {name}", message, name, values))
        return out


def freshness(snap: PipelineSnapshot, limits: DiagnosticLimits) -> Status:
    """ERROR while the world is older than max_world_age (queries are refused), WARN when the last
    inference's outputs came later than max_output_latency after its frame, else OK."""
    age, lat = snap.world_age, snap.last_latency
    level, message = OK, "fresh"
    if age is None:
        message = "no world yet"
    elif age > limits.max_world_age:
        level, message = ERROR, snap.stale_world
    elif lat is not None and lat > limits.max_output_latency:
        level, message = WARN, (f"output latency {lat * 1e3:.0f} ms > max_output_latency "
                                f"{limits.max_output_latency * 1e3:.0f} ms")
    values = {"world_age_s": "" if age is None else f"{age:.3f}", "max_world_age_s": f"{limits.max_world_age:g}",
              "last_latency_ms": "" if lat is None else f"{lat * 1e3:.1f}",
              "max_output_latency_ms": f"{limits.max_output_latency * 1e3:.0f}"}
    return Status(level, "gem_node: output freshness", message, "gem_node", values)


__all__ = ["OK", "WARN", "ERROR", "STALE", "CounterWindow", "pipeline_level", "rate_level", "Status",
           "DiagnosticLimits", "PipelineSnapshot", "NodeDiagnostics", "freshness"]
