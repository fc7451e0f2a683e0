# Default parameters of the attitude_estimator node and of `estimator replay`.
# Generated from estimator/settings.py by `python -m estimator.params`; do not edit by
# hand (test/test_params.py checks that it matches the settings).
/**:
  ros__parameters:
    # World (navigation) frame: enu (REP 103), ned or nwu; gravity and the magnetic reference
    #   follow it (enu | ned | nwu) (read-only)
    world_frame: enu
    # Magnitude of gravity; an accelerometer at rest reads +gravity upwards [m/s^2]
    gravity: 9.80665
    # Negate the quaternion estimate whenever its scalar part eta < 0
    sign_flip: false
    # Upper-left block of the process matrix A: skew = -[y_g x] (Suh 2010), zero = the seed
    #   note's proposal (skew | zero)
    a_matrix_block: skew
    # Nominal attitude propagation: exact = exponential map of the rate held over the step,
    #   suh3 = Suh's third-order integrator (exact | suh3)
    integrator: exact
    # Rate the exact integrator holds over a step that ends at the current gyro sample: mean =
    #   mean of the previous and the current sample (second order), latest = the current sample
    #   alone (first order); suh3 ignores it (mean | latest)
    gyro_step_rate: mean
    # continuous = noise densities discretised with dt; per_step = per-step values as in the
    #   seed note's reference code (continuous | per_step)
    process_noise: continuous
    # Gyro white noise: density (continuous) or per-step std (per_step) [rad/s/sqrt(Hz) or
    #   rad/s]
    gyro_noise: 0.001
    # Gyro bias random walk: density (continuous) or per-step std (per_step) [rad/s/sqrt(s) or
    #   rad/s]
    gyro_bias_noise: 1.0e-05
    # Accelerometer bias random walk: density (continuous) or per-step std [m/s^2/sqrt(s) or
    #   m/s^2]
    accel_bias_noise: 0.0001
    # Accelerometer measurement noise std (per sample) [m/s^2]
    accel_noise: 0.05
    # Magnetometer measurement noise std (per sample) [T]
    mag_noise: 2.0e-06
    # Initial attitude error std (rotation angle) [rad]
    initial_attitude_sigma: 0.4
    # Initial gyro bias std [rad/s]
    initial_gyro_bias_sigma: 0.01
    # Initial accelerometer bias std [m/s^2]
    initial_accel_bias_sigma: 0.02
    # Use the magnetometer for heading (false: 6D, heading from the gyro only)
    use_mag: true
    # Learn the field strength and dip from the first magnetometer samples; false: use
    #   magnetic_dip and magnetic_field_strength
    learn_magnetic_reference: true
    # Magnetic dip (inclination), positive when the field points below the horizon [rad]
    magnetic_dip: 0.0
    # Magnetic field strength [T]
    magnetic_field_strength: 5.0e-05
    # Magnetic declination: angle from true north to magnetic north, east positive; heading is
    #   relative to true north when set [rad]
    magnetic_declination: 0.0
    # Initial std of the heading error (about the world vertical) when the heading is not set
    #   by the magnetometer (6D: it is arbitrary, so a small value keeps accelerometer updates
    #   from turning it); a magnetometer-set heading gets initial_attitude_sigma [rad]
    initial_heading_sigma: 0.4
    # Detect rest from low-passed gyro and accelerometer windows and apply a zero-rate update
    #   of the gyro bias while at rest
    rest_detection: false
    # Rest: the low-passed raw gyro and its deviation from the low-pass must both stay below
    #   this (must exceed the gyro bias) [rad/s]
    rest_gyro_threshold: 0.05
    # Rest: deviation of the accelerometer from its low-pass must stay below this [m/s^2]
    rest_accel_threshold: 0.5
    # Rest: both conditions must hold this long before the zero-rate update starts [s]
    rest_min_duration: 1.0
    # Time constant of the first-order low-passes of the rest detector [s]
    rest_filter_time_constant: 0.5
    # Std of the zero-rate measurement (low-passed gyro = gyro bias) at rest [rad/s]
    zero_rate_noise: 0.01
    # Time constant of a first-order low-pass of the specific force in the world frame (rotated
    #   with the estimate) used as the accelerometer measurement; 0 = off [s]
    accel_lowpass_time_constant: 0.0
    # Suh's adaptive external-acceleration covariance from the last three accelerometer
    #   innovations, added to the accelerometer R
    adaptive_external_accel: false
    # Adaptive estimate: no external acceleration while the largest eigenvalue excess lambda_i
    #   - mu_i stays below this [(m/s^2)^2]
    external_accel_gamma: 0.1
    # Skip an accelerometer update whose normalised innovation squared exceeds this
    #   (chi-square, 3 dof: 16.3 = 0.1 %, 30 = 1e-6: a knock on the hull, not noise; see
    #   accel_gate_timeout); 0 = off
    accel_nis_gate: 30.0
    # Magnetic disturbance: skip a magnetometer sample whose norm differs from the reference
    #   strength by more than this fraction of it (the default is far outside a healthy
    #   sensor's noise: a spike or a magnet nearby); 0 = off
    mag_norm_tolerance: 0.25
    # Magnetic disturbance: skip a magnetometer sample whose dip (from the current tilt)
    #   differs from the reference dip by more than this (the default, 20 deg, is outside the
    #   tilt error in waves); 0 = off [rad]
    mag_dip_tolerance: 0.35
    # With learn_magnetic_reference: keep learning the strength and dip from the undisturbed
    #   samples, as their running mean (first samples) and then a low-pass with this time
    #   constant; 0 = from the first sample only [s]
    mag_reference_time_constant: 0.0
    # Deprecated (adopts any field, also a magnet turning with the body; use
    #   mag_new_field_time): after this long of continuously disturbed samples take the current
    #   field as the new reference (strength and dip) and use it again; 0 = never [s]
    mag_disturbance_timeout: 0.0
    # Magnetic disturbance: adopt a new reference field (strength and dip) once a disturbing
    #   field has kept its strength and dip (within mag_norm_tolerance and mag_dip_tolerance of
    #   their running mean) for this long while the body rotated at mag_new_field_min_rate or
    #   more (a field that turns with the body is never adopted); 0 = never [s]
    mag_new_field_time: 20.0
    # Magnetic new field: the rotation rate (low-passed raw gyro, time constant
    #   rest_filter_time_constant) at or above which the time of a consistent field counts
    #   [rad/s]
    mag_new_field_min_rate: 0.3490658503988659
    # Magnetic new field: time constant of the running mean of the candidate field strength and
    #   dip [s]
    mag_new_field_time_constant: 20.0
    # Magnetic disturbance: after this much rejection time the disturbed samples are used again
    #   with R times mag_rejection_factor^2; the budget refills at mag_rejection_factor s per
    #   undisturbed s; 0 = reject as long as disturbed [s]
    mag_max_rejection_time: 0.0
    # Magnetic disturbance: the factor of mag_max_rejection_time (gain divisor and refill rate)
    mag_rejection_factor: 2.0
    # Heading random walk added to the covariance (about the world vertical) for every second
    #   of rejected magnetometer samples, so that the published heading variance grows while
    #   the magnetometer is not used; 0 = off [rad/sqrt(s)]
    mag_rejected_heading_noise: 0.0
    # Accelerometer noise std used while the rest detector reports rest (no external
    #   acceleration then: the tilt follows the accelerometer quickly); 0 = accel_noise as in
    #   motion [m/s^2]
    accel_rest_noise: 0.0
    # After this long of accelerometer updates continuously above accel_nis_gate, accept them
    #   again until one passes the gate (a knock lasts milliseconds; a lasting disagreement is
    #   the attitude, not an outlier); 0 = never [s]
    accel_gate_timeout: 1.0
    # With accel_lowpass_time_constant: add gain^2 times the low-passed power of the specific
    #   force about its world-frame low-pass (the external acceleration, same time constant) to
    #   the accelerometer variance, so that a quiet accelerometer is trusted and a shaken one
    #   is not; 0 = off
    accel_external_gain: 0.0
    # Online hard-iron estimate: learn a body-fixed offset b (on top of mag_hard_iron /
    #   mag_soft_iron) by a sphere fit |m - b| = r of the magnetometer samples with this
    #   forgetting time constant, and subtract it before the filter once the rotation has
    #   observed every direction (mag_online_hard_iron_min_spread); 0 = off [s]
    mag_online_hard_iron_time_constant: 0.0
    # Online hard-iron estimate: a direction is observed when the std of the samples along it
    #   is at least this fraction of the field strength (the body turned by about +-20 deg
    #   across it); a systematic norm error e then moves the offset by at most e over this
    #   fraction
    mag_online_hard_iron_min_spread: 0.2
    # Tilt random walk per unit of rotation rate added to the attitude covariance in every
    #   prediction step, (gyro_rate_noise * rate)^2 dt about the two horizontal axes: the
    #   gyro's scale-factor and misalignment errors tilt the attitude by an angle proportional
    #   to the rotation, so that the accelerometer is trusted more while the body turns fast
    #   and the published tilt variance grows with it; 0 = off [(rad/sqrt(s))/(rad/s)]
    gyro_rate_noise: 0.0
    # How long the gyro samples lag their stamps (the group delay of the sensor's internal
    #   filter, or a clock offset): with the exact integrator the step holds the rate of the
    #   last two samples interpolated at the step's midpoint plus this delay, 0.5 (y_k + y_k-1)
    #   + gyro_delay (y_k - y_k-1) / dt, instead of gyro_step_rate's (gyro_delay dt/2 =
    #   latest); suh3 ignores it; 0 = off [s]
    gyro_delay: 0.0
    # How long the accelerometer samples lag their stamps: with accel_lowpass_time_constant a
    #   sample is turned into the world frame with the attitude this much earlier (the attitude
    #   turned back by the latest bias-corrected rate), so that a sensor turning fast is not
    #   seen as tilted by the lag; 0 = off [s]
    accel_delay: 0.0
    # Factor on the tilt part (about the two horizontal world axes) of the published
    #   orientation covariance: the filter keeps its own P (its gains are unchanged), the
    #   published covariance is D C^T (4 P_qe) C D with D = diag(sqrt(tilt), sqrt(tilt),
    #   sqrt(heading)) in world axes, for a sensor whose accelerometer noise is inflated to
    #   stand in for external acceleration (the tilt error then is smaller than P says); 1 =
    #   the filter P as it is
    published_tilt_variance_scale: 1.0
    # Factor on the heading part (about the world vertical) of the published orientation
    #   covariance, as published_tilt_variance_scale; 1 = the filter P as it is
    published_heading_variance_scale: 1.0
    # Gyro scale-factor calibration of the sensor x axis: the x reading is multiplied by it
    #   before the filter (rest detection included), w = gyro_scale * y_g - b_g, so that a
    #   sensitivity error (the reading (1 + e) times the true rate: gyro_scale = 1 / (1 + e))
    #   does not turn the heading in proportion to the rotation, which no accelerometer update
    #   corrects in 6D; 1 = off [1]
    gyro_scale_x: 1.0
    # Gyro scale-factor calibration of the sensor y axis: the y reading is multiplied by it
    #   before the filter (rest detection included), w = gyro_scale * y_g - b_g, so that a
    #   sensitivity error (the reading (1 + e) times the true rate: gyro_scale = 1 / (1 + e))
    #   does not turn the heading in proportion to the rotation, which no accelerometer update
    #   corrects in 6D; 1 = off [1]
    gyro_scale_y: 1.0
    # Gyro scale-factor calibration of the sensor z axis: the z reading is multiplied by it
    #   before the filter (rest detection included), w = gyro_scale * y_g - b_g, so that a
    #   sensitivity error (the reading (1 + e) times the true rate: gyro_scale = 1 / (1 + e))
    #   does not turn the heading in proportion to the rotation, which no accelerometer update
    #   corrects in 6D; 1 = off [1]
    gyro_scale_z: 1.0
    # Online gyro scale-factor estimate: the initial standard deviation of the scale errors s
    #   (per sensor axis, on top of gyro_scale_*; the rate is (1 + s) times the reading),
    #   learned from the accelerometer-observed tilt while the body turns by a separate-bias
    #   (two-stage) filter: the attitude's sensitivity to s is propagated with the rate and
    #   corrected with every update, so that a scale error seen while an axis is horizontal
    #   also stops the heading drift when it is vertical; 0 = off [1]
    gyro_scale_sigma: 0.0
    # Published covariance only (a consider term, the filter and its P are unchanged): the
    #   standard deviation of an unestimated gyro scale-factor error s per sensor axis; the
    #   attitude's sensitivity V to s is propagated with the rate and corrected with every
    #   update (as for gyro_scale_sigma, nothing is learned) and sigma^2 C^T (4 V_q V_q^T) C is
    #   added to the published orientation covariance, so that the heading variance grows with
    #   the net rotation about the vertical while nothing observes the heading (6D, a rejected
    #   magnetometer) and shrinks as the magnetometer corrects it; 0 = off [1]
    published_gyro_scale_sigma: 0.0
    # Published covariance only (a consider term, the filter and its P are unchanged): the
    #   standard deviation per axis of an accelerometer bias the filter does not estimate
    #   (frozen: accel_bias_noise 0 and a tiny initial_accel_bias_sigma); (sigma / gravity)^2
    #   is added to the published tilt variance about each horizontal world axis, the tilt the
    #   accelerometer's corrections settle to (b_horizontal / g); 0 = off [m/s^2]
    published_accel_bias_sigma: 0.0
    # frame_id of the world frame (pose header, TF parent); empty = follows world_frame: world
    #   for enu, world_ned for ned, world_nwu for nwu (REP 103/105 suffixes) (read-only)
    world_frame_id: ''
    # frame_id of the frame whose orientation is published (output Imu header, TF child); empty
    #   = the IMU message's frame_id, or base_link when a mounting is set (read-only)
    body_frame_id: ''
    # Mounting: x of the IMU's orientation in the vehicle body as a quaternion x y z w (the
    #   rotation of the TF transform base_link -> imu_link); all outputs are then the body
    #   frame's; 0 0 0 1 = no mounting (read-only)
    mounting_qx: 0.0
    # Mounting quaternion: y (read-only)
    mounting_qy: 0.0
    # Mounting quaternion: z (read-only)
    mounting_qz: 0.0
    # Mounting quaternion: w (the quaternion is normalised; zero is refused) (read-only)
    mounting_qw: 1.0
    # Mounting as angles instead: roll of the IMU in the body, about the body's fixed x axis
    #   (as static_transform_publisher); set the angles or the quaternion, not both [rad]
    #   (read-only)
    mounting_roll: 0.0
    # Mounting angles: pitch, about the body's fixed y axis [rad] (read-only)
    mounting_pitch: 0.0
    # Mounting angles: yaw, about the body's fixed z axis [rad] (read-only)
    mounting_yaw: 0.0
    # Broadcast the world -> body transform on /tf (tf2_msgs/TFMessage) with every estimate;
    #   needs tf2_msgs (read-only)
    publish_tf: false
    # Diagnostics WARN when the IMU rate (over the last diagnostics window) is below this, less
    #   imu_rate_tolerance (as diagnostic_updater's FrequencyStatus); 0 = off [Hz]
    min_imu_rate: 0.0
    # Diagnostics WARN when the IMU rate is above this, plus imu_rate_tolerance; 0 = off [Hz]
    max_imu_rate: 0.0
    # Fraction of min_imu_rate / max_imu_rate the IMU rate may fall below or exceed them
    imu_rate_tolerance: 0.1
    # Period of /diagnostics (bag time in replay) [s]
    diagnostics_period: 1.0
    # No IMU message for this long turns diagnostics to ERROR [s]
    input_timeout: 1.0
    # With use_mag: no magnetometer message for this long turns diagnostics to WARN (the
    #   heading is then held by the gyro alone); 0 = off [s]
    mag_timeout: 1.0
    # Reliability of the IMU and magnetometer subscriptions (best_effort | reliable)
    #   (read-only)
    qos_reliability: best_effort
    # Reliability of the attitude/pose and imu/data writers: reliable (the ROS default; every
    #   subscriber matches it) or best_effort (no acknowledgements: less CPU on a small
    #   computer; a subscriber asking for reliable does not match it); /tf stays reliable
    #   (best_effort | reliable) (read-only)
    output_reliability: reliable
    # Diagnostics WARN when the covariance trace exceeds this (the default initial covariance
    #   has a trace of about 0.12)
    trace_warn_threshold: 0.2
    # Gyro saturation: a message with a gyro component at or above this magnitude is predicted
    #   with as it is but its accelerometer update is skipped; set it to the sensor's
    #   full-scale range; 0 = off [rad/s]
    max_gyro_rate: 0.0
    # Accelerometer saturation: skip the accelerometer update of a message with a component at
    #   or above this magnitude; set it to the sensor's full-scale range; 0 = off [m/s^2]
    max_accel: 0.0
    # Free fall: skip the accelerometer update when the accelerometer norm is below this (it
    #   holds no tilt); 0 = off [m/s^2]
    free_fall_threshold: 0.5
    # Skip the accelerometer update when the accelerometer norm differs from gravity by more
    #   than this (strong external acceleration); 0 = off [m/s^2]
    accel_rejection_threshold: 0.0
    # An IMU stamp older than the previous one by at most this is dropped as out of order; by
    #   more, the time jumped back (bag loop, clock reset) and the filter is re-initialised
    #   from it [s]
    time_jump_threshold: 1.0
    # Longest IMU step that is integrated as usual; a longer gap is bridged (up to max_gap) or
    #   re-initialises the filter from the message that ends it [s]
    max_dt: 1.0
    # A magnetometer sample stamped more than this before the last IMU stamp (the filter time)
    #   is dropped as stale [s]
    mag_max_lag: 0.05
    # Use a message's non-zero linear_acceleration_covariance and magnetic_field_covariance as
    #   the measurement noise (all zero = unknown: the configured accel_noise / mag_noise)
    use_message_covariance: false
    # At most one log line per kind of rejected or skipped input in this period; the line
    #   counts the ones it stands for [s]
    log_throttle_period: 5.0
    # How the node takes and sends messages: raw = CDR bytes decoded and encoded by the package
    #   (rclpy's deserialisation only for unusual layouts), objects = rclpy message objects
    #   (raw | objects) (read-only)
    message_path: raw
    # rclpy executor of the node: events = rclpy.experimental.EventsExecutor, single_threaded =
    #   SingleThreadedExecutor (events | single_threaded) (read-only)
    executor: events
    # Publish every n-th estimate on attitude/pose and imu/data (every sample is filtered); 1 =
    #   every estimate
    publish_every_n: 1
    # Publish at most this many estimates per second of IMU header-stamp time (every sample is
    #   filtered); 0 = no limit [Hz]
    publish_max_rate: 0.0
    # Magnetometer calibration: hard-iron offset b (x y z, sensor axes), subtracted from every
    #   sample before the filter: m = S (m_raw - b); `estimator calibrate-mag` fits it [T]
    mag_hard_iron: [0.0, 0.0, 0.0]
    # Magnetometer calibration: soft-iron matrix S (3x3, row-major, 9 values, non-singular)
    #   applied after the offset; a message covariance C becomes S C S^T; identity = none
    mag_soft_iron: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    # Longest IMU gap (longer than max_dt) that is bridged: the attitude and biases are kept as
    #   the prior, propagated across the gap with the mean of its two end samples (whatever the
    #   integrator), the attitude covariance grown by gap_rate_uncertainty times the gap, and
    #   the next measurements correct it; a longer gap re-initialises the filter (imu_gap); 0
    #   (or at most max_dt) = every gap re-initialises [s]
    max_gap: 10.0
    # After a bridged gap, re-initialise the filter from the message that ends it when its
    #   accelerometer NIS against the bridged prior exceeds this (chi-square, 3 dof: 16.27 =
    #   0.1 %; imu_gap_inconsistent); 0 = never
    gap_nis_threshold: 16.27
    # Bridged gap: assumed bound of the body rate's departure from the rate interpolated across
    #   the gap; the attitude error std grows by it times the gap (at most 1 rad), on top of
    #   the gyro noise [rad/s]
    gap_rate_uncertainty: 0.1
