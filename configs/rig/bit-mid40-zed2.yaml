# The paper's detector UAV: Livox Mid-40 + ZED2 (left camera, rectified) + PX4/mavros.
# Numbers from the authors' public ROS node.
name: bit-mid40-zed2
description: Livox Mid-40 LiDAR and ZED2 left camera on a PX4 quadrotor (mavros poses)

topics:
  camera: /zed2/zed_node/left/image_rect_color
  camera_info: /zed2/zed_node/left/camera_info
  lidar: /livox/lidar
  pose: /mavros/local_position/pose
  velocity: /mavros/local_position/velocity_body
  imu: /mavros/imu/data
  target_pose: /vrpn_client_node/target/pose
  distractor_pose: /vrpn_client_node/distractor/pose

frames:
  world: map
  body: base_link
  lidar: livox_frame
  camera: zed2_left_camera_optical_frame

camera:
  model: PINHOLE            # rectified: no distortion
  width: 672
  height: 376
  params: [264.0, 263.7, 343.76, 183.88]   # fx, fy, cx, cy
  rate_hz: 10
  encoding: bgra8

lidar:
  model: livox-mid40
  fov_deg: 38.4             # circular field of view
  points_per_second: 100000
  scan_rate_hz: 100         # the paper's rate (the driver's default is 10)

extrinsics:
  # LiDAR -> camera optical frame (x right, y down, z forward). The LiDAR x axis
  # looks forward, about 11 degrees above the camera axis.
  T_cam_lidar:
    R: [[0.01010, -0.99880, 0.04791],
        [-0.19554, -0.04896, -0.97947],
        [0.98064, 0.00053, -0.19580]]
    t: [0.15531, -0.05984, 0.28375]
  # LiDAR -> body (FLU). Not published by the rig; identity by default.
  T_body_lidar:
    R: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    t: [0, 0, 0]

time_offsets:
  camera_ns: 0
  lidar_ns: 0
  pose_ns: 0
