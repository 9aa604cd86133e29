"""gem-replay into a live rclpy subscriber (separate processes, private ROS domain): timing, QoS, loop, Ctrl-C."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from bags.convert_nuscenes import main as convert_main
from gem_tools.domains import lease_domain_id
from test_bags_fixture import VERSION, write_nuscenes_fixture

REPO = Path(__file__).resolve().parents[1]

SUBSCRIBER = textwrap.dedent("""
    import json, sys, time
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, DurabilityPolicy, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage, CameraInfo
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:  # tf2_msgs is not on PyPI; gem-replay skips /tf and /tf_static then
        TFMessage = None
    from rosgraph_msgs.msg import Clock

    import os
    out_path, stop_path, duration = sys.argv[1], sys.argv[2], float(sys.argv[3])
    rclpy.init()
    node = Node("bag_replay_probe")
    got = {"image": [], "info": [], "tf_static": [], "clock": []}

    def stamp(s):
        return s.sec * 1_000_000_000 + s.nanosec

    node.create_subscription(CompressedImage, "/cam_front/image_raw/compressed",
                             lambda m: got["image"].append((stamp(m.header.stamp), time.monotonic())),
                             qos_profile_sensor_data)
    node.create_subscription(CameraInfo, "/cam_front/camera_info",
                             lambda m: got["info"].append((stamp(m.header.stamp), time.monotonic())), 10)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if TFMessage is not None:
        node.create_subscription(TFMessage, "/tf_static",
                                 lambda m: got["tf_static"].append(sorted(t.child_frame_id for t in m.transforms)),
                                 latched)
    node.create_subscription(Clock, "/clock", lambda m: got["clock"].append(stamp(m.clock)), 10)
    def dump():  # what has arrived so far, replaced atomically (the test polls it)
        with open(out_path + ".tmp", "w") as f:
            json.dump(got, f)
        os.replace(out_path + ".tmp", out_path)

    print("ready", flush=True)
    end = time.monotonic() + duration  # a safety limit: the test stops the probe by creating stop_path
    next_dump = 0.0
    while time.monotonic() < end and not os.path.exists(stop_path):
        rclpy.spin_once(node, timeout_sec=0.01)
        if time.monotonic() >= next_dump:
            dump()
            next_dump = time.monotonic() + 0.2
    dump()
    node.destroy_node()
    rclpy.shutdown()
