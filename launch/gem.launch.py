"""``ros2 launch gem_ros gem.launch.py``: gem_node with its parameters file, optionally a bag replayed into it.

Arguments (``name:=value``):
    params_file   parameters YAML of gem_node (default: the installed share/gem_ros/config/gem_node.yaml)
    namespace     namespace of gem_node (default: empty; topics are then /gem_node/...)
    use_sim_time  true: gem_node follows /clock (set it with bag:=..., whose replay publishes /clock)
    bag           path of a converted rosbag2 folder; when given, gem_replay plays it with --clock
    rate          playback rate of the bag (default 1.0)
    loop          true: replay the bag in a loop (the node resets its history at each time jump)

Example: ``ros2 launch gem_ros gem.launch.py bag:=bags/sample/synth_sample rate:=0.25 use_sim_time:=true``
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackagePrefix

ARGUMENTS = {
    "params_file": "parameters YAML of gem_node",
    "namespace": "namespace of gem_node",
    "use_sim_time": "true: gem_node follows /clock",
    "bag": "rosbag2 folder to replay with --clock ('' = none)",
    "rate": "playback rate of the bag",
    "loop": "true: replay the bag in a loop",
}


def generate_launch_description() -> LaunchDescription:
    share = Path(get_package_share_directory("gem_ros"))
    defaults = {"params_file": str(share / "config" / "gem_node.yaml"), "namespace": "", "use_sim_time": "false",
                "bag": "", "rate": "1.0", "loop": "false"}
    args = [DeclareLaunchArgument(name, default_value=defaults[name], description=text)
            for name, text in ARGUMENTS.items()]
    cfg = {name: LaunchConfiguration(name) for name in ARGUMENTS}
    node = Node(package="gem_ros", executable="gem_node", name="gem_node", namespace=cfg["namespace"],
                parameters=[cfg["params_file"], {"use_sim_time": PythonExpression(["'", cfg["use_sim_time"],
                                                                                    "'.lower() == 'true'"])}],
                output="screen", emulate_tty=True)
    # gem_replay from the package's lib/ (where ros2 run finds it; it need not be on PATH), once or looping
    replay = PathJoinSubstitution([FindPackagePrefix("gem_ros"), "lib", "gem_ros", "gem_replay"])
    bag_given = ["'", cfg["bag"], "' != ''"]
    looping = ["'", cfg["loop"], "'.lower() == 'true'"]
    once = ExecuteProcess(cmd=[replay, cfg["bag"], "--clock", "--rate", cfg["rate"]], output="screen",
                          condition=IfCondition(PythonExpression([*bag_given, " and not ", *looping])))
    loop = ExecuteProcess(cmd=[replay, cfg["bag"], "--clock", "--loop", "--rate", cfg["rate"]], output="screen",
                          condition=IfCondition(PythonExpression([*bag_given, " and ", *looping])))
    return LaunchDescription([*args, node, once, loop])
