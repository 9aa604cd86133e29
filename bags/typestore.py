"""The rosbags typestore of the bag tools: ROS 2 Jazzy's types plus the project's gem_msgs.

gem_msgs types are registered from their ``.msg`` definition files, looked up first in the source tree
(``msg_defs/msg/`` beside this package) and then in an installed prefix (``share/gem_msgs/msg/`` under
any entry of ``AMENT_PREFIX_PATH`` or the running interpreter's prefix).
"""

from __future__ import annotations

import functools
import os
import re
import sys
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

GEM_MSGS_PACKAGE = "gem_msgs"
GEM_MSG_NAMES: tuple[str, ...] = ("GaussianWorld",)


def gem_msg_dirs() -> list[Path]:
    """Candidate folders holding gem_msgs ``.msg`` files, most specific first."""
    dirs = [Path(__file__).resolve().parents[1] / "msg_defs" / "msg"]
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    dirs += [Path(p) / "share" / GEM_MSGS_PACKAGE / "msg" for p in prefixes]
    return dirs


def find_msg_file(name: str) -> Path:
    """The ``.msg`` file of gem_msgs type ``name`` (e.g. ``"GaussianWorld"``).

    Raises:
        FileNotFoundError: no candidate folder holds it (the message lists the folders searched).
    """
    searched = gem_msg_dirs()
    for folder in searched:
        path = folder / f"{name}.msg"
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"gem_msgs/msg/{name}.msg not found; searched {', '.join(str(d) for d in searched)}")


_MSGTYPE = re.compile(r"[A-Za-z][A-Za-z0-9_]*/msg/[A-Za-z][A-Za-z0-9_]*")


def is_known_msgtype(msgtype: str) -> bool:
    """Whether ``msgtype`` ("pkg/msg/Name") is a message of ROS 2 Jazzy's typestore or of gem_msgs.

    A bag names its connections' types itself; only such known types may become Python imports (a bag
    must not make a tool import an arbitrary installed module).
    """
    return isinstance(msgtype, str) and _MSGTYPE.fullmatch(msgtype) is not None and msgtype in bag_typestore().fielddefs


@functools.lru_cache(maxsize=1)
def bag_typestore() -> Typestore:
    """ROS 2 Jazzy typestore with ``gem_msgs/msg/*`` registered (cached; treat as read-only)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in GEM_MSG_NAMES:
        path = find_msg_file(name)
        types.update(get_types_from_msg(path.read_text(encoding="utf-8"), f"{GEM_MSGS_PACKAGE}/msg/{name}"))
    store.register(types)
    return store


__all__ = ["bag_typestore", "is_known_msgtype", "find_msg_file", "gem_msg_dirs", "GEM_MSGS_PACKAGE", "GEM_MSG_NAMES"]
