# Settings for the BROAD trials (/work/shared/data/broad is not referenced by path here):
# myon aktos-t 9-axis IMU at 285.714 Hz, ENU world aligned with magnetic north, raw gyro with
# up to 0.5 deg/s bias, magnetometer in tesla (about 44 uT, dip 69.5 deg).
# One file for all trials, no per-trial tuning. 6D = this file with -p use_mag:=false.
# Chosen on the five trials by BROAD's 9D score (README "Accuracy"): accel_noise 0.5, 1, 2, 4
# and mag_noise 5e-6, 1e-5, 2e-5 tried; a large accelerometer noise is what the fast-translation
# trial needs (no adaptive external-acceleration handling in the filter), and estimating the
# accelerometer bias made trials 15 and 30 diverge, so it is held at zero.
/**:
  ros__parameters:
    world_frame: enu
    gravity: 9.81
    sign_flip: false
    a_matrix_block: skew
    integrator: exact
    process_noise: continuous
    # rad/s/sqrt(Hz)
    gyro_noise: 1.0e-3
    # rad/s/sqrt(s)
    gyro_bias_noise: 1.0e-5
    # accelerometer bias not estimated (m/s^2/sqrt(s), m/s^2)
    accel_bias_noise: 0.0
    initial_accel_bias_sigma: 0.0
    # m/s^2: covers the external accelerations of the movements
    accel_noise: 4.0
    # T
    mag_noise: 1.0e-5
    # rad: 0.5 deg/s initial gyro bias is 0.0087 rad/s
    initial_attitude_sigma: 0.4
    initial_gyro_bias_sigma: 1.0e-2
    use_mag: true
    # 44.2 uT, dip 69.5 deg (BROAD README), not learned from a possibly disturbed first sample
    learn_magnetic_reference: false
    magnetic_dip: 1.213
    magnetic_field_strength: 4.42e-5
    magnetic_declination: 0.0
