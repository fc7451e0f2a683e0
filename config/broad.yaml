# Settings for the BROAD trials (../shared/data/broad): myon aktos-t 9-axis IMU at 285.714 Hz,
# ENU world aligned with magnetic north, raw gyro (bias up to 0.5 deg/s), magnetometer in tesla
# (about 44 uT, dip 69.5 deg). One file for all trials and both modes, no per-trial tuning:
# 6D = this file with -p use_mag:=false (heading-aligned score).
# What carries the accuracy (before/after table in benchmarks/broad_results.md):
# - rest detection + zero-rate update on the gyro bias (the trials start with 26-45 s of rest);
# - a 1 s low-pass of the specific force in the world frame with a large accel_noise, so that
#   external accelerations average out instead of tilting the estimate; the noise follows the
#   conditions: 3 m/s^2 when the accelerometer is quiet, plus 0.5^2 times the (1-s low-passed)
#   power of the specific force about its world-frame low-pass (accel_external_gain), so the
#   rotation trials trust it more and the translation trials less than one constant would.
#   Measured on the ten against accel_noise 5 alone (benchmarks/broad_results.md, issue 17):
#   9D 2.96 -> 2.86, 6D 2.59 -> 2.57, BROAD inclination 0.905 -> 0.859; accel_noise 3 without
#   the gain: 9D 2.87 but 6D 2.68 (the translation trials 10, 15 tilt);
# - a tilt random walk proportional to the rotation rate, (0.0025 |w|)^2 rad^2/s about the
#   horizontal axes (gyro_rate_noise, issue 17): the gyro's scale-factor and misalignment
#   errors (0.2-1.3 % on these trials, fitted against the ground truth) tilt the estimate in
#   proportion to the rotation, so the accelerometer is trusted more while the sensor turns
#   fast and less when it is still or translating; with accel_noise 4 (3 before) measured on
#   the ten (README "Tilt ..."): 9D 1.603 -> 1.480, 6D 2.568 -> 2.530, BROAD inclination
#   0.860 -> 0.732 (08: 2.10 -> 1.36, 30: 1.57 -> 1.17);
# - the IMU's delay: the gyro lags the optical ground truth's rate by 4.0-4.2 ms on all ten
#   trials (benchmarks/gyro_lag.py), the accelerometer as much: gyro_delay integrates the rate
#   of 4.1 ms later, accel_delay turns the accelerometer into the world frame with the attitude
#   of 4.1 ms earlier (issue 17): 9D 1.475 -> 1.39, 6D 2.532 -> 2.39, BROAD inclination
#   0.732 -> 0.537; with one of the two alone the estimate's tilt lags or leads the turn;
# - the NIS gate off (accel_nis_gate 0; the default 30 gave the same scores at accel_noise 5);
# - the accelerometer bias frozen (it absorbs external acceleration on fast translation);
# - the magnetic reference learned as a running mean of undisturbed samples, and updates that
#   disagree with it in norm (5 %) or dip (0.175 rad = VQF's 10 deg; 0.1 before) skipped (a
#   magnet near the sensor);
# - a new reference only from a field that kept its norm and dip for 20 s while the body
#   turned at 20 deg/s or more (VQF's rule, mag_new_field_time: the package default; never
#   triggers on the ten trials). The deprecated mag_disturbance_timeout (20 s before) is off:
#   it adopted the magnet attached to the sensor on trial 32 three times (14.6 deg, 1.8 now);
# - while samples are rejected the heading variance grows by 0.005^2 rad^2 per second
#   (mag_rejected_heading_noise), so that the magnetometer pulls the heading back after a
#   disturbance (trial 08: 4.4 -> 4.0 deg) and the published covariance stays honest.
# - the published covariance (issue 17): the tilt part of orientation_covariance times 0.13
#   (published_tilt_variance_scale; the filter's P, its gains and the estimate are unchanged):
#   accel_noise 4 stands in for external acceleration and the 1-s low-pass makes the samples'
#   errors correlated, so P's tilt variance is 3-15x the tilt error on every one of the ten.
#   0.13 is the ratio of the mean squared tilt error to the mean published tilt variance over
#   the ten (0.116-0.144 leaving one out). The heading part stays as P has it: its ratio is
#   0.05-2.9 per trial (a systematic error per trial, which no innovation or disturbance
#   measure followed over 5-10 s windows), pooled 0.76; a factor below 1 would make the
#   magnetically disturbed trials (26, 08, 30) more overconfident still. 9D: in the 95 % band
#   0.717 -> 0.896 on average, trace ratio 0.53 -> 0.89 (README "Tilt ...": per trial).
# - the gyro's scale factor, calibrated: the x and z readings times 1.0005 (gyro_scale_x,
#   gyro_scale_z; issue 13's 6D goal): without the magnetometer the heading drifts during
#   motion by 0.2-0.65 % of the rotation about the vertical (04, 08, 30), which no update
#   corrects. Chosen from a grid of x, z in 1 .. 1.001 (benchmarks/gyro_scale_eval.py) as the
#   point that lowers the 6D mean without raising the 9D or inclination mean: 6D 2.389 ->
#   2.111, 9D 1.394 -> 1.387, BROAD inclination 0.537 -> 0.533 (30 loses: 9D 2.05 -> 2.48);
#   leave-one-out over the grid 6D 2.143, 9D 1.486, inclination 0.547. The y axis is left at
#   1: a larger y reading made the 6D heading worse wherever it mattered (y 1.004: 6D 2.97).
# - the published covariance's gyro scale term (issue 17; the filter, its P and the estimate
#   are unchanged): the scale error the calibration leaves is 0.05-0.4 % per trial (the 6D
#   heading error is s times the net rotation about the vertical, residual 0.2-1.2 deg), so
#   0.003^2 times the attitude's sensitivity to it (propagated with the rate, corrected by
#   every update) is added (published_gyro_scale_sigma), and the heading part of P is halved
#   (published_heading_variance_scale 0.5: P's heading variance, mag_noise 2e-5 T, is above
#   the squared error on seven of the ten, 1.3x pooled; the term now covers the fast trials
#   that a factor below 1 made overconfident). Chosen on a grid (sigma 0-0.004, factor 0.5 / 0.7 / 1) by the trials
#   meeting both honesty goals in 9D and 6D; leave-one-out picks the same point for every
#   trial. Met (>= 90 % in the 95 % band, trace ratio 0.5-2): 9D 3 -> 5, 6D 2 -> 4 of ten
#   (README "Tilt ...": per trial).
/**:
  ros__parameters:
    world_frame: enu
    gravity: 9.81
    gyro_step_rate: latest
    gyro_noise: 5.0e-3
    gyro_bias_noise: 1.0e-5
    accel_bias_noise: 0.0
    accel_noise: 4.0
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
    mag_dip_tolerance: 0.175
    mag_reference_time_constant: 30.0
    mag_disturbance_timeout: 0.0
    mag_new_field_time: 20.0
    mag_max_rejection_time: 0.0
    mag_rejected_heading_noise: 0.005
    accel_external_gain: 0.5
    gyro_rate_noise: 0.0025
    gyro_delay: 0.0041
    accel_delay: 0.0041
    published_tilt_variance_scale: 0.13
    gyro_scale_x: 1.0005
    gyro_scale_z: 1.0005
    published_heading_variance_scale: 0.5
    published_gyro_scale_sigma: 0.003
