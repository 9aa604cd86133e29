"""ament_python package gem_ros: the GEM node, the gem_core model library and the bag tools."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gem_ros"
TOOLS = {
    "gem-synth": "gem_core.synth_cli:main",
    "gem-train": "gem_core.train:main",
    "gem-eval": "gem_core.evaluate:main",
    "gem-nuscenes-to-bag": "bags.convert_nuscenes:main",
    "gem-replay": "bags.replay:main",
    "gem-bag-infer": "bags.infer:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["gem_core", "gem_core.*", "gem_ros", "gem_ros.*", "bags", "bags.*", "gem_tools", "gem_tools.*"]),
    package_data={"bags": ["sample/*.md"], "gem_ros": ["config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", ["gem_ros/config/gem_node.yaml"]),
        (f"share/{PACKAGE}/launch", ["launch/gem.launch.py"]),
        (f"share/{PACKAGE}", ["gem_ros/config/gem.rviz", "gem_ros/config/gem.foxglove.json"]),
        # the shipped model (gem_ros.params.shipped_checkpoint finds it here in an installed package)
        (f"share/{PACKAGE}/models", sorted(glob("models/*.pt") + glob("models/*.md"))),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="GEM for ROS 2 maintainers",
    maintainer_email="gem-ros@example.com",
    description="GEM for ROS 2: 4D semantic Gaussian occupancy forecasting and planning",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "gem_node = gem_ros.node:main",
            # ROS names (ros2 run gem_ros gem_replay ...); the hyphenated names below stay as aliases
            *(f"{name.replace('-', '_')} = {target}" for name, target in TOOLS.items()),
            *(f"{name} = {target}" for name, target in TOOLS.items()),
        ],
    },
)
