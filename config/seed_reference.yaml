# The seed note's reference tuning (seed-notes section 4), for reproducing its table on
# bags/seed_reference:
#   P0 = diag(0.04, 1e-6, 4e-4) per block, Q = diag(9e-6, 1e-6, 1e-6) per step (not scaled
#   by dt), R = diag(3.6e-5, 2.304e-3, 4 uT^2), Suh's third-order integrator.
# The note's switches are sign_flip and a_matrix_block; override them with -p, e.g.
#   estimator replay bags/seed_reference --params-file config/seed_reference.yaml \
#     -p sign_flip:=true -p a_matrix_block:=zero
# The /** key applies to the node whatever its name (attitude_estimator by default).
/**:
  ros__parameters:
    world_frame: nwu
    gravity: 9.805185
    sign_flip: false
    a_matrix_block: skew
    integrator: suh3
    # Per-step standard deviations, as the reference used Q: the attitude-error block is
    # 0.25 * gyro_noise^2 = 9e-6 (the process noise on q_e is -0.5 n_g).
    process_noise: per_step
    gyro_noise: 6.0e-3
    gyro_bias_noise: 1.0e-3
    accel_bias_noise: 1.0e-3
    # R: accelerometer variance 2.304e-3 (m/s^2)^2, magnetometer 4 uT^2 per axis.
    accel_noise: 0.048
    mag_noise: 2.0e-6
    # P0: q_e variance 0.04 (vector part ~ half the angle: 0.2 -> 0.4 rad of rotation),
    # gyro bias 1e-6 (rad/s)^2, accelerometer bias 4e-4 (m/s^2)^2.
    initial_attitude_sigma: 0.4
    initial_gyro_bias_sigma: 1.0e-3
    initial_accel_bias_sigma: 0.02
    use_mag: true
    # m = [23.482, 0, -40.850] uT in NWU: dip = atan2(40.850, 23.482) (60.108 deg, positive
    # downwards), strength = |m| = 47.118 uT.
    learn_magnetic_reference: false
    magnetic_dip: 1.049086237099282
    magnetic_field_strength: 4.7118221783085154e-05
    magnetic_declination: 0.0
