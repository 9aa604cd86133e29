"""Private ROS 2 graphs for tests and benchmarks: a ROS_DOMAIN_ID that no other process on this machine holds.

Tests run in parallel (pytest-xdist workers) and several test runs may share one machine; two of them on one
domain would see each other's topics. :func:`lease_domain_id` picks a random free domain in 100..230 and
holds an exclusive ``fcntl.flock`` on ``<tmp>/gem_ros_domains/<id>.lock`` for the rest of the process (the
kernel releases it when the process ends, however it ends), so no two living processes get the same one.
A process may lease several (one per test module); 131 domains are plenty for a 2-core machine.

Domains 100..230 keep clear of the default 0 and of the Linux limit (232: the ports of higher domains
overflow 65535).
"""

from __future__ import annotations

import fcntl
import os
import random
import tempfile
from pathlib import Path

__all__ = ["lease_domain_id", "DOMAIN_RANGE"]

DOMAIN_RANGE = range(100, 231)
"""ROS_DOMAIN_IDs handed out to private graphs."""

_held: dict[int, int] = {}  # domain -> file descriptor holding its lock (kept open for the process's life)


def _lock_directory() -> Path:
    path = Path(tempfile.gettempdir()) / "gem_ros_domains"
    path.mkdir(mode=0o777, exist_ok=True)
    return path


def lease_domain_id() -> int:
    """A ROS_DOMAIN_ID in :data:`DOMAIN_RANGE` that no other living process has leased; held until exit.

    Raises:
        RuntimeError: every domain of the range is held (131 live leases on one machine).
    """
    directory = _lock_directory()
    candidates = [d for d in DOMAIN_RANGE if d not in _held]
    random.SystemRandom().shuffle(candidates)
    for domain in candidates:
        fd = os.open(directory / f"{domain}.lock", os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held[domain] = fd
        return domain
    raise RuntimeError(f"no free ROS_DOMAIN_ID in {DOMAIN_RANGE.start}..{DOMAIN_RANGE.stop - 1}: "
                       f"every one is leased by another process ({directory})")
