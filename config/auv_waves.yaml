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
/**:
  ros__parameters:
    world_frame: ned
    accel_noise: 1.0
    accel_bias_noise: 0.0
    initial_accel_bias_sigma: 1.0e-6
