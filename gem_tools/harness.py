"""Driving a real ``gem_node`` process from outside: the node as a subprocess on a private graph, a probe
node that publishes synthetic camera frames + odometry and listens to the outputs.

Used by the integration tests (``tests/test_ros_*.py``) and ``bench/node.py``. The synthetic inputs use
the rig of ``gem_core.data.synth.rig`` (the node's default extrinsics) at a small image size.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage

from gem_core.data.synth.rig import make_cameras
from gem_tools.domains import lease_domain_id
from gem_ros.conversions import ns_to_stamp
from gem_ros.topics import (BASE_FRAME, CAMERA_NAMES, ODOM_FRAME, ODOM_TOPIC, camera_info_topic,
                            compressed_image_topic, optical_frame_id)

REPO = Path(__file__).resolve().parents[1]

# A model small enough for fast CPU tests: SMALL with few Gaussians and small images, run by the node's
# runtime defaults (encoder_precision / encoder_runtime / network_runtime: auto / auto / torchscript, which
# differ by CPU). For the tests that check those defaults.
TINY_MODEL_DEFAULT_RUNTIME_ARGS = ("-p", "model_num_gaussians:=256", "-p", "model_image_size:=[64, 112]",
                                   "-p", "num_threads:=1", "-p", "max_markers:=50", "-p", "splat_backend:=torch",
                                   "-p", "output_grid:=[-16.0, 16.0, -16.0, 16.0, -1.0, 5.4, 0.8]")
# The same model on the reference runtimes (float32 PyTorch encoder, eager network): the same work on every CPU,
# and a start without the encoder's ONNX export and the network's trace (measured on an AVX2-only AMD EPYC: ready
# in 5.7 s instead of 9.3 s). A later "-p name:=value" overrides these (rcl keeps the last one).
TINY_MODEL_ARGS = (*TINY_MODEL_DEFAULT_RUNTIME_ARGS, "-p", "encoder_precision:=float32",
                   "-p", "encoder_runtime:=torch", "-p", "network_runtime:=eager")


def private_domain_id() -> int:
    """A ROS_DOMAIN_ID in 100..230 that no other process on this machine holds (a private graph for one test
    module or benchmark; :func:`gem_tools.domains.lease_domain_id`)."""
    return lease_domain_id()


def ros_env(domain_id: int) -> dict[str, str]:
    """The environment of a node on a private, localhost-only graph."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    return env


