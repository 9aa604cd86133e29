"""Shared test settings: every test process gets its own DDS graph on this machine only."""

from __future__ import annotations

import os

from gem_tools.domains import lease_domain_id

# A private ROS domain per test process (each pytest-xdist worker is one; subprocesses inherit it), leased so
# that no other process on the machine shares it, and localhost-only discovery, so tests never see or disturb
# another graph. Set before anything imports rclpy.
os.environ.setdefault("ROS_DOMAIN_ID", str(lease_domain_id()))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

# Under pytest-xdist (`-n N`) the workers share the machine's cores: each gets cores / N torch threads (at least
# one), and so do the processes it starts. More OpenMP threads than cores make every parallel torch op wait
# for descheduled threads (a 30-step training run measured 19 s alone, 230 s with three 2-thread workers).
if os.environ.get("PYTEST_XDIST_WORKER"):
    _threads = max(1, (os.cpu_count() or 1) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    os.environ["OMP_NUM_THREADS"] = str(_threads)
    import torch

    torch.set_num_threads(_threads)


# The longest modules first (each runs whole on one worker, --dist loadscope): the parallel run then ends when
# the short ones do, not with one long module started last (measured on 2 cores: each of these takes 25-60 s).
_LONG_MODULES = ("test_ros_frames", "test_shipped_model", "test_stream_identity", "test_train", "test_faults_node",
                 "test_ros_faults", "test_faults_bags", "test_ros_diagnostics", "test_faults_odometry",
                 "test_bags_replay", "test_node_params", "test_bags_infer")


def pytest_collection_modifyitems(config, items):  # noqa: ARG001 (pytest hook signature)
    rank = {name: i for i, name in enumerate(_LONG_MODULES)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: the rest keeps its order
