"""Shared test settings: every test run gets its own DDS graph on this machine only."""

from __future__ import annotations

import os
import random

# A private ROS domain per test session (subprocesses inherit it) and localhost-only discovery, so
# tests never see or disturb another graph. Set before anything imports rclpy.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(100, 230)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
