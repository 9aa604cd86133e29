"""gem_node's diagnostic levels reflect the present: a fault raises WARN / ERROR / STALE and the level comes back
to OK once a window passes without it (as diagnostic_updater's windowed statuses do)."""

from __future__ import annotations

import pytest

from gem_ros.diagnostics import ERROR, OK, STALE, WARN, CounterWindow, LogThrottle, pipeline_level, rate_level


def test_counter_window_counts_only_the_last_window():
    w = CounterWindow(5.0)
    assert w.update(0.0, {"time_jump_back": 0}) == {}
    assert w.update(1.0, {"time_jump_back": 1}) == {"time_jump_back": 1}        # a bag loop
    assert w.update(5.5, {"time_jump_back": 1}) == {"time_jump_back": 1}        # still inside 5 s
    assert w.update(6.5, {"time_jump_back": 1}) == {}                           # the window has passed
    assert w.update(7.0, {"time_jump_back": 1, "inference_busy": 2}) == {"inference_busy": 2}
    assert w.update(12.5, {"time_jump_back": 1, "inference_busy": 2}) == {}
    with pytest.raises(ValueError, match="window_s"):
        CounterWindow(0.0)


def test_pipeline_level_recovers_after_a_fault_ends():
    w = CounterWindow(5.0)
    levels = []
    totals = 0
    for second in range(20):
        if second == 3:
            totals += 1                                                         # one busy drop at t = 3 s
        recent = w.update(float(second), {"inference_busy": totals})
        levels.append(pipeline_level([], 6, recent, True, 5.0)[0])
    assert levels[:3] == [OK] * 3 and levels[3:8] == [WARN] * 5 and levels[8:] == [OK] * 12
    assert pipeline_level(["cam_back"], 6, {}, True, 5.0)[0] == ERROR
    assert pipeline_level([f"c{i}" for i in range(6)], 6, {}, True, 5.0)[0] == STALE
    level, message = pipeline_level([], 6, {}, False, 5.0)
    assert level == OK and "waiting" in message


def test_rate_level():
    assert rate_level(10, 5.0, 2.0, True)[:2] == (OK, "forecasts at 2.00 Hz")
    assert rate_level(2, 5.0, 2.0, True)[0] == WARN
    assert rate_level(0, 5.0, 2.0, False)[0] == STALE


def test_log_throttle_is_per_key():
    """A flood of one rejection kind does not hide the first line of another (rclpy throttles per call site)."""
    t = LogThrottle(2.0)
    assert t.ready(("CAM_FRONT", "bad_image"), 0.0)
    assert not t.ready(("CAM_FRONT", "bad_image"), 1.9)
    assert t.ready(("lidar", "bad_point_cloud"), 1.0)      # another kind: named at once
    assert t.ready(("CAM_BACK", "bad_image"), 1.0)         # another source
    assert t.ready(("CAM_FRONT", "bad_image"), 2.0)        # the period over
    assert not t.ready(("CAM_FRONT", "bad_image"), 3.9)
    assert all(LogThrottle(0.0).ready("k", 0.0) for _ in range(3))
    with pytest.raises(ValueError, match="period_s"):
        LogThrottle(-1.0)
