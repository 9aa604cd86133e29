# Default parameters of gem_node (ros2 run gem_ros gem_node --ros-args --params-file <this file>).
gem_node:
  ros__parameters: {}