""")


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = write_nuscenes_fixture(tmp_path_factory.mktemp("ns"), duration_s=2.0, with_lidar=False, with_occ3d=False)
    out = tmp_path_factory.mktemp("bags")
    assert convert_main([str(root), "--version", VERSION, "--out", str(out), "--quiet"]) == 0
    return out / "scene-0001"


def ros_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(lease_domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


class Probe:
    """A subscriber process on the replay's topics; it records until :meth:`stop` (or 60 s), and its record so
    far can be read while it runs (:meth:`received`). Waiting on what arrived, not on sleeps, keeps these
    tests right on a loaded machine, where the replay's start-up alone can take seconds."""

    def __init__(self, tmp_path: Path, env: dict[str, str]) -> None:
        script = tmp_path / "probe.py"
        script.write_text(SUBSCRIBER)
        self.out, self.stop_file = tmp_path / "probe.json", tmp_path / "probe.stop"
        self.proc = subprocess.Popen([sys.executable, str(script), str(self.out), str(self.stop_file), "60"],
                                     env=env, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "ready"

    def received(self) -> dict:
        return json.loads(self.out.read_text()) if self.out.exists() else {"image": [], "info": [], "clock": []}

    def wait_for(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition(self.received()):
                return True
            time.sleep(0.1)
        return False

    def stop(self) -> dict:
        self.stop_file.touch()
        self.proc.wait(timeout=30)
        return self.received()


def looped(got: dict) -> bool:
    stamps = [s for s, _ in got["image"]]
    return any(b < a for a, b in zip(stamps, stamps[1:]))


def replay_cmd(bag: Path, *args: str, delay: float = 1.0) -> list[str]:
    return [sys.executable, "-m", "bags.replay", str(bag), "--delay", str(delay), *args]


def rate_ratio(received: list[list[float]]) -> float:
    """Wall time per second of stamps over one pass: the median of the slopes between every two messages
    (Theil-Sen), so that one message the probe took late on a loaded machine (the first one, delivered as the
    subscription matched, measured 0.435 at --rate 2 from the end points alone) does not move it."""
    stamps = np.array([r[0] for r in received], dtype=np.float64) * 1e-9
    walls = np.array([r[1] for r in received], dtype=np.float64)
    i, j = np.triu_indices(len(stamps), k=1)
    ds = stamps[j] - stamps[i]
    keep = ds > 0
    return float(np.median((walls[j] - walls[i])[keep] / ds[keep]))


def test_replay_timing_and_latched_tf_static(bag: Path, tmp_path: Path) -> None:
    env = ros_env()
    probe = Probe(tmp_path, env)
    # 3 s for discovery before the first (best-effort) image: on a loaded machine 1 s lost up to half of them
    replay = subprocess.run(replay_cmd(bag, "--clock", delay=3.0), env=env, cwd=REPO, capture_output=True, text=True,
                            timeout=30)
    assert replay.returncode == 0, replay.stderr
    time.sleep(0.5)  # the last messages in flight
    got = probe.stop()
    assert len(got["image"]) >= 20, "too few camera messages received"
    ratio = rate_ratio(got["image"])
    print(f"replay timing ratio at --rate 1: {ratio:.3f} over {len(got['image'])} images")
    assert 0.9 <= ratio <= 1.1
    assert [s for s, _ in got["image"]] == sorted(s for s, _ in got["image"])  # stamps as recorded
    if importlib.util.find_spec("tf2_msgs") is not None:
        assert got["tf_static"] and "cam_front" in got["tf_static"][0]  # latched, received after discovery
    else:
        assert "skipping /tf_static" in replay.stderr and "tf2_msgs" in replay.stderr
    assert got["clock"] and got["clock"] == sorted(got["clock"])
    assert rate_ratio(got["info"]) == pytest.approx(ratio, rel=0.1)


def test_replay_fast_loop_and_ctrl_c(bag: Path, tmp_path: Path) -> None:
    env = ros_env()
    probe = Probe(tmp_path, env)
    replay = subprocess.Popen(replay_cmd(bag, "--rate", "2", "--loop", "--topics", "/cam_front/image_raw/compressed",
                                         delay=3.0),
                              env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # a few messages of the second pass, then Ctrl-C mid-pass
    probe.wait_for(lambda got: looped(got) and len(got["image"]) >= 3 + max(
        i for i in range(1, len(got["image"])) if got["image"][i][0] < got["image"][i - 1][0]), 40.0)
    replay.send_signal(signal.SIGINT)
    _, err = replay.communicate(timeout=10)
    assert replay.returncode == 0, err
    assert "Traceback" not in err
    got = probe.stop()
    stamps = [s for s, _ in got["image"]]
    jumps = [i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1]]
    assert jumps, "the loop did not start over"
    first_pass = got["image"][: jumps[0]]
    ratio = rate_ratio(first_pass)
    print(f"replay timing ratio at --rate 2: {ratio:.3f} (expected 0.5)")
    assert 0.45 <= ratio <= 0.55
    assert got["info"] == [] and got["clock"] == []  # --topics filtered, no --clock


def test_replay_bad_input(bag: Path, tmp_path: Path) -> None:
    env = ros_env()
    res = subprocess.run([sys.executable, "-m", "bags.replay", str(tmp_path / "nope")], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 1 and "not a rosbag2 folder" in res.stderr
    res = subprocess.run([sys.executable, "-m", "bags.replay", str(bag), "--topics", "/nope"], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 1 and "/nope" in res.stderr
