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
#   published covariance (issue 17; the estimate is unchanged): the tilt variance times 1.8,
#     the heading variance times 0.09, each the ratio of the mean squared error to the mean
#     published variance of that part on this bag (the rule of config/broad.yaml; in-sample):
#     the frozen bias (the sensor's is 0.04-0.05 m/s^2, 0.3 deg of tilt) is not in P, so P's
#     tilt variance is 1.8x too small, and the heading's 11x too large (gyro_noise and
#     mag_noise are the defaults, 4-5x this sensor's). Full attitude: mean NEES 3.89 -> 2.97,
#     trace ratio 0.25 -> 0.99, in the 95 % band 0.861 -> 0.885 (the errors are not Gaussian:
#     2.5 / 0.1 reach 0.919 with a trace ratio of 0.76, by overstating the tilt).
/**:
  ros__parameters:
    world_frame: ned
    accel_noise: 1.0
    accel_bias_noise: 0.0
    initial_accel_bias_sigma: 1.0e-6
    published_tilt_variance_scale: 1.8
    published_heading_variance_scale: 0.09
