rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    scenario.accel_bias_initial: '[0.04, -0.03, 0.05]'
    scenario.conventions: ground truth = orientation of imu_link in world, x y z
      w; accel = specific force (+g up at rest); gyro rad/s raw (bias not 
      removed); magnetic field T
    scenario.description: 'AUV at sea, NED world: 100 Hz IMU, 25 Hz magnetometer (own
      stamps, +7 ms), wave roll ~4 deg and pitch ~2.5 deg (periods 5-11 s), turns
      of +45 deg (20-50 s) and -70 deg (70-100 s), surge 0-1.5-0.5-1.7 m/s, heave
      0.25 m; MEMS noise, gyro bias with random walk, accelerometer bias; field 48
      uT, dip 60 deg; analytic truth.'
    scenario.dt_s: '0.01'
    scenario.g_world: '[0.0, 0.0, -9.81]'
    scenario.generator: estimator.simulate
    scenario.gyro_bias_initial: '[0.004, -0.003, 0.0025]'
    scenario.m_world_t: '[2.4000000000000007e-05, 0.0, 4.1569219381653056e-05]'
    scenario.name: auv
    scenario.noise_std: '{"gyro": 0.0025, "accel": 0.02, "mag": 4e-07, "gyro_bias_walk":
      2e-05}'
    scenario.params: '{"duration_s": 120.0, "imu_rate_hz": 100.0, "mag_rate_hz": 25.0,
      "mag_offset_ns": 7000000, "dip_deg": 60.0, "field_t": 4.8e-05, "gravity": 9.81,
      "accel_bias": [0.04, -0.03, 0.05], "gyro_bias0": [0.004, -0.003, 0.0025]}'
    scenario.seed: '0'
    scenario.truth_mode: analytic
    scenario.world_frame: ned
  duration:
    nanoseconds: 119990000000
  files:
  - duration:
      nanoseconds: 119990000000
    message_count: 27000
    path: auv_waves.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 27000
  relative_file_paths:
  - auv_waves.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 12000
    topic_metadata:
      name: /imu/data_raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 3000
    topic_metadata:
      name: /imu/mag
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/MagneticField
      type_description_hash: 
        RIHS01_e80f32f56a20486c9923008fc1a1db07bbb273cbbf6a5b3bfa00835ee00e4dff
  - message_count: 12000
    topic_metadata:
      name: /ground_truth/pose
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  version: 9
