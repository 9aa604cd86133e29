"""The installable workspace: package metadata, the installed ROS layout, interfaces, and the ROS-freedom of
gem_core and of gem_ros's parameter list and ROS names."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PREFIX = pathlib.Path(sys.prefix)


@pytest.mark.parametrize("path", ["package.xml", "msg_defs/package.xml"])
def test_package_xml_passes_catkin_pkg_validation(path: str) -> None:
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(ROOT / path))
    pkg.validate()  # raises InvalidPackage on any problem
    assert pkg.name == {"package.xml": "gem_ros", "msg_defs/package.xml": "gem_msgs"}[path]


def test_installed_tree_has_ros_package_layout() -> None:
    index = PREFIX / "share/ament_index/resource_index/packages"
    assert (index / "gem_ros").is_file(), f"{index}/gem_ros missing: run make setup"
    assert (index / "gem_msgs").is_file()
    assert (index / "tf2_msgs").is_file(), "vendor/tf2_msgs (TFMessage for /tf) was not built"
    node = PREFIX / "lib/gem_ros/gem_node"
    assert node.is_file() and os.access(node, os.X_OK), f"{node} is not an executable"
    assert (PREFIX / "share/gem_ros/package.xml").is_file()


def test_interfaces_import_and_round_trip_through_cdr() -> None:
    from rclpy.serialization import deserialize_message, serialize_message

    from gem_msgs.msg import GaussianWorld
    from gem_msgs.srv import QueryOccupancy

    req = QueryOccupancy.Request(time_from_observation=1.37, classes=[4, 7], min_probability=0.3)
    back = deserialize_message(serialize_message(req), QueryOccupancy.Request)
    assert back.time_from_observation == pytest.approx(1.37)
    assert list(back.classes) == [4, 7]
    world = GaussianWorld(num_gaussians=2, means=[0.0, 1.0, 2.0, 3.0, 4.0, 5.0], class_names=["car"])
    back = deserialize_message(serialize_message(world), GaussianWorld)
    assert back.num_gaussians == 2 and list(back.means) == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    fields = QueryOccupancy.Response.get_fields_and_field_types()
    assert fields["occupancy"] == "sensor_msgs/PointCloud2"
    assert fields["planned_pose"] == "geometry_msgs/PoseStamped"


BLOCK_ROS = r"""
import importlib, importlib.abc, pkgutil, sys

BLOCKED = ("rclpy", "rosbags", "rosidl_runtime_py", "builtin_interfaces", "gem_msgs")

class BlockROS(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        if top in BLOCKED or top.endswith("_msgs") or top.endswith("_srvs"):
            raise ImportError(f"{name} is blocked: gem_core and gem_ros's ROS-free modules must not import ROS")
        return None

sys.meta_path.insert(0, BlockROS())
try:
    import rclpy  # noqa: F401
except ImportError:
    pass
else:
    raise SystemExit("rclpy import was not blocked")

import gem_core
names = [m.name for m in pkgutil.walk_packages(gem_core.__path__, "gem_core.")]
# gem_ros's ROS-free modules: the parameter list and the ROS names, which the bag tools import
names += ["gem_ros.params", "gem_ros.topics", "bags.topics"]
for name in names:
    importlib.import_module(name)
print(len(names), "modules")
"""


def test_ros_free_modules_import_where_rclpy_cannot_be_imported() -> None:
    out = subprocess.run([sys.executable, "-c", BLOCK_ROS], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "modules" in out.stdout


def test_make_setup_is_up_to_date_after_setup() -> None:
    """A second `make setup` does no work: make's question mode reports every stamp current."""
    out = subprocess.run(["make", "-q", "setup"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"make setup would rebuild something:\n{out.stdout}{out.stderr}"
