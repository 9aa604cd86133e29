"""gem-replay: publish a rosbag2 into the live ROS graph at its recorded timing.

Messages are published as the raw CDR bytes stored in the bag (``Publisher.publish`` of rclpy Jazzy
accepts ``bytes`` and hands them to ``publish_raw``), so nothing is deserialised on the way; header
stamps therefore go out exactly as recorded. With ``--loop`` the bag starts over at its end and the
stamps jump backwards (consumers must handle that, as after a ``ros2 bag play --loop``).
A topic whose message package has no Python interface installed (tf2_msgs is not on PyPI) is skipped
with a warning, unless it was asked for with ``--topics``, which is then an error.

QoS per topic (:func:`topic_qos`): ``/tf_static`` reliable + transient local, depth 1 (latched);
images and point clouds best effort, depth 5 (sensor data; subscribe with ``qos_profile_sensor_data``);
everything else reliable, volatile, depth 10. ``--reliable`` makes every topic reliable.
``/clock`` (rosgraph_msgs/Clock, for ``use_sim_time``) is published with ``--clock`` at each message
and at ``--clock-rate`` Hz while waiting.

Example:
    gem-replay bags_out/scene-0061 --rate 0.5 --loop --clock
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

from bags.topics import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, POINTCLOUD2_TYPE
from gem_ros.topics import CLOCK_TOPIC, TF_STATIC_TOPIC
from bags.bag_reader import bag_messages, open_bag
from bags.typestore import is_known_msgtype

SENSOR_TYPES = frozenset({COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, POINTCLOUD2_TYPE})
LATCHED_TOPICS = frozenset({TF_STATIC_TOPIC})


def topic_qos(topic: str, msgtype: str, force_reliable: bool = False) -> QoSProfile:
    """The publisher QoS of a bag topic (see the module docstring)."""
    if topic in LATCHED_TOPICS:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if msgtype in SENSOR_TYPES and not force_reliable:
        return qos_profile_sensor_data
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``"pkg/msg/Name"`` (imports ``pkg.msg``), for known types only.

    The type comes from the bag: only a message of the typestore (ROS 2 Jazzy + gem_msgs,
    :func:`bags.typestore.is_known_msgtype`) is imported; any other name is refused before an import.

    Raises:
        ImportError: the type is not a known message type, or its Python interface is not installed (the
            message names the type).
    """
    if not is_known_msgtype(msgtype):
        raise ImportError(f"cannot publish {msgtype!r}: not a message type of ROS 2 Jazzy or gem_msgs (only those "
                          "are imported)")
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f"cannot publish {msgtype}: its Python interface {pkg}.{kind}.{name} is not importable "
                          f"({exc})") from exc


@dataclass(frozen=True)
class ReplayOptions:
    """How a bag is played.

    Attributes:
        rate: playback speed factor (> 0); 2.0 plays twice as fast.
        loop: start over at the end, until interrupted.
        start_offset_s: skip this much of the bag's beginning (latched topics before it still go out).
        topics: only these topics (all when empty).
        clock: publish /clock (bag time).
        clock_rate_hz: /clock rate while waiting between messages.
        delay_s: wait this long after creating the publishers (for discovery) before playing.
        force_reliable: publish every topic reliable.
    """

    rate: float = 1.0
    loop: bool = False
    start_offset_s: float = 0.0
    topics: tuple[str, ...] = ()
    clock: bool = False
    clock_rate_hz: float = 50.0
    delay_s: float = 0.0
    force_reliable: bool = False

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"--rate must be > 0, got {self.rate}")
        if self.start_offset_s < 0:
            raise ValueError(f"--start-offset must be >= 0 s, got {self.start_offset_s}")
        if not self.clock_rate_hz > 0:
            raise ValueError(f"--clock-rate must be > 0, got {self.clock_rate_hz}")


