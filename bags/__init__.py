"""Bag tools: nuScenes -> rosbag2 (`convert_nuscenes`), live replay (`replay`), offline inference (`infer`).

Shared pieces: `topics` (default names), `messages` (message <-> numpy), `typestore` (rosbags types +
gem_msgs), `bag_writer` (atomic bag writing), `ego_motion` (odometry from ego poses), `nuscenes_scene` (a
scene's streams), `make_sample`. `infer` synchronises cameras and keeps the history with the live node's
`gem_core.ingest.sync` (ROS-free).
"""
