"""Settings of the filter and of its front ends, with units, defaults and ranges (numpy only).

Every field name is also the ROS parameter name (node, ``--params-file`` and ``-p`` of the
replay tool). The metadata of each field (description with unit, range or choices, whether
it is read-only at run time) is the single source the node declares its parameters from.
"""

from dataclasses import dataclass, field, fields, replace
import math
import numbers

WORLD_FRAMES = ('enu', 'ned', 'nwu')
A_MATRIX_BLOCKS = ('skew', 'zero')
INTEGRATORS = ('exact', 'suh3')
GYRO_STEP_RATES = ('mean', 'latest')
PROCESS_NOISE_MODELS = ('continuous', 'per_step')
QOS_RELIABILITIES = ('best_effort', 'reliable')
MESSAGE_PATHS = ('raw', 'objects')
EXECUTORS = ('events', 'single_threaded')
# The magnetometer calibration (``mag_hard_iron``, ``mag_soft_iron``): the offset is at most
# the plausible field (``estimator.filter.layout.PLAUSIBLE_MAG``) and the matrix's entries at
# most MAX_SOFT_IRON; its condition number (2-norm) must stay below MAX_SOFT_IRON_CONDITION
# (a near-singular matrix would amplify noise along its short axis beyond use).
PLAUSIBLE_MAG_T = 1.0
IDENTITY_3X3 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
MAX_SOFT_IRON = 100.0
MAX_SOFT_IRON_CONDITION = 1.0e3


def setting(default, description, *, unit='', low=None, high=None, choices=None,
            read_only=False):
    """Return a dataclass field carrying a parameter's metadata.

    :param default: the default value; floats must be written as floats (``0.0``) so that ROS
        applies ``floating_point_range``.
    :param description: one sentence, shown by ``ros2 param describe``.
    :param unit: physical unit, appended to the description.
    :param low: inclusive lower bound for numbers, or None.
    :param high: inclusive upper bound for numbers, or None.
    :param choices: allowed values for strings, or None.
    :param read_only: True when the value can only be set at start-up (frames, topics, QoS).
    """
    meta = {'description': description, 'unit': unit, 'low': low, 'high': high,
            'choices': choices, 'read_only': read_only}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


def _check_field(f, value):
    """Return an error message for ``value`` of field ``f``, or None when it is valid."""
    meta = f.metadata
    default = f.default
    name = f.name
    if isinstance(default, bool):
        if not isinstance(value, bool):
            return f'{name} must be a bool (true/false), got {value!r}'
        return None
    if isinstance(default, str):
        if not isinstance(value, str):
            return f'{name} must be a string, got {value!r}'
        if meta['choices'] is not None and value not in meta['choices']:
            return f'{name} must be one of {", ".join(meta["choices"])}; got {value!r}'
        return None
    if isinstance(default, tuple):
        return _check_array(f, value)
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f'{name} must be a number, got {value!r}'
        if not math.isfinite(value):
            return f'{name} must be finite, got {value!r}'
        lo, hi = meta['low'], meta['high']
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            unit = f' {meta["unit"]}' if meta['unit'] else ''
            return f'{name} must be in [{lo}, {hi}]{unit}, got {value!r}'
        if isinstance(default, int) and not isinstance(default, bool) and \
                not isinstance(value, int):
            return f'{name} must be an integer, got {value!r}'
        return None
    return None


def _check_array(f, value):
    """Return an error message for the array ``value`` of tuple field ``f``, or None."""
    n = len(f.default)
    if not isinstance(value, tuple) or len(value) != n:
        got = len(value) if isinstance(value, (tuple, list)) else repr(value)
        return f'{f.name} must be a list of {n} numbers, got {got}' + (
            ' values' if isinstance(value, (tuple, list)) else '')
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f'{f.name} must be a list of {n} numbers, got {v!r} in it'
        if not math.isfinite(v):
            return f'{f.name} must be finite, got {v!r} in it'
    lo, hi = f.metadata['low'], f.metadata['high']
    if any((lo is not None and v < lo) or (hi is not None and v > hi) for v in value):
        unit = f' {f.metadata["unit"]}' if f.metadata['unit'] else ''
        return f'{f.name}: every value must be in [{lo}, {hi}]{unit}, got {list(value)!r}'
    return None


