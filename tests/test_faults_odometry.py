"""Implausible odometry (issue 18, item 1): a finite pose that jumps 100 km or sits at 1e15 m is rejected and
counted (``rejected.odom_implausible``); a jump that persists is a relocalisation that resets the history;
no plan or cloud is ever computed from such a state. Unit tests of :class:`OdometryGate`, then the real node
over DDS."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from nav_msgs.msg import Path

from gem_core.ingest.sync import NS
from gem_core.ingest.errors import InputRejected, RejectReason
from gem_tools.harness import TINY_MODEL_ARGS, GraphProbe, NodeProcess, SyntheticCameras, diagnostic_values, private_domain_id
from gem_core.ingest.odometry import OdometryGate, OdometryLimits

HALF = NS // 2


def pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    m[:2, 3] = x, y
    return m


def feed(gate: OdometryGate, stamp_ns: int, p: np.ndarray) -> str:
    """'ok', 'reject' or 'relocalise' for one pose (accepting it as the node does)."""
    try:
        relocalise = gate.check(stamp_ns, p)
    except InputRejected as exc:
        assert exc.reason is RejectReason.ODOM_IMPLAUSIBLE
        return "reject"
    if relocalise:
        gate.reset()
    gate.accept(stamp_ns, p)
    return "relocalise" if relocalise else "ok"


def test_gate_passes_driving_and_rejects_jumps() -> None:
    gate = OdometryGate(OdometryLimits(max_speed=70.0, max_yaw_rate=3.0, relocalise_after=1.0))
    # 30 m/s with a gentle turn at 100 Hz, and 2 Hz: plausible
    for k in range(200):
        assert feed(gate, k * NS // 100, pose(0.3 * k, 0.0, 0.002 * k)) == "ok"
    gate.reset()
    for k in range(5):
        assert feed(gate, k * HALF, pose(15.0 * k)) == "ok"
    # one outlier (100 km), one at 1e15 m, a yaw flip: dropped, the track continues
    assert feed(gate, 5 * HALF, pose(1e5)) == "reject"
    with pytest.raises(InputRejected, match="odom_max_position"):
        gate.check(6 * HALF, pose(1e15))
    assert feed(gate, 7 * HALF, pose(15.0 * 7)) == "ok"
    assert feed(gate, 8 * HALF, pose(15.0 * 8, 0.0, math.pi)) == "reject"  # pi rad in 0.5 s
    assert feed(gate, 9 * HALF, pose(15.0 * 9)) == "ok"
    # a jump that stays (consistent with itself for relocalise_after = 1 s): rejected twice, then relocalised
    results = [feed(gate, (10 + k) * HALF, pose(1e5 + 15.0 * k)) for k in range(4)]
    assert results == ["reject", "reject", "relocalise", "ok"], results
    assert gate.relocalisations == 1
    # garbage that never agrees with itself never relocalises
    rng = np.random.default_rng(0)
    assert all(feed(gate, (20 + k) * HALF, pose(*rng.uniform(-9e5, 9e5, 2))) == "reject" for k in range(10))
    assert gate.relocalisations == 1


def test_limits_must_be_positive() -> None:
    with pytest.raises(ValueError, match="max_speed"):
        OdometryLimits(max_speed=0.0)


def test_bag_infer_drops_implausible_odometry_and_restarts_after_a_relocalisation() -> None:
    from dataclasses import replace

    from bags.infer import feed_config, plausible_odometry
    from gem_core.config import SMALL
    from gem_core.ingest.errors import RejectReason
    from gem_core.ingest.feed import KeyframeFeed

    stamps = np.arange(20, dtype=np.int64) * HALF
    xs = [5.0 * k * 0.5 for k in range(20)]
    xs[3] = 1e15                      # an outlier
    xs[4] = 1e5                       # another
    for k in range(10, 20):
        xs[k] += 1e5                  # a jump that stays
    keep, relocalisations = plausible_odometry(stamps, np.stack([pose(x) for x in xs]))
    assert keep.tolist() == [True] * 3 + [False] * 2 + [True] * 5 + [False] * 2 + [True] * 8
    assert relocalisations == (int(stamps[12]),)
    # gem-bag-infer's feed (gem_node's policy) drops the outliers and restarts its history at the relocalisation
    # (as the node resets), so no forecast spans it
    feed = KeyframeFeed(replace(feed_config(SMALL), num_cameras=1))
    spans = []
    for stamp, x in zip(stamps.tolist(), xs):
        for frame in feed.add_odometry(stamp, pose(x)) + feed.add_image(0, stamp, None).posed:
            if feed.wants(frame) and feed.keep(frame) and (frames := feed.next_history()) is not None:
                spans.append((frames[0].stamp_ns, frames[-1].stamp_ns))
    assert feed.resets == 1 and feed.gate.relocalisations == 1 and spans
    assert feed.rejected[RejectReason.ODOM_IMPLAUSIBLE] == 4
    assert all(not (a < relocalisations[0] <= b) for a, b in spans), spans


def _plan_extent(msg: Path) -> float:
    return max(max(abs(p.pose.position.x), abs(p.pose.position.y)) for p in msg.poses)


def test_node_rejects_implausible_odometry_and_never_plans_from_it() -> None:
    domain = private_domain_id()
    args = (*TINY_MODEL_ARGS, "-p", "diagnostics_period:=0.3")
    with NodeProcess(domain, args) as node, GraphProbe(domain) as probe:
        probe.subscribe(Path, "/gem_node/plan")
        probe.subscribe_diagnostics()
        assert probe.wait_for_inputs_matched(40.0), node.output()
        rig = SyntheticCameras()  # 5 m/s along x
        probe.publish_camera_infos(rig, 500 * NS)
        time.sleep(0.3)
        stamp = 500 * NS

        def frame(offset_x: float = 0.0, odom_x: float | None = None) -> None:
            nonlocal stamp
            x = rig.speed * stamp / NS + offset_x if odom_x is None else odom_x
            probe.odom_pub.publish(rig.odom_msg(stamp, x=x))
            probe.publish_frame(rig, stamp, odom=False)
            stamp += HALF
            time.sleep(0.15)

        for k in range(14):  # a full history -> a plan (a first frame may precede the CameraInfo match)
            frame()
            if k >= 4 and probe.wait_for(lambda: probe.count("/gem_node/plan") >= 1, 3.0 if k < 13 else 40.0):
                break
        assert probe.count("/gem_node/plan") >= 1, node.output()

        def diag() -> dict[str, str]:
            msgs = probe.received["/diagnostics"]
            return diagnostic_values(msgs[-1]) if msgs else {}

        # One sample at 1e15 m and one 100 km off, between good ones: dropped and counted, no reset.
        frame(odom_x=1e15)
        frame(offset_x=1e5)
        for _ in range(3):
            frame()
        assert probe.wait_for(lambda: int(diag().get("rejected.odom_implausible", 0)) >= 2, 20.0), diag()
        assert diag()["history_resets"] == "0" and diag()["odom_relocalisations"] == "0", diag()
        # The localiser jumps 100 km and stays there: rejected for odom_relocalise_after (1 s), then a
        # relocalisation resets the history; forecasts resume from the new poses only.
        plans_before = probe.count("/gem_node/plan")
        for _ in range(12):
            frame(offset_x=1e5)
        assert probe.wait_for(lambda: diag().get("odom_relocalisations") == "1", 20.0), diag()
        assert int(diag()["history_resets"]) >= 1 and int(diag()["rejected.odom_implausible"]) >= 4, diag()
        assert probe.wait_for(lambda: probe.count("/gem_node/plan") > plans_before, 40.0), node.output()
        # Every plan ever published drives ~5 m/s (15 m in 3 s): none from a 200 km/s state (600 km).
        extents = [_plan_extent(m) for m in probe.received["/gem_node/plan"]]
        assert max(extents) < 200.0, extents
        assert node.proc.poll() is None and "Traceback" not in node.output(), node.output()