class BagPlayer:
    """Plays one bag through the publishers of ``node``.

    Args:
        node: the rclpy node to create publishers on.
        bag: rosbag2 folder (MCAP or sqlite3).
        opts: the replay options.

    Raises:
        ValueError: a requested topic is not in the bag, or no topic of it can be played.
        BagReadError: the bag is truncated or corrupt (also later, from :meth:`play`).
    """

    def __init__(self, node: Node, bag: Path, opts: ReplayOptions) -> None:
        self.node = node
        self.bag = bag
        self.opts = opts
        self.reader = open_bag(bag)
        known = {c.topic for c in self.reader.connections}
        missing = [t for t in opts.topics if t not in known]
        if missing:
            self.reader.close()
            raise ValueError(f"topic(s) {missing} not in bag {bag} (has {sorted(known)})")
        wanted = [c for c in self.reader.connections if not opts.topics or c.topic in opts.topics]
        self.skipped: dict[str, str] = {}  # topic -> why it is not played
        self.publishers = {}
        for c in wanted:
            try:
                cls = message_class(c.msgtype)
            except ImportError as exc:
                if opts.topics:  # asked for by name: an error
                    self.reader.close()
                    raise
                self.skipped[c.topic] = str(exc)
                node.get_logger().warning(f"skipping {c.topic}: {exc}")
                continue
            self.publishers[c.topic] = node.create_publisher(cls, c.topic,
                                                             topic_qos(c.topic, c.msgtype, opts.force_reliable))
        self.connections = [c for c in wanted if c.topic in self.publishers]
        if not self.connections:
            self.reader.close()
            raise ValueError(f"nothing to play in bag {bag}: every topic was skipped ("
                             + "; ".join(f"{t}: {why}" for t, why in sorted(self.skipped.items())) + ")")
        self.clock_pub = None
        if opts.clock:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, 10)
            self._clock_cls = Clock
        self.start_ns = self.reader.start_time + int(round(opts.start_offset_s * 1e9))
        self.published = 0

    def close(self) -> None:
        self.reader.close()

    def _messages(self) -> Iterator[tuple[str, int, bytes]]:
        for conn, ts, raw in bag_messages(self.reader, self.connections, self.bag):
            if ts < self.start_ns and conn.topic not in LATCHED_TOPICS:
                continue
            yield conn.topic, ts, bytes(raw)

    def _publish_clock(self, ns: int) -> None:
        if self.clock_pub is not None:
            msg = self._clock_cls()
            msg.clock.sec, msg.clock.nanosec = divmod(int(ns), 1_000_000_000)
            self.clock_pub.publish(msg)

    def _wait_until(self, wall_target: float, bag_ns_at: float, wall_start: float) -> None:
        """Sleep until ``wall_target`` (monotonic s), publishing /clock on the way when asked."""
        period = 1.0 / self.opts.clock_rate_hz
        while rclpy.ok():
            now = time.monotonic()
            remaining = wall_target - now
            if remaining <= 0:
                return
            if self.clock_pub is not None:
                try:
                    self._publish_clock(int(bag_ns_at + (now - wall_start) * self.opts.rate * 1e9))
                except Exception:  # the context was shut down meanwhile (see play_once)
                    if rclpy.ok():
                        raise
                    return
                time.sleep(min(period, remaining))
            else:
                time.sleep(min(0.05, remaining))

    def play_once(self) -> int:
        """Play the bag (from the start offset) once; returns the number of messages published."""
        count = 0
        wall_start = time.monotonic()
        for topic, ts, raw in self._messages():
            if not rclpy.ok():
                break
            play_ns = max(ts, self.start_ns)
            target = wall_start + (play_ns - self.start_ns) * 1e-9 / self.opts.rate
            self._wait_until(target, self.start_ns, wall_start)
            try:
                self._publish_clock(play_ns)
                self.publishers[topic].publish(raw)
            except Exception:  # rclpy's RCLError "publisher's context is invalid"
                if rclpy.ok():
                    raise
                break  # Ctrl-C / SIGTERM shut the context down between the ok() check and the publish
            count += 1
        self.published += count
        return count

    def play(self) -> None:
        """Play once, or forever with ``loop`` (until rclpy shuts down)."""
        if self.opts.delay_s > 0:
            time.sleep(self.opts.delay_s)
        while rclpy.ok():
            self.play_once()
            if not self.opts.loop:
                break
        if rclpy.ok():
            time.sleep(0.3)  # let the last messages leave before the publishers go


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gem-replay", description=__doc__.split("\n\n")[0])
    p.add_argument("bag", type=Path, help="rosbag2 folder")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default %(default)s)")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--topics", nargs="+", default=(), metavar="TOPIC", help="only these topics")
    p.add_argument("--clock", action="store_true", help="publish /clock (for use_sim_time)")
    p.add_argument("--clock-rate", type=float, default=50.0, metavar="HZ", help="/clock rate between messages")
    p.add_argument("--delay", type=float, default=0.0, metavar="S", help="wait S seconds before playing")
    p.add_argument("--reliable", action="store_true", help="publish every topic reliable")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        opts = ReplayOptions(rate=args.rate, loop=args.loop, start_offset_s=args.start_offset,
                             topics=tuple(args.topics), clock=args.clock, clock_rate_hz=args.clock_rate,
                             delay_s=args.delay, force_reliable=args.reliable)
    except ValueError as exc:
        print(f"gem-replay: error: {exc}", file=sys.stderr)
        return 2
    if not (args.bag / "metadata.yaml").is_file():
        print(f"gem-replay: error: {args.bag} is not a rosbag2 folder (no metadata.yaml)", file=sys.stderr)
        return 1
    rclpy.init()
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    node = Node("gem_replay")
    player: BagPlayer | None = None
    try:
        player = BagPlayer(node, args.bag, opts)
        player.play()
    except (ValueError, ImportError) as exc:
        print(f"gem-replay: error: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if player is not None:
            node.get_logger().info(f"published {player.published} messages")
            player.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
