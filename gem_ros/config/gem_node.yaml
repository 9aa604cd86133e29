# Default parameters of gem_node (ros2 run gem_ros gem_node --ros-args --params-file <this file>).
# Generated from gem_ros/params.py (NodeParams): python -m gem_ros.params > gem_ros/config/gem_node.yaml
# (tests/test_node_params.py fails when this file is not what NodeParams gives).
gem_node:
  ros__parameters:
    # Camera image topics, one per camera in the model's camera order (front, front_right, front_left, back,
    # back_left, back_right). CompressedImage or Image per image_transport; with image_transport 'raw' these
    # defaults become /<channel>/image_raw.
    camera_topics:
      - /cam_front/image_raw/compressed
      - /cam_front_right/image_raw/compressed
      - /cam_front_left/image_raw/compressed
      - /cam_back/image_raw/compressed
      - /cam_back_left/image_raw/compressed
      - /cam_back_right/image_raw/compressed
    # sensor_msgs/CameraInfo topics, same order as camera_topics (K of the source image).
    camera_info_topics:
      - /cam_front/camera_info
      - /cam_front_right/camera_info
      - /cam_front_left/camera_info
      - /cam_back/camera_info
      - /cam_back_left/camera_info
      - /cam_back_right/camera_info
    # TF frame ids of the cameras' optical frames (REP 103: x right, y down, z forward), same order as
    # camera_topics; looked up on /tf_static as base_frame -> camera frame, chains composed (base_frame ->
    # cam_x -> cam_x_optical_frame). A frame whose name ends in _optical_frame but that is not published is
    # taken from its body name (bags of converter version 1).
    camera_frames:
      - cam_front_optical_frame
      - cam_front_right_optical_frame
      - cam_front_left_optical_frame
      - cam_back_optical_frame
      - cam_back_left_optical_frame
      - cam_back_right_optical_frame
    # Fallback base_frame -> camera transforms, 7 numbers per camera (x, y, z [m], qx, qy, qz, qw) in camera
    # order; replaced per camera by /tf_static when it arrives.
    camera_extrinsics: [
      1.700000, 0.020000, 1.510000, -0.500000, 0.500000, -0.500000, 0.500000,
      1.550000, -0.490000, 1.500000, -0.212631, 0.674380, -0.674380, 0.212631,
      1.520000, 0.490000, 1.510000, -0.674380, 0.212631, -0.212631, 0.674380,
      0.030000, 0.000000, 1.570000, -0.500000, -0.500000, 0.500000, 0.500000,
      1.040000, 0.480000, 1.560000, -0.696364, -0.122788, 0.122788, 0.696364,
      1.040000, -0.480000, 1.560000, -0.122788, -0.696364, 0.696364, 0.122788
    ]
    # 'compressed' (sensor_msgs/CompressedImage, JPEG/PNG) or 'raw' (sensor_msgs/Image: rgb8, bgr8, rgba8,
    # bgra8, mono8).
    image_transport: compressed
    # nav_msgs/Odometry topic: pose of base_frame in the odom frame.
    odom_topic: /odom
    # s: the odometry sample nearest to a frame's stamp must be at most this far away.
    odom_tolerance: 0.25
    # s: a frame waits for an odometry sample stamped at or after it (a keyframe for its LiDAR cloud too)
    # until a frame this much younger is complete; then it takes the nearest sample there is (no_odometry
    # without one). Bounds the frames held, not the latency.
    odom_wait: 1.0
    # m: odometry with |x|, |y| or |z| above this is rejected (odom_implausible).
    odom_max_position: 1000000.0
    # m/s: odometry implying a faster motion since the last accepted pose is rejected (odom_implausible; a
    # jump, not a drive).
    odom_max_speed: 70.0
    # rad/s: odometry implying a faster turn since the last accepted pose is rejected (odom_implausible).
    odom_max_yaw_rate: 3.0
    # s: rejected odometry that stays consistent with itself this long is a relocalisation: the history is
    # reset and the new poses are used (no forecast mixes poses from both sides of the jump).
    odom_relocalise_after: 1.0
    # sensor_msgs/PointCloud2 topic of a LiDAR (e.g. /lidar_top/points; float x, y, z fields, metres), used
    # only by a LiDAR-initialised model (a preset with anchor_init 'lidar', e.g. SMALL_LIDAR): each forecast
    # starts its anchors at the cloud nearest its newest keyframe (within lidar_tolerance; of the clouds
    # received when the forecast starts), moved into base_frame by the /tf_static transform of the cloud's
    # frame_id and into the ego frame at the keyframe by the odometry. Empty (default) = no LiDAR: the node
    # uses six cameras and odometry only. A LiDAR model without it, or without a cloud near the keyframe,
    # starts from its learned anchors; with a camera-only model the topic is not subscribed (a start-up
    # warning says so).
    lidar_topic: ''
    # s: a LiDAR cloud's stamp must be at most this far from the newest keyframe's stamp to start that
    # forecast's anchors.
    lidar_tolerance: 0.1
    # GEM checkpoint (.pt from gem-train). Empty = the shipped model models/gem_small_synth.pt when it exists
    # and the configuration is preset SMALL without overrides, else a randomly initialised model (outputs are
    # meaningless; a warning is logged).
    checkpoint: ''
    # Model configuration preset: PAPER, SMALL, GAUSSIANS_6400, GAUSSIANS_12800, UNIFIED_VELOCITY, FULL_4D,
    # PAPER_LIDAR, SMALL_LIDAR, SMALL_DEPTH, SMALL_DEPTH_ANCHORS.
    preset: SMALL
    # Override of the preset's number of Gaussians Q (0 = preset value).
    model_num_gaussians: 0
    # Override of the preset's network input size [H, W] pixels ([0, 0] = preset).
    model_image_size: [0, 0]
    # Torch device: 'cpu' or 'cuda' (optionally 'cuda:N').
    device: cpu
    # Image encoder compute dtype: 'auto' (bfloat16 on CPUs with AMX, else float32), 'float32' or 'bfloat16'.
    # The refiner, heads and splat always run in float32.
    encoder_precision: auto
    # What runs the image encoder: 'auto' (ONNX Runtime on a CPU without AMX when the encoder runs float32,
    # else PyTorch; the choice and its reason are in the start-up log and /diagnostics), 'torch' (the model's
    # encoder, run as network_runtime says) or 'onnxruntime' (float32, CPU; checked against PyTorch at
    # start-up).
    encoder_runtime: auto
    # How the network runs: 'torchscript' (encoder and refiner traced once at start-up, a few seconds, and
    # checked against eager; they then run in C++ without taking Python's GIL per op) or 'eager' (plain
    # PyTorch, the reference).
    network_runtime: torchscript
    # gem_core splat backend: 'auto' (the C++ CPU kernel when it builds, else torch), 'cpp' or 'torch'. The
    # kernel is compiled (once) at start-up.
    splat_backend: auto
    # Grid of the published clouds and the query service: [x_min, x_max, y_min, y_max, z_min, z_max,
    # voxel_size] metres; [0.0] = the model's grid (Occ3D 200x200x16, 0.4 m). A smaller or coarser grid makes
    # splatting cheaper.
    output_grid: [0.0]
    # torch.set_num_threads for CPU inference (0 = torch's default).
    num_threads: 0
    # s, sys.setswitchinterval of the gem_node process (0 = Python's default, 0.005). The compute thread gives
    # up and retakes the GIL around each Python-level torch call (slicing, splat set-up; every network op with
    # network_runtime 'eager'); with the executor's threads busy in Python each retake can wait up to this
    # long. Set by gem_node's main, not by a GemNode built in another process.
    python_switch_interval: 0.0001
    # Inferences between glibc malloc_trim calls, made after the clouds are out (0 = never; a no-op without
    # glibc). Each inference frees buffers whose sizes vary with the forecast, and glibc keeps freed pages in
    # its per-thread arenas: trimming returns them, so the resident size stays flat.
    memory_trim_every: 1
    # s after the observation: one occupancy topic ~/occupancy/tNNNNms per value, each inside (0, model
    # horizon].
    horizons: [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    # 'keyframe': run on each synchronised keyframe (keyframe_rate, on the camera stamps); 'fixed_rate': run
    # at inference_rate Hz (wall clock) on the newest synchronised frame.
    inference_trigger: keyframe
    # Hz of keyframes on the camera stamps (the model's history spacing is 1 / frame_dt).
    keyframe_rate: 2.0
    # Hz of the wall-clock timer when inference_trigger is 'fixed_rate'.
    inference_rate: 2.0
    # Ego frame id: output clouds, plan and markers are in it.
    base_frame: base_link
    # Frame id of the odometry pose (the frame output_frame may select).
    odom_frame: odom
    # Frame of the occupancy clouds and the query service's cloud, always at the observation stamp their
    # header carries: base_frame (default: the ego frame at the observation, the frame the plan is in; static
    # voxels stay put over the horizon, only moving objects move) or odom_frame (the same points moved by the
    # odometry pose at the observation). Either way TF draws every horizon where it belongs. Run-time: ros2
    # param set may change it.
    output_frame: base_link
    # s: the 6 camera stamps of a synchronised frame span at most this.
    sync_tolerance: 0.05
    # s of history kept (frames older than newest - history_length are dropped); must cover the model's
    # (num_history - 1) * frame_dt.
    history_length: 2.0
    # s: a history frame may be this far from its ideal time newest - k * frame_dt.
    history_tolerance: 0.1
    # Occupancy probability threshold of the published clouds and the default of the query service. Run-time:
    # ros2 param set may change it, in [0.0, 1.0].
    min_probability: 0.5
    # Splat approximation of the clouds and the query service: a Gaussian's contribution to a voxel below this
    # is left out (each voxel's occupancy moves by at most the sum of what is left out). At 0.05 the held-out
    # IoU / mIoU are no lower than exact (tools/min_alpha_study.py); 1/255 is 3D Gaussian Splatting's rule; 0
    # = exact, as gem-bag-infer and gem-eval. Run-time: ros2 param set may change it, in [0.0, 0.5].
    splat_min_alpha: 0.05
    # Publish ~/gaussians (gem_msgs/GaussianWorld) after each inference.
    publish_gaussians: true
    # Publish ~/gaussian_markers (visualization_msgs/MarkerArray). Run-time: ros2 param set may change it.
    publish_markers: true
    # Ellipsoids drawn: the top-N Gaussians by opacity (plus one velocity arrow each). Run-time: ros2 param
    # set may change it, in [0, 100000].
    max_markers: 500
    # Compute an occupancy cloud, ~/gaussians or ~/gaussian_markers only while the topic has subscribers (as
    # image_transport does); the plan, the diagnostics and the world kept for the query service are always
    # updated. false = always publish everything. Run-time: ros2 param set may change it.
    lazy_publishing: true
    # s a ~/query_occupancy call waits for the compute thread (which answers between the steps of an
    # inference) before it fails with a message saying so.
    query_timeout: 5.0
    # s (wall clock) without a message before a camera is reported stale.
    camera_timeout: 1.0
    # s (wall clock) since the kept world's newest frame was complete after which ~/query_occupancy answers
    # success = false with the age (cameras stale or unsynchronised, inference stuck) and /diagnostics reports
    # ERROR.
    max_world_age: 5.0
    # s: /diagnostics warns when an inference's outputs came later than this after its frame was complete.
    max_output_latency: 1.0
    # s: a stamp this far behind the newest one seen is a time jump backwards (e.g. a bag loop): the history
    # is reset.
    time_jump_threshold: 1.0
    # s between /diagnostics messages.
    diagnostics_period: 1.0
    # s of the past that /diagnostics levels judge (rejected inputs, output rate): a fault raises WARN and the
    # level returns to OK once this long has passed without it, as diagnostic_updater's windowed statuses do.
    diagnostics_window: 10.0
