"""Bag tools: nuScenes -> rosbag2 (`convert_nuscenes`), live replay (`replay`), offline inference (`infer`).

Shared pieces: `topics` (default names), `messages` (message <-> numpy), `typestore` (rosbags types +
gem_msgs), `bag_writer` (atomic bag writing), `sync` (camera synchroniser and keyframe history),
`ego_motion` (odometry from ego poses), `nuscenes_scene` (a scene's streams), `make_sample`.
"""
