# Parameters for bags/auv_waves (the AUV scenario of `estimator simulate auv`), used by
# `make run` (the Makefile picks config/<bag name>.yaml when it exists). Everything not set
# here keeps its default (config/estimator.yaml lists them all).
#   world_frame: the scenario's world is North-East-Down.
#   accel_noise: the waves', the surge's and the heave's accelerations are not gravity; with
#     the default 0.05 m/s^2 the filter trusts the accelerometer too much (replay RMSE 8.7 deg).
#   accelerometer bias frozen: with heave and wave motion together the bias estimate absorbs
#     the vertical acceleration (it drifted to ~1 m/s^2) and tilts the estimate.
# Chosen on this bag itself (in-sample), replay RMSE (total / inclination / heading, deg):
#   accel_noise 0.3, bias estimated: 1.465 / 0.751 / 1.258
#   accel_noise 0.3, bias frozen:    1.137 / 0.697 / 0.899
#   accel_noise 1.0, bias frozen:    0.801 / 0.648 / 0.470   <- this file
#   published covariance (issue 17; the estimate is unchanged): the tilt variance times 2.5, the
#     heading variance times 0.1, also in-sample: the frozen bias (the sensor's is 0.04-0.05
#     m/s^2, 0.3 deg of tilt) is not in P, so P's tilt variance is 1.8x too small, and the
#     heading's 11x too large (mag_noise and gyro_noise are the defaults, above this sensor's);
#     full attitude in the 95 % band 0.861 -> 0.919, trace ratio 0.25 -> 0.76 (tilt 1.77 ->
#     0.71, heading 0.09 -> 0.91); 2-3 / 0.08-0.12 all give 0.88-0.93 and 0.64-0.95.
/**:
  ros__parameters:
    world_frame: ned
    accel_noise: 1.0
    accel_bias_noise: 0.0
    initial_accel_bias_sigma: 1.0e-6
    published_tilt_variance_scale: 2.5
    published_heading_variance_scale: 0.1