def _as_float_tuple(value):
    """Return a sequence of numbers (list, tuple, array.array) as a tuple of floats."""
    try:
        items = list(value)
    except TypeError:
        return value
    if all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in items):
        return tuple(float(v) for v in items)
    return tuple(items)


class _Validated:
    """Mixin: validation on construction and validated copies."""

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(f.default, float) and isinstance(value, int) \
                    and not isinstance(value, bool):
                object.__setattr__(self, f.name, float(value))
                value = float(value)
            if isinstance(f.default, tuple) and not isinstance(value, (str, bytes)):
                value = _as_float_tuple(value)
                object.__setattr__(self, f.name, value)

            msg = _check_field(f, value)
            if msg is not None:
                raise ValueError(msg)
        self._check_consistency()

    def _check_consistency(self):
        """Raise ValueError when valid fields contradict each other (none by default)."""

    def replaced(self, **changes):
        """Return a validated copy with ``changes`` applied.

        :raises ValueError: naming the first unknown or invalid setting.
        """
        names = {f.name for f in fields(self)}
        for key in changes:
            if key not in names:
                raise ValueError(f'unknown setting {key!r}')
        return replace(self, **changes)

    def as_dict(self):
        """Return ``{name: value}`` of every setting."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _gyro_scale_setting(axis):
    """Return the ``setting`` of ``gyro_scale_<axis>`` (the three differ in the axis only).

    :param axis: ``x``, ``y`` or ``z`` (sensor axes).
    """
    return setting(
        1.0, f'Gyro scale-factor calibration of the sensor {axis} axis: the {axis} reading is '
        'multiplied by it before the filter (rest detection included), w = gyro_scale * y_g '
        '- b_g, so that a sensitivity error (the reading (1 + e) times the true rate: '
        'gyro_scale = 1 / (1 + e)) does not turn the heading in proportion to the rotation, '
        'which no accelerometer update corrects in 6D; 1 = off', unit='1', low=0.5, high=2.0)


@dataclass(frozen=True)
class FilterSettings(_Validated):
    """Settings of the quaternion indirect Kalman filter (``estimator.filter``).

    Noise values are standard deviations. With ``process_noise: continuous`` (the default)
    the process-noise values are densities and ``Q`` is discretised with each step's ``dt``;
    with ``per_step`` they are taken as per-step standard deviations, as the seed note's
    reference code did (for reproducing the note only).
    """

    world_frame: str = setting(
        'enu', 'World (navigation) frame: enu (REP 103), ned or nwu; gravity and the magnetic '
        'reference follow it', choices=WORLD_FRAMES, read_only=True)
    gravity: float = setting(
        9.80665, 'Magnitude of gravity; an accelerometer at rest reads +gravity upwards',
        unit='m/s^2', low=1.0, high=20.0)
    sign_flip: bool = setting(
        False, 'Negate the quaternion estimate whenever its scalar part eta < 0')
    a_matrix_block: str = setting(
        'skew', 'Upper-left block of the process matrix A: skew = -[y_g x] (Suh 2010), '
        "zero = the seed note's proposal", choices=A_MATRIX_BLOCKS)
    integrator: str = setting(
        'exact', 'Nominal attitude propagation: exact = exponential map of the rate held '
        "over the step, suh3 = Suh's third-order integrator", choices=INTEGRATORS)
    gyro_step_rate: str = setting(
        'mean', 'Rate the exact integrator holds over a step that ends at the current gyro '
        'sample: mean = mean of the previous and the current sample (second order), latest = '
        'the current sample alone (first order); suh3 ignores it', choices=GYRO_STEP_RATES)
    process_noise: str = setting(
        'continuous', 'continuous = noise densities discretised with dt; per_step = '
        "per-step values as in the seed note's reference code", choices=PROCESS_NOISE_MODELS)
    gyro_noise: float = setting(
        1.0e-3, 'Gyro white noise: density (continuous) or per-step std (per_step)',
        unit='rad/s/sqrt(Hz) or rad/s', low=0.0, high=10.0)
    gyro_bias_noise: float = setting(
        1.0e-5, 'Gyro bias random walk: density (continuous) or per-step std (per_step)',
        unit='rad/s/sqrt(s) or rad/s', low=0.0, high=1.0)
    accel_bias_noise: float = setting(
        1.0e-4, 'Accelerometer bias random walk: density (continuous) or per-step std',
        unit='m/s^2/sqrt(s) or m/s^2', low=0.0, high=10.0)
    accel_noise: float = setting(
        0.05, 'Accelerometer measurement noise std (per sample)', unit='m/s^2',
        low=1e-9, high=100.0)
    mag_noise: float = setting(
        2.0e-6, 'Magnetometer measurement noise std (per sample)', unit='T',
        low=1e-15, high=1e-2)
    initial_attitude_sigma: float = setting(
        0.4, 'Initial attitude error std (rotation angle)', unit='rad', low=1e-9, high=4.0)
    initial_gyro_bias_sigma: float = setting(
        1.0e-2, 'Initial gyro bias std', unit='rad/s', low=0.0, high=10.0)
    initial_accel_bias_sigma: float = setting(
        0.02, 'Initial accelerometer bias std', unit='m/s^2', low=0.0, high=10.0)
    use_mag: bool = setting(
        True, 'Use the magnetometer for heading (false: 6D, heading from the gyro only)')
    learn_magnetic_reference: bool = setting(
        True, 'Learn the field strength and dip from the first magnetometer samples; '
        'false: use magnetic_dip and magnetic_field_strength')
    magnetic_dip: float = setting(
        0.0, 'Magnetic dip (inclination), positive when the field points below the horizon',
        unit='rad', low=-math.pi / 2, high=math.pi / 2)
    magnetic_field_strength: float = setting(
        5.0e-5, 'Magnetic field strength', unit='T', low=1e-9, high=1e-2)
    magnetic_declination: float = setting(
        0.0, 'Magnetic declination: angle from true north to magnetic north, east positive; '
        'heading is relative to true north when set', unit='rad', low=-math.pi, high=math.pi)
    initial_heading_sigma: float = setting(
        0.4, 'Initial std of the heading error (about the world vertical) when the heading is '
        'not set by the magnetometer (6D: it is arbitrary, so a small value keeps accelerometer '
        'updates from turning it); a magnetometer-set heading gets initial_attitude_sigma',
        unit='rad', low=0.0, high=4.0)
    rest_detection: bool = setting(
        False, 'Detect rest from low-passed gyro and accelerometer windows and apply a '
        'zero-rate update of the gyro bias while at rest')
    rest_gyro_threshold: float = setting(
        0.05, 'Rest: the low-passed raw gyro and its deviation from the low-pass must both stay '
        'below this (must exceed the gyro bias)', unit='rad/s', low=0.0, high=10.0)
    rest_accel_threshold: float = setting(
        0.5, 'Rest: deviation of the accelerometer from its low-pass must stay below this',
        unit='m/s^2', low=0.0, high=100.0)
    rest_min_duration: float = setting(
        1.0, 'Rest: both conditions must hold this long before the zero-rate update starts',
        unit='s', low=0.0, high=3600.0)
    rest_filter_time_constant: float = setting(
        0.5, 'Time constant of the first-order low-passes of the rest detector', unit='s',
        low=1e-3, high=100.0)
    zero_rate_noise: float = setting(
        0.01, 'Std of the zero-rate measurement (low-passed gyro = gyro bias) at rest',
        unit='rad/s', low=1e-9, high=10.0)
    accel_lowpass_time_constant: float = setting(
        0.0, 'Time constant of a first-order low-pass of the specific force in the world frame '
        '(rotated with the estimate) used as the accelerometer measurement; 0 = off',
        unit='s', low=0.0, high=100.0)
    adaptive_external_accel: bool = setting(
        False, "Suh's adaptive external-acceleration covariance from the last three "
        'accelerometer innovations, added to the accelerometer R')
    external_accel_gamma: float = setting(
        0.1, 'Adaptive estimate: no external acceleration while the largest eigenvalue excess '
        'lambda_i - mu_i stays below this', unit='(m/s^2)^2', low=0.0, high=1e4)
    accel_nis_gate: float = setting(
        30.0, 'Skip an accelerometer update whose normalised innovation squared exceeds this '
        '(chi-square, 3 dof: 16.3 = 0.1 %, 30 = 1e-6: a knock on the hull, not noise; see '
        'accel_gate_timeout); 0 = off', low=0.0, high=1e6)
    mag_norm_tolerance: float = setting(
        0.25, 'Magnetic disturbance: skip a magnetometer sample whose norm differs from the '
        'reference strength by more than this fraction of it (the default is far outside a '
        "healthy sensor's noise: a spike or a magnet nearby); 0 = off", low=0.0, high=10.0)
    mag_dip_tolerance: float = setting(
        0.35, 'Magnetic disturbance: skip a magnetometer sample whose dip (from the current '
        'tilt) differs from the reference dip by more than this (the default, 20 deg, is '
        'outside the tilt error in waves); 0 = off', unit='rad', low=0.0, high=math.pi)
    mag_reference_time_constant: float = setting(
        0.0, 'With learn_magnetic_reference: keep learning the strength and dip from the '
        'undisturbed samples, as their running mean (first samples) and then a low-pass with '
        'this time constant; 0 = from the first sample only', unit='s', low=0.0, high=1e5)
    mag_disturbance_timeout: float = setting(
        0.0, 'Deprecated (adopts any field, also a magnet turning with the body; use '
        'mag_new_field_time): after this long of continuously disturbed samples take the '
        'current field as the new reference (strength and dip) and use it again; 0 = never',
        unit='s', low=0.0, high=3600.0)
    mag_new_field_time: float = setting(
        20.0, 'Magnetic disturbance: adopt a new reference field (strength and dip) once a '
        'disturbing field has kept its strength and dip (within mag_norm_tolerance and '
        'mag_dip_tolerance of their running mean) for this long while the body rotated at '
        'mag_new_field_min_rate or more (a field that turns with the body is never adopted); '
        '0 = never', unit='s', low=0.0, high=3600.0)
    mag_new_field_min_rate: float = setting(
        0.3490658503988659, 'Magnetic new field: the rotation rate (low-passed raw gyro, time '
        'constant rest_filter_time_constant) at or above which the time of a consistent field '
        'counts', unit='rad/s', low=0.0, high=100.0)
    mag_new_field_time_constant: float = setting(
        20.0, 'Magnetic new field: time constant of the running mean of the candidate field '
        'strength and dip', unit='s', low=1e-3, high=1e5)
    mag_max_rejection_time: float = setting(
        0.0, 'Magnetic disturbance: after this much rejection time the disturbed samples are '
        'used again with R times mag_rejection_factor^2; the budget refills at '
        'mag_rejection_factor s per undisturbed s; 0 = reject as long as disturbed', unit='s',
        low=0.0, high=3600.0)
    mag_rejection_factor: float = setting(
        2.0, 'Magnetic disturbance: the factor of mag_max_rejection_time (gain divisor and '
        'refill rate)', low=1.0, high=1e3)
    mag_rejected_heading_noise: float = setting(
        0.0, 'Heading random walk added to the covariance (about the world vertical) for every '
        'second of rejected magnetometer samples, so that the published heading variance '
        'grows while the magnetometer is not used; 0 = off', unit='rad/sqrt(s)',
        low=0.0, high=10.0)
    accel_rest_noise: float = setting(
        0.0, 'Accelerometer noise std used while the rest detector reports rest (no external '
        'acceleration then: the tilt follows the accelerometer quickly); 0 = accel_noise as in '
        'motion', unit='m/s^2', low=0.0, high=100.0)
    accel_gate_timeout: float = setting(
        1.0, 'After this long of accelerometer updates continuously above accel_nis_gate, '
        'accept them again until one passes the gate (a knock lasts milliseconds; a lasting '
        'disagreement is the attitude, not an outlier); 0 = never', unit='s',
        low=0.0, high=3600.0)
    accel_external_gain: float = setting(
        0.0, 'With accel_lowpass_time_constant: add gain^2 times the low-passed power of the '
        'specific force about its world-frame low-pass (the external acceleration, same time '
        'constant) to the accelerometer variance, so that a quiet accelerometer is trusted '
        'and a shaken one is not; 0 = off', low=0.0, high=100.0)
    mag_online_hard_iron_time_constant: float = setting(
        0.0, 'Online hard-iron estimate: learn a body-fixed offset b (on top of mag_hard_iron / '
        'mag_soft_iron) by a sphere fit |m - b| = r of the magnetometer samples with this '
        'forgetting time constant, and subtract it before the filter once the rotation has '
        'observed every direction (mag_online_hard_iron_min_spread); 0 = off', unit='s',
        low=0.0, high=1e5)
    mag_online_hard_iron_min_spread: float = setting(
        0.2, 'Online hard-iron estimate: a direction is observed when the std of the samples '
        'along it is at least this fraction of the field strength (the body turned by about '
        '+-20 deg across it); a systematic norm error e then moves the offset by at most e '
        'over this fraction', low=1e-3, high=1.0)
    gyro_rate_noise: float = setting(
        0.0, 'Tilt random walk per unit of rotation rate added to the attitude covariance in '
        'every prediction step, (gyro_rate_noise * rate)^2 dt about the two horizontal '
        "axes: the gyro's scale-factor and misalignment errors tilt the attitude by an angle "
        'proportional to the rotation, so that the accelerometer is trusted more while the '
        'body turns fast and the published tilt variance grows with it; 0 = off',
        unit='(rad/sqrt(s))/(rad/s)', low=0.0, high=10.0)
    gyro_delay: float = setting(
        0.0, "How long the gyro samples lag their stamps (the group delay of the sensor's "
        'internal filter, or a clock offset): with the exact integrator the step holds the '
        "rate of the last two samples interpolated at the step's midpoint plus this delay, "
        "0.5 (y_k + y_k-1) + gyro_delay (y_k - y_k-1) / dt, instead of gyro_step_rate's "
        '(gyro_delay dt/2 = latest); suh3 ignores it; 0 = off', unit='s', low=0.0, high=0.1)
    accel_delay: float = setting(
        0.0, 'How long the accelerometer samples lag their stamps: with '
        'accel_lowpass_time_constant a sample is turned into the world frame with the attitude '
        'this much earlier (the attitude turned back by the latest bias-corrected rate), so '
        'that a sensor turning fast is not seen as tilted by the lag; 0 = off', unit='s',
        low=0.0, high=0.1)
    published_tilt_variance_scale: float = setting(
        1.0, 'Factor on the tilt part (about the two horizontal world axes) of the published '
        'orientation covariance: the filter keeps its own P (its gains are unchanged), the '
        'published covariance is D C^T (4 P_qe) C D with D = diag(sqrt(tilt), sqrt(tilt), '
        'sqrt(heading)) in world axes, for a sensor whose accelerometer noise is inflated to '
        'stand in for external acceleration (the tilt error then is smaller than P says); '
        '1 = the filter P as it is', low=1e-6, high=1e6)
    published_heading_variance_scale: float = setting(
        1.0, 'Factor on the heading part (about the world vertical) of the published '
        'orientation covariance, as published_tilt_variance_scale; 1 = the filter P as it is',
        low=1e-6, high=1e6)
    gyro_scale_x: float = _gyro_scale_setting('x')
    gyro_scale_y: float = _gyro_scale_setting('y')
    gyro_scale_z: float = _gyro_scale_setting('z')
    gyro_scale_sigma: float = setting(
        0.0, 'Online gyro scale-factor estimate: the initial standard deviation of the scale '
        'errors s (per sensor axis, on top of gyro_scale_*; the rate is (1 + s) times the '
        'reading), learned from the accelerometer-observed tilt while the body turns by a '
        "separate-bias (two-stage) filter: the attitude's sensitivity to s is propagated "
        'with the rate and corrected with every update, so that a scale error seen while an '
        'axis is horizontal also stops the heading drift when it is vertical; 0 = off',
        unit='1', low=0.0, high=0.1)
    published_gyro_scale_sigma: float = setting(
        0.0, 'Published covariance only (a consider term, the filter and its P are unchanged): '
        'the standard deviation of an unestimated gyro scale-factor error s per sensor axis; '
        "the attitude's sensitivity V to s is propagated with the rate and corrected with "
        'every update (as for gyro_scale_sigma, nothing is learned) and sigma^2 C^T (4 V_q '
        'V_q^T) C is added to the published orientation covariance, so that the heading '
        'variance grows with the net rotation about the vertical while nothing observes the '
        'heading (6D, a rejected magnetometer) and shrinks as the magnetometer corrects it; '
        '0 = off', unit='1', low=0.0, high=0.1)
    published_accel_bias_sigma: float = setting(
        0.0, 'Published covariance only (a consider term, the filter and its P are unchanged): '
        'the standard deviation per axis of an accelerometer bias the filter does not '
        'estimate (frozen: accel_bias_noise 0 and a tiny initial_accel_bias_sigma); '
        '(sigma / gravity)^2 is added to the published tilt variance about each horizontal '
        "world axis, the tilt the accelerometer's corrections settle to (b_horizontal / g); "
        '0 = off', unit='m/s^2', low=0.0, high=10.0)


@dataclass(frozen=True)
class NodeSettings(_Validated):
    """Settings of the front ends (node and replay) that are not filter settings."""

    world_frame_id: str = setting(
        '', 'frame_id of the world frame (pose header, TF parent); empty = follows world_frame: '
        'world for enu, world_ned for ned, world_nwu for nwu (REP 103/105 suffixes)',
        read_only=True)
    body_frame_id: str = setting(
        '', 'frame_id of the frame whose orientation is published (output Imu header, TF '
        "child); empty = the IMU message's frame_id, or base_link when a mounting is set",
        read_only=True)
    mounting_qx: float = setting(
        0.0, "Mounting: x of the IMU's orientation in the vehicle body as a quaternion x y z w "
        '(the rotation of the TF transform base_link -> imu_link); all outputs are then the '
        "body frame's; 0 0 0 1 = no mounting", low=-1.0, high=1.0, read_only=True)
    mounting_qy: float = setting(
        0.0, 'Mounting quaternion: y', low=-1.0, high=1.0, read_only=True)
    mounting_qz: float = setting(
        0.0, 'Mounting quaternion: z', low=-1.0, high=1.0, read_only=True)
    mounting_qw: float = setting(
        1.0, 'Mounting quaternion: w (the quaternion is normalised; zero is refused)',
        low=-1.0, high=1.0,
        read_only=True)
    mounting_roll: float = setting(
        0.0, "Mounting as angles instead: roll of the IMU in the body, about the body's fixed x "
        'axis (as static_transform_publisher); set the angles or the quaternion, not both',
        unit='rad', low=-math.pi, high=math.pi, read_only=True)
    mounting_pitch: float = setting(
        0.0, "Mounting angles: pitch, about the body's fixed y axis", unit='rad',
        low=-math.pi, high=math.pi, read_only=True)
    mounting_yaw: float = setting(
        0.0, "Mounting angles: yaw, about the body's fixed z axis", unit='rad',
        low=-math.pi, high=math.pi, read_only=True)
    publish_tf: bool = setting(
        False, 'Broadcast the world -> body transform on /tf (tf2_msgs/TFMessage) with every '
        'estimate; needs tf2_msgs', read_only=True)
    min_imu_rate: float = setting(
        0.0, 'Diagnostics WARN when the IMU rate (over the last diagnostics window) is below '
        "this, less imu_rate_tolerance (as diagnostic_updater's FrequencyStatus); 0 = off",
        unit='Hz', low=0.0, high=1e6)
    max_imu_rate: float = setting(
        0.0, 'Diagnostics WARN when the IMU rate is above this, plus imu_rate_tolerance; '
        '0 = off', unit='Hz', low=0.0, high=1e6)
    imu_rate_tolerance: float = setting(
        0.1, 'Fraction of min_imu_rate / max_imu_rate the IMU rate may fall below or exceed '
        'them', low=0.0, high=10.0)
    diagnostics_period: float = setting(
        1.0, 'Period of /diagnostics (bag time in replay)', unit='s', low=0.01, high=3600.0)
    input_timeout: float = setting(
        1.0, 'No IMU message for this long turns diagnostics to ERROR', unit='s',
        low=0.001, high=3600.0)
    mag_timeout: float = setting(
        1.0, 'With use_mag: no magnetometer message for this long turns diagnostics to WARN '
        '(the heading is then held by the gyro alone); 0 = off', unit='s', low=0.0,
        high=3600.0)
    qos_reliability: str = setting(
        'best_effort', 'Reliability of the IMU and magnetometer subscriptions',
        choices=QOS_RELIABILITIES, read_only=True)
    output_reliability: str = setting(
        'reliable', 'Reliability of the attitude/pose and imu/data writers: reliable (the ROS '
        'default; every subscriber matches it) or best_effort (no acknowledgements: less CPU '
        'on a small computer; a subscriber asking for reliable does not match it); /tf stays '
        'reliable',
        choices=QOS_RELIABILITIES, read_only=True)
    trace_warn_threshold: float = setting(
        0.2, 'Diagnostics WARN when the covariance trace exceeds this (the default initial '
        'covariance has a trace of about 0.12)', low=0.0, high=1e6)
    max_gyro_rate: float = setting(
        0.0, 'Gyro saturation: a message with a gyro component at or above this magnitude is '
        'predicted with as it is but its accelerometer update is skipped; set it to the '
        "sensor's full-scale range; 0 = off", unit='rad/s', low=0.0, high=1000.0)
    max_accel: float = setting(
        0.0, 'Accelerometer saturation: skip the accelerometer update of a message with a '
        "component at or above this magnitude; set it to the sensor's full-scale range; "
        '0 = off', unit='m/s^2', low=0.0, high=10000.0)
    free_fall_threshold: float = setting(
        0.5, 'Free fall: skip the accelerometer update when the accelerometer norm is below '
        'this (it holds no tilt); 0 = off', unit='m/s^2', low=0.0, high=100.0)
    accel_rejection_threshold: float = setting(
        0.0, 'Skip the accelerometer update when the accelerometer norm differs from gravity '
        'by more than this (strong external acceleration); 0 = off', unit='m/s^2',
        low=0.0, high=1000.0)
    time_jump_threshold: float = setting(
        1.0, 'An IMU stamp older than the previous one by at most this is dropped as out of '
        'order; by more, the time jumped back (bag loop, clock reset) and the filter is '
        're-initialised from it', unit='s', low=0.0, high=1e6)
    max_dt: float = setting(
        1.0, 'Longest IMU step that is integrated as usual; a longer gap is bridged (up to '
        'max_gap) or re-initialises the filter from the message that ends it', unit='s',
        low=1e-6, high=1e6)
    mag_max_lag: float = setting(
        0.05, 'A magnetometer sample stamped more than this before the last IMU stamp (the '
        'filter time) is dropped as stale', unit='s', low=0.0, high=1e6)
    use_message_covariance: bool = setting(
        False, "Use a message's non-zero linear_acceleration_covariance and "
        'magnetic_field_covariance as the measurement noise (all zero = unknown: the '
        'configured accel_noise / mag_noise)')
    log_throttle_period: float = setting(
        5.0, 'At most one log line per kind of rejected or skipped input in this period; the '
        'line counts the ones it stands for', unit='s', low=0.0, high=3600.0)
    message_path: str = setting(
        'raw', 'How the node takes and sends messages: raw = CDR bytes decoded and encoded by the '
        "package (rclpy's deserialisation only for unusual layouts), objects = rclpy message "
        'objects', choices=MESSAGE_PATHS, read_only=True)
    executor: str = setting(
        'events', 'rclpy executor of the node: events = rclpy.experimental.EventsExecutor, '
        'single_threaded = SingleThreadedExecutor', choices=EXECUTORS, read_only=True)
    publish_every_n: int = setting(
        1, 'Publish every n-th estimate on attitude/pose and imu/data (every sample is '
        'filtered); 1 = every estimate', low=1, high=1000000)
    publish_max_rate: float = setting(
        0.0, 'Publish at most this many estimates per second of IMU header-stamp time (every '
        'sample is filtered); 0 = no limit', unit='Hz', low=0.0, high=1e6)
    mag_hard_iron: tuple = setting(
        (0.0, 0.0, 0.0), 'Magnetometer calibration: hard-iron offset b (x y z, sensor axes), '
        'subtracted from every sample before the filter: m = S (m_raw - b); '
        '`estimator calibrate-mag` fits it', unit='T', low=-PLAUSIBLE_MAG_T,
        high=PLAUSIBLE_MAG_T)
    mag_soft_iron: tuple = setting(
        IDENTITY_3X3, 'Magnetometer calibration: soft-iron matrix S (3x3, row-major, 9 '
        'values, non-singular) applied after the offset; a message covariance C becomes '
        'S C S^T; identity = none', low=-MAX_SOFT_IRON, high=MAX_SOFT_IRON)
    max_gap: float = setting(
        10.0, 'Longest IMU gap (longer than max_dt) that is bridged: the attitude and biases '
        'are kept as the prior, propagated across the gap with the mean of its two end '
        'samples (whatever the integrator), the attitude covariance grown by '
        'gap_rate_uncertainty times the '
        'gap, and the next measurements correct it; a longer gap re-initialises the filter '
        '(imu_gap); 0 (or at most max_dt) = every gap re-initialises', unit='s', low=0.0,
        high=1e6)
    gap_nis_threshold: float = setting(
        16.27, 'After a bridged gap, re-initialise the filter from the message that ends it '
        'when its accelerometer NIS against the bridged prior exceeds this (chi-square, 3 '
        'dof: 16.27 = 0.1 %; imu_gap_inconsistent); 0 = never', low=0.0, high=1e6)
    gap_rate_uncertainty: float = setting(
        0.1, "Bridged gap: assumed bound of the body rate's departure from the rate "
        'interpolated across the gap; the attitude error std grows by it times the gap (at '
        'most 1 rad), on top of the gyro noise', unit='rad/s', low=0.0, high=100.0)

    def _check_consistency(self):
        """Check the mounting (a usable rotation, one form only) and the IMU rate bounds."""
        from estimator.mounting import mounting_quaternion

        mounting_quaternion(
            (self.mounting_qx, self.mounting_qy, self.mounting_qz, self.mounting_qw),
            (self.mounting_roll, self.mounting_pitch, self.mounting_yaw))
        if 0.0 < self.max_imu_rate < self.min_imu_rate:
            raise ValueError(f'max_imu_rate {self.max_imu_rate:g} Hz is below min_imu_rate '
                             f'{self.min_imu_rate:g} Hz')
        msg = soft_iron_problem(self.mag_soft_iron)
        if msg is not None:
            raise ValueError(msg)


def soft_iron_problem(values):
    """Return why a soft-iron matrix is unusable (singular or ill-conditioned), or None.

    :param values: the 9 finite row-major values of ``mag_soft_iron``.
    """
    import numpy as np

    s = np.asarray(values, dtype=float).reshape(3, 3)
    sv = np.linalg.svd(s, compute_uv=False)
    if not sv[-1] > 0.0 or sv[0] / sv[-1] > MAX_SOFT_IRON_CONDITION:
        cond = 'inf' if not sv[-1] > 0.0 else f'{sv[0] / sv[-1]:.3g}'
        return (f'mag_soft_iron must be non-singular with a condition number below '
                f'{MAX_SOFT_IRON_CONDITION:g}, got condition {cond} (singular values '
                + ', '.join(f'{v:.3g}' for v in sv) + ')')
    return None


def settings_from_parameters(params):
    """Split a flat ``{name: value}`` mapping into validated settings.

    :param params: parameter values by ROS name; missing names keep their defaults.
    :returns: ``(FilterSettings, NodeSettings)``.
    :raises ValueError: naming the first unknown or invalid parameter.
    """
    filter_names = {f.name for f in fields(FilterSettings)}
    node_names = {f.name for f in fields(NodeSettings)}
    unknown = sorted(set(params) - filter_names - node_names)
    if unknown:
        raise ValueError(f'unknown parameter(s): {", ".join(unknown)}')
    fs = FilterSettings(**{k: v for k, v in params.items() if k in filter_names})
    ns = NodeSettings(**{k: v for k, v in params.items() if k in node_names})
    return fs, ns


def parameter_fields():
    """Return the dataclass fields of every parameter, filter settings first."""
    return list(fields(FilterSettings)) + list(fields(NodeSettings))
