# Parameters for bags/auv_waves (the AUV scenario of `estimator simulate auv`), used by
# `make run` (the Makefile picks config/<bag name>.yaml when it exists). Everything not set
# here keeps its default (config/estimator.yaml lists them all).
#   world_frame: the scenario's world is North-East-Down.
#   accel_noise: the waves' and the surge's accelerations are not gravity; with the default
#     0.05 m/s^2 the filter trusts the accelerometer too much (replay RMSE 8.7 deg; 0.3 gives
#     1.5 deg, the value test/test_replay.py uses for this bag).
/**:
  ros__parameters:
    world_frame: ned
    accel_noise: 0.3