class NodeProcess:
    """``python -m gem_ros.node --ros-args <args>`` as a subprocess; output collected in a temp file.

    Use as a context manager; on exit it sends SIGINT, then SIGKILL if the node does not stop in time.
    """

    def __init__(self, domain_id: int, ros_args: tuple[str, ...] | list[str] = ()) -> None:
        self.log = tempfile.NamedTemporaryFile("w+", prefix="gem_node_", suffix=".log", delete=False)
        cmd = [sys.executable, "-m", "gem_ros.node", "--ros-args", *ros_args]
        self.proc = subprocess.Popen(cmd, cwd=str(REPO), env=ros_env(domain_id), stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def output(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text(errors="replace")

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGINT and wait; SIGKILL after ``timeout``. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        return self.proc.returncode

    def rss_kib(self) -> int | None:
        """VmRSS of the node process in KiB (Linux), None once it has exited."""
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        except FileNotFoundError:
            return None
        return None

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self.log.close()
        os.unlink(self.log.name)


class SyntheticCameras:
    """Camera frames + CameraInfo + odometry of an ego driving straight at ``speed`` m/s (synthetic rig).

    Args:
        width, height: source image size, pixels.
        speed: m/s along +x of the odom frame.
    """

    def __init__(self, width: int = 112, height: int = 64, speed: float = 5.0, seed: int = 0) -> None:
        self.cameras = make_cameras(width, height)
        self.width, self.height, self.speed = width, height, speed
        rng = np.random.default_rng(seed)
        self.base = [rng.integers(0, 255, (height, width, 3), dtype=np.uint8) for _ in self.cameras]

    def jpeg(self, cam: int, stamp_ns: int, size: tuple[int, int] | None = None) -> bytes:
        img = np.roll(self.base[cam], int(stamp_ns // 100_000_000) % self.width, axis=1)
        if size is not None:
            img = cv2.resize(img, (size[1], size[0]))
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
        if not ok:
            raise RuntimeError("OpenCV could not encode a JPEG")
        return buf.tobytes()

    def image_msg(self, cam: int, stamp_ns: int, data: bytes | None = None, fmt: str = "jpeg") -> CompressedImage:
        msg = CompressedImage(format=fmt)
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = optical_frame_id(CAMERA_NAMES[cam])  # REP 103
        msg.data = self.jpeg(cam, stamp_ns) if data is None else data
        return msg

    def info_msg(self, cam: int, stamp_ns: int) -> CameraInfo:
        c = self.cameras[cam]
        msg = CameraInfo(width=c.width, height=c.height, distortion_model="plumb_bob")
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = optical_frame_id(CAMERA_NAMES[cam])
        msg.k = [float(v) for v in c.intrinsic.reshape(-1)]
        msg.p = [float(c.intrinsic[0, 0]), 0.0, float(c.intrinsic[0, 2]), 0.0,
                 0.0, float(c.intrinsic[1, 1]), float(c.intrinsic[1, 2]), 0.0, 0.0, 0.0, 1.0, 0.0]
        return msg

    def odom_msg(self, stamp_ns: int, x: float | None = None) -> Odometry:
        msg = Odometry(child_frame_id=BASE_FRAME)
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = ODOM_FRAME
        msg.pose.pose.position.x = self.speed * stamp_ns * 1e-9 if x is None else x
        msg.pose.pose.orientation.w = 1.0
        msg.twist.twist.linear.x = self.speed
        return msg


class GraphProbe:
    """A node in its own rclpy context on ``domain_id``: publishes the node's inputs, records its outputs.

    Messages on subscribed topics are stored in ``self.received[topic]`` (list, arrival order) with their
    arrival time in ``self.arrival[topic]`` (time.monotonic()).
    """

    def __init__(self, domain_id: int, name: str = "gem_probe") -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list[Any]] = {}
        self.arrival: dict[str, list[float]] = {}
        self._cv = threading.Condition()
        self._stop = False
        self._clients: dict[tuple[type, str], Any] = {}
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self.image_pubs = [self.node.create_publisher(CompressedImage, compressed_image_topic(c),
                                                      qos_profile_sensor_data) for c in CAMERA_NAMES]
        self.info_pubs = [self.node.create_publisher(CameraInfo, camera_info_topic(c), qos_profile_sensor_data)
                          for c in CAMERA_NAMES]
        self.odom_pub = self.node.create_publisher(Odometry, ODOM_TOPIC, qos_profile_sensor_data)
        self._spinner.start()

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def subscribe(self, msg_type: type, topic: str, depth: int = 50) -> None:
        def store(msg: Any, topic: str = topic) -> None:
            with self._cv:
                self.received.setdefault(topic, []).append(msg)
                self.arrival.setdefault(topic, []).append(time.monotonic())
                self._cv.notify_all()
        self.received.setdefault(topic, [])
        self.arrival.setdefault(topic, [])
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(msg_type, topic, store, qos)

    def subscribe_diagnostics(self) -> None:
        self.subscribe(DiagnosticArray, "/diagnostics")

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``predicate()`` (evaluated under the receive lock) holds; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(timeout=min(left, 0.1))
        return True

    def count(self, topic: str) -> int:
        return len(self.received.get(topic, []))

    def wait_for_inputs_matched(self, timeout: float) -> bool:
        """Wait until the node subscribes to every camera, camera-info and odometry topic."""
        pubs = [*self.image_pubs, *self.info_pubs, self.odom_pub]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in pubs):
                return True
            time.sleep(0.05)
        return False

    def call(self, srv_type: type, name: str, request: Any, timeout: float) -> Any:
        """Call a service (waiting for it first); returns the response or raises TimeoutError.

        The client is made once per (type, name) and kept, as a real caller keeps it: a new client's
        discovery (tens of ms) is not part of a call's latency. The answer is waited for on an Event set by
        the future, not by polling.
        """
        key = (srv_type, name)
        client = self._clients.get(key)
        if client is None:
            client = self._clients[key] = self.node.create_client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {name} did not appear within {timeout} s")
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _: done.set())
        if not done.wait(timeout):
            client.remove_pending_request(future)
            raise TimeoutError(f"service {name} did not answer within {timeout} s")
        return future.result()

    def publish_camera_infos(self, rig: SyntheticCameras, stamp_ns: int) -> None:
        """Publish every camera's CameraInfo (before the first frame: the node needs K to use an image)."""
        for cam, pub in enumerate(self.info_pubs):
            pub.publish(rig.info_msg(cam, stamp_ns))

    def publish_frame(self, rig: SyntheticCameras, stamp_ns: int, skip: tuple[int, ...] = (),
                      images: dict[int, CompressedImage] | None = None, odom: bool = True,
                      gap_s: float = 0.0) -> None:
        """Publish one synchronised frame: CameraInfo + image for each camera (not in ``skip``) and odometry.

        gap_s: wall time between two cameras' images (a real rig's cameras fire one after another; six large
        best-effort images sent back to back can overrun Fast DDS's shared-memory segment and be lost).
        """
        if odom:
            self.odom_pub.publish(rig.odom_msg(stamp_ns))
        for cam in range(len(self.image_pubs)):
            if cam in skip:
                continue
            if gap_s > 0 and cam:
                time.sleep(gap_s)
            self.info_pubs[cam].publish(rig.info_msg(cam, stamp_ns))
            msg = (images or {}).get(cam) or rig.image_msg(cam, stamp_ns)
            self.image_pubs[cam].publish(msg)

    def close(self) -> None:
        self._stop = True
        self._spinner.join(timeout=2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> GraphProbe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def diagnostic_values(msg: DiagnosticArray, name: str = "gem_node: pipeline") -> dict[str, str]:
    """The key/value pairs of one status of a DiagnosticArray (empty if absent)."""
    for status in msg.status:
        if status.name == name:
            return {kv.key: kv.value for kv in status.values}
    return {}


__all__ = ["TINY_MODEL_ARGS", "TINY_MODEL_DEFAULT_RUNTIME_ARGS", "private_domain_id", "ros_env", "NodeProcess",
           "SyntheticCameras", "GraphProbe", "diagnostic_values", "REPO"]
