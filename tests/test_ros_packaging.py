"""What a full ROS 2 install needs from the package: rosdep keys in package.xml, snake_case executables for
``ros2 run``, and the launch, RViz and Foxglove files installed to share/gem_ros (setup.py data_files)."""

from __future__ import annotations

import importlib.util
import json
import py_compile
import runpy
from pathlib import Path
from unittest import mock

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "launch" / "gem.launch.py"


def setup_kwargs() -> dict:
    """The keyword arguments setup.py hands to setuptools.setup (run with setup() replaced)."""
    captured: dict = {}
    with mock.patch("setuptools.setup", lambda **kw: captured.update(kw)), \
            mock.patch("sys.argv", ["setup.py", "--name"]):
        cwd = Path.cwd()
        try:
            import os
            os.chdir(ROOT)
            runpy.run_path(str(ROOT / "setup.py"), run_name="__main__")
        finally:
            os.chdir(cwd)
    return captured


def test_package_xml_lists_every_rosdep_key() -> None:
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(ROOT / "package.xml"))
    pkg.validate()
    keys = {d.name for d in pkg.build_depends + pkg.exec_depends + pkg.test_depends}
    assert {"rclpy", "gem_msgs", "tf2_msgs", "launch", "launch_ros", "ament_index_python", "rcl_interfaces",
            "python3-torch", "python3-rosbags-pip", "python3-numpy", "python3-opencv", "python3-yaml"} <= keys


def test_executables_have_ros_names_and_hyphenated_aliases() -> None:
    scripts = dict(s.split(" = ") for s in setup_kwargs()["entry_points"]["console_scripts"])
    for name in ("gem_node", "gem_replay", "gem_bag_infer", "gem_nuscenes_to_bag", "gem_synth", "gem_train",
                 "gem_eval"):
        assert name in scripts, name
        if name != "gem_node":
            assert scripts[name.replace("_", "-")] == scripts[name]


def test_launch_rviz_and_foxglove_files_are_installed() -> None:
    data = {dest: files for dest, files in setup_kwargs()["data_files"]}
    assert "launch/gem.launch.py" in data["share/gem_ros/launch"]
    assert {"gem_ros/config/gem.rviz", "gem_ros/config/gem.foxglove.json"} <= set(data["share/gem_ros"])
    for files in data.values():
        for f in files:
            assert (ROOT / f).is_file(), f
    rviz = yaml.safe_load((ROOT / "gem_ros/config/gem.rviz").read_text())
    displays = {d["Class"]: d for d in rviz["Visualization Manager"]["Displays"]}
    assert {"rviz_default_plugins/TF", "rviz_default_plugins/PointCloud2", "rviz_default_plugins/Path",
            "rviz_default_plugins/MarkerArray", "rviz_default_plugins/Image"} <= set(displays)
    topics = {d["Topic"]["Value"] for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert {"/gem_node/occupancy/t1000ms", "/gem_node/plan", "/gem_node/gaussian_markers"} <= topics
    assert len([t for t in topics if t.startswith("/cam_")]) == 6
    fox = json.loads((ROOT / "gem_ros/config/gem.foxglove.json").read_text())
    assert "/gem_node/occupancy/t3000ms" in fox["configById"]["3D!gem"]["topics"]
    assert len([k for k in fox["configById"] if k.startswith("Image!")]) == 6


def test_launch_file_builds_or_compiles_with_documented_arguments() -> None:
    py_compile.compile(str(LAUNCH), doraise=True)
    text = LAUNCH.read_text()
    readme = (ROOT / "README.md").read_text()
    for arg in ("params_file", "namespace", "use_sim_time", "bag", "rate", "loop"):
        assert f"    {arg} " in text, f"{arg} is not documented in the launch file's docstring"
        assert f"{arg}:=" in readme, f"{arg} is not documented in the README"
    if importlib.util.find_spec("launch_ros") is None:
        pytest.skip("launch_ros is not installed here (not on PyPI): the launch description was only compiled")
    module = runpy.run_path(str(LAUNCH))
    description = module["generate_launch_description"]()
    names = {a.name for a in description.get_launch_arguments()}
    assert names == {"params_file", "namespace", "use_sim_time", "bag", "rate", "loop"}
