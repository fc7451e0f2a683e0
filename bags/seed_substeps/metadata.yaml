rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    scenario.accel_bias_initial: '[0.0, 0.0, 0.0]'
    scenario.conventions: ground truth = orientation of imu_link in world, x y z
      w; accel = specific force (+g up at rest); gyro rad/s raw (bias not 
      removed); magnetic field T
    scenario.description: 'Seed note reference scenario (seed-notes section 4): 50
      Hz, NWU, still 0-50 s, w_x to 2 rad/s 50-70 s, w_y to 1 rad/s 80-100 s, w_z
      to 1 rad/s 110-130 s, all axes 11-17 rad/s 140-170 s, still to 200 s; truth:
      fine integration of the continuous rate, 20 exact-exponential sub-steps per
      sample.'
    scenario.dt_s: '0.02'
    scenario.g_world: '[0.0, 0.0, 9.805185]'
    scenario.generator: estimator.simulate
    scenario.gyro_bias_initial: '[-0.019, 0.013, -0.006]'
    scenario.m_world_t: '[2.3482e-05, 0.0, -4.085e-05]'
    scenario.name: seed
    scenario.noise_std: '{"gyro": 0.006, "accel": 0.048, "mag": 2e-06}'
    scenario.params: '{"substeps": 20, "rate_profile": "estimator.simulate.seed_rate",
      "mag_rate_hz": 50.0}'
    scenario.seed: '0'
    scenario.truth_mode: substeps
    scenario.world_frame: nwu
  duration:
    nanoseconds: 199980000000
  files:
  - duration:
      nanoseconds: 199980000000
    message_count: 30000
    path: seed_substeps.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 30000
  relative_file_paths:
  - seed_substeps.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 10000
    topic_metadata:
      name: /imu/data_raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 10000
    topic_metadata:
      name: /imu/mag
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/MagneticField
      type_description_hash: 
        RIHS01_e80f32f56a20486c9923008fc1a1db07bbb273cbbf6a5b3bfa00835ee00e4dff
  - message_count: 10000
    topic_metadata:
      name: /ground_truth/pose
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  version: 9
