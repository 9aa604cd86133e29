"""gem_node's diagnostic levels, by diagnostic_updater's conventions: a status says how things are *now*.

Counters (rejected inputs, busy drops, history resets) only grow; a level computed from them would stay WARN
forever after one bag loop. :class:`CounterWindow` turns the cumulative counters into what happened in the last
``window_s`` seconds, and :func:`pipeline_level` / :func:`rate_level` map the present onto OK / WARN / ERROR /
STALE. ROS-free (levels are diagnostic_msgs' byte values, given here as constants).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping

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


__all__ = ["OK", "WARN", "ERROR", "STALE", "CounterWindow", "pipeline_level", "rate_level"]
