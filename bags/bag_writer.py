"""Writing a rosbag2 so that a bag that looks complete is complete.

The bag is written to ``<out>/.<name>.partial/<name>/`` and renamed to ``<out>/<name>/`` only after the
writer has closed (metadata.yaml written). On any error the partial folder is removed, so a crash or
a bad input never leaves a bag behind that readers would accept.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from bags.messages import serialize
from gem_ros.topics import TF_STATIC_TOPIC
from gem_core.data.paths import UnsafePathError, safe_component
from bags.typestore import bag_typestore


def offered_qos(topic: str) -> Qos:
    """The QoS a bag topic was published with, as metadata.yaml's ``offered_qos_profiles`` records it.

    ``ros2 bag play`` republishes each topic with its recorded offer: ``/tf_static`` reliable + transient local
    (depth 1), so that late-joining transient-local subscribers (gem_node, RViz, tf2) still receive the
    extrinsics; every other topic reliable + volatile, depth 10, as a driver records it. Durations 0 = the
    middleware default (infinite).
    """
    zero = QosTime(sec=0, nsec=0)
    latched = topic == TF_STATIC_TOPIC
    return Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else 10, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)

STORAGE_PLUGINS: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


class AtomicBagWriter:
    """A rosbags Writer that appears under its final name only when closed successfully.

    Args:
        out_dir: folder to hold the bag.
        name: the bag's folder name (``<out_dir>/<name>``): one plain file name (a scene name from a dataset is
            data: ``../x``, ``/x``, ``.`` or ``""`` is refused with ValueError, nothing is created).
        storage: ``"mcap"`` or ``"sqlite3"``.
        overwrite: replace an existing ``<out_dir>/<name>`` (otherwise that is an error).
        compress: zstd chunk compression inside the MCAP file (MCAP only; readers decompress transparently).

    Use as a context manager; ``add_topic`` then ``write(topic, stamp_ns, msg)``.
    """

    def __init__(self, out_dir: str | Path, name: str, storage: Literal["mcap", "sqlite3"] = "mcap",
                 overwrite: bool = False, compress: bool = True) -> None:
        if storage not in STORAGE_PLUGINS:
            raise ValueError(f"storage must be one of {sorted(STORAGE_PLUGINS)}, got {storage!r}")
        safe_component(name, "bag name")  # UnsafePathError (a ValueError) before anything is touched
        self.out_dir = Path(out_dir)
        self.final_path = self.out_dir / name
        self.partial_root = self.out_dir / f".{name}.partial"
        self.overwrite = overwrite
        self.storage = storage
        self.compress = compress and storage == "mcap"
        self._writer: Writer | None = None
        self._connections: dict[str, Any] = {}
        self.message_counts: dict[str, int] = {}

    def __enter__(self) -> AtomicBagWriter:
        # The folder first, then the checks: a path through a folder that does not exist yet cannot be
        # checked (``out/../x`` does not "exist" until ``out`` does).
        self.out_dir.mkdir(parents=True, exist_ok=True)
        out = self.out_dir.resolve()
        if self.final_path.resolve().parent != out or self.partial_root.resolve().parent != out:
            raise UnsafePathError(f"output bag {self.final_path} is not directly inside {out}: refused")
        if os.path.lexists(self.final_path) and not self.overwrite:
            raise FileExistsError(f"output bag {self.final_path} exists already (pass --overwrite to replace it)")
        if self.partial_root.exists():  # left over by a killed run
            shutil.rmtree(self.partial_root)
        self.partial_root.mkdir()
        self._writer = Writer(self.partial_root / self.final_path.name, version=Writer.VERSION_LATEST,
                              storage_plugin=STORAGE_PLUGINS[self.storage])
        if self.compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        return self

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a topic of ``msgtype`` (e.g. ``"sensor_msgs/msg/Image"``); idempotent."""
        if topic not in self._connections:
            assert self._writer is not None, "AtomicBagWriter used outside its with-block"
            self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=bag_typestore(),
                                                                   offered_qos_profiles=[offered_qos(topic)])
            self.message_counts[topic] = 0

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Serialise ``msg`` (a typestore message) and write it at bag time ``stamp_ns``."""
        self.add_topic(topic, msg.__msgtype__)
        assert self._writer is not None
        self._writer.write(self._connections[topic], int(stamp_ns), serialize(msg))
        self.message_counts[topic] += 1

    def set_custom_data(self, key: str, value: str) -> None:
        """A string entry in metadata.yaml's ``custom_data``."""
        assert self._writer is not None
        self._writer.set_custom_data(key, value)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        writer, self._writer = self._writer, None
        try:
            if exc_type is None and writer is not None:
                writer.close()
                new = self.partial_root / self.final_path.name
                if os.path.lexists(self.final_path):
                    if not self.overwrite:  # appeared while writing: keep it, and say so
                        raise FileExistsError(f"output bag {self.final_path} appeared while writing; not replaced")
                    # Moved aside (into the partial folder, removed below) only once the new bag is complete.
                    self.final_path.rename(self.partial_root / (self.final_path.name + ".old"))
                new.rename(self.final_path)
            elif writer is not None:
                writer.abort()
        finally:
            shutil.rmtree(self.partial_root, ignore_errors=True)


__all__ = ["AtomicBagWriter", "STORAGE_PLUGINS", "offered_qos"]
