# Candidate parameters for BROAD (myon aktos-t IMU, 285.714 Hz, ENU aligned to magnetic north).
# One file for 9D and 6D (6D: -p use_mag:=false). Scored by benchmarks/broad_eval.py:
#   9D 1.43 1.92 0.90 1.19 2.12, mean 1.51 deg (VQF 1.91); 6D 0.89 1.63 1.52 0.97 5.42,
#   mean 2.09 deg (VQF 1.95), trials 02 07 15 24 30 (benchmarks/broad_results.md).
# Noise values are those of a 285.714 Hz sample stream; accel_noise is large on purpose (the
# world-frame low-pass of the specific force carries the tilt), the accelerometer bias is
# frozen (it absorbs external acceleration on fast translation otherwise).
/**:
  ros__parameters:
    world_frame: enu
    gravity: 9.81
    gyro_step_rate: latest
    gyro_noise: 5.0e-3
    gyro_bias_noise: 1.0e-5
    accel_bias_noise: 0.0
    accel_noise: 10.0
    mag_noise: 2.0e-5
    initial_attitude_sigma: 0.1
    initial_heading_sigma: 0.02
    initial_gyro_bias_sigma: 0.01
    initial_accel_bias_sigma: 1.0e-6
    use_mag: true
    learn_magnetic_reference: true
    rest_detection: true
    rest_gyro_threshold: 0.05
    rest_accel_threshold: 0.5
    rest_min_duration: 1.0
    rest_filter_time_constant: 0.5
    zero_rate_noise: 0.01
    accel_lowpass_time_constant: 1.0
    adaptive_external_accel: false
    accel_nis_gate: 0.0
    mag_norm_tolerance: 0.05
    mag_dip_tolerance: 0.1
    mag_reference_time_constant: 30.0
    mag_disturbance_timeout: 0.0
