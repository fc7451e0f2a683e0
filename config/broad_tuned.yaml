# Tuned by `estimator tune --metric 9d --budget 64` on: 02_undisturbed_slow_rotation_B, 07_undisturbed_fast_rotation_B, 15_undisturbed_fast_translation_A, 24_disturbed_tapping_A, 30_disturbed_stationary_magnet_C
# mean 9D RMSE 2.519 deg (start) -> 2.351 deg (tuned)
/**:
  ros__parameters:
    world_frame: enu
    gravity: 9.81
    sign_flip: false
    a_matrix_block: skew
    integrator: exact
    process_noise: continuous
    gyro_noise: 0.0010363317950642693
    gyro_bias_noise: 7.159182717805008e-05
    accel_bias_noise: 0.0
    initial_accel_bias_sigma: 0.0
    accel_noise: 16.154056643139487
    mag_noise: 3.844319301880355e-05
    initial_attitude_sigma: 0.4
    initial_gyro_bias_sigma: 0.01
    use_mag: true
    learn_magnetic_reference: false
    magnetic_dip: 1.213
    magnetic_field_strength: 4.42e-05
    magnetic_declination: 0.0
