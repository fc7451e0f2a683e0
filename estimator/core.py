"""The one adapter from sensor messages to filter calls, shared by the node and the replay.

``EstimatorCore`` takes duck-typed ``sensor_msgs/Imu`` and ``sensor_msgs/MagneticField``
messages (rclpy or rosbags classes: same field names) and runs each through the compiled
filter kernel (``estimator.filter``: the rules below and the filter, in C, on the state arrays
of ``estimator.filter.layout``; ``self.filter`` is its ``KernelEKF`` view):

1. The first valid IMU message initialises the filter from its accelerometer (and from the
   latest magnetometer message when one has arrived and ``use_mag`` is on) and already yields
   an estimate: one estimate per accepted IMU message from the first one on.
2. Every later IMU message: ``dt`` from the previous IMU header stamp, ``predict`` with its
   gyro, then ``update_accel`` with its accelerometer.
3. Every magnetometer message: ``update_mag`` when it arrives (no pairing by stamp), when
   ``use_mag`` is on and the filter is initialised; before that the latest one is kept for the
   initialisation.

Input hygiene (README "Robustness: bad input and time hygiene"; every case has a counter in
``counters``, shown as ``rejected_<reason>`` in the diagnostics, a diagnostics level in
``REASON_LEVELS`` and a rate-limited log line in ``pop_log()``):

- a message with a non-finite or implausible gyro, accelerometer or field value is rejected
  whole (``imu_nonfinite``, ``imu_implausible``, ``mag_nonfinite``, ``mag_implausible``); an
  Imu whose ``angular_velocity_covariance[0] == -1`` (no gyro) is rejected (``imu_no_gyro``);
- stamps: zero stamp rejected (``imu_zero_stamp``, ``mag_zero_stamp``); the same stamp as the
  last IMU message is a duplicate, rejected (``imu_duplicate_stamp``); an older one is dropped
  (``imu_out_of_order``) unless it is more than ``time_jump_threshold`` older: then the time
  jumped back (a looping bag, a clock reset) and the filter is re-initialised from this
  message (``time_jump_back``); a step longer than ``max_dt`` (a dropout) is bridged when it
  is at most ``max_gap``: the attitude and biases are kept as the prior, propagated across the
  gap with the rate interpolated between its end samples, the attitude covariance grown by
  ``gap_rate_uncertainty`` times the gap (``imu_gap_bridged``), and the filter is
  re-initialised from this message only when its accelerometer NIS against that prior exceeds
  ``gap_nis_threshold`` (``imu_gap_inconsistent``); a longer gap re-initialises the filter
  from this message (``imu_gap``); a magnetometer sample more than
  ``mag_max_lag`` older than the last IMU stamp is dropped (``mag_stale``);
- the accelerometer update is skipped (prediction continues) when the accelerometer is not
  provided (``linear_acceleration_covariance[0] == -1``: ``accel_not_provided``), saturated
  (``max_accel``: ``accel_saturated``), when the gyro is saturated (``max_gyro_rate``:
  ``gyro_saturated``), in free fall (``|a| < free_fall_threshold``: ``accel_free_fall``) or
  far from gravity (``accel_rejection_threshold``: ``accel_off_gravity``);
- with ``use_message_covariance`` a message's non-zero measurement covariance is its R
  (all zero = unknown: the configured noise); an invalid one (not finite, not symmetric
  positive definite) is counted (``accel_cov_invalid``, ``mag_cov_invalid``) and replaced by
  the configured noise; the input's orientation and ``orientation_covariance`` are not read;
- the filter's own rejections are counted as ``accel_<reason>`` / ``mag_<reason>``; a filter
  state that is no longer finite (it should not happen) is reset (``filter_nonfinite``).

No ROS import here: stamps are read as ``msg.header.stamp.sec`` / ``.nanosec`` and handled as
int nanoseconds.
"""

from collections import deque
from dataclasses import dataclass, fields
import math

import numpy as np

from estimator.filter import layout
from estimator.filter.kernel import KernelEKF
from estimator.settings import FilterSettings, NodeSettings

OK, WARN, ERROR = 0, 1, 2

# Diagnostics WARN when no IMU message arrived for this fraction of input_timeout.
LATE_FRACTION = 0.5
# Number of recent message times the input rates are measured over.
RATE_WINDOW = 200
# Values no sensor of an AUV reports: such a message is rejected as corrupt, whatever the
# settings (they keep the filter's arithmetic far from overflow).
# (estimator.filter.layout holds them, the kernel applies them).
PLAUSIBLE_GYRO = layout.PLAUSIBLE_GYRO  # rad/s, per component
PLAUSIBLE_ACCEL = layout.PLAUSIBLE_ACCEL  # m/s^2, per component
PLAUSIBLE_MAG = layout.PLAUSIBLE_MAG  # T, per component
# A message covariance must be symmetric to this fraction of its largest element, and no
# element may exceed MAX_COVARIANCE (in the unit squared of its field: far beyond any sensor).
COV_SYMMETRY_TOLERANCE = 1e-9
MAX_COVARIANCE = 1e12

# The diagnostics level of each counter reason while it occurs (see diagnostic_status); a
# reason not listed (the filter's own, e.g. accel_nis_gate) is OK.
REASON_LEVELS = {
    'imu_nonfinite': WARN, 'imu_implausible': WARN, 'imu_no_gyro': WARN,
    'imu_zero_stamp': WARN, 'imu_duplicate_stamp': WARN, 'imu_out_of_order': WARN,
    'time_jump_back': WARN, 'imu_gap': WARN, 'imu_gap_bridged': WARN,
    'imu_gap_inconsistent': WARN, 'imu_no_tilt': WARN,
    'mag_nonfinite': WARN, 'mag_implausible': WARN, 'mag_zero_stamp': WARN, 'mag_stale': WARN,
    'accel_not_provided': WARN, 'accel_saturated': WARN, 'gyro_saturated': WARN,
    'accel_free_fall': OK, 'accel_off_gravity': OK,
    'accel_cov_invalid': WARN, 'mag_cov_invalid': WARN,
    'mag_disturbed': WARN, 'filter_nonfinite': ERROR,
}

# One log line per reason: what happened (the node logs it, rate-limited per reason).
REASON_TEXT = {
    'imu_nonfinite': 'IMU message with a NaN/Inf gyro or accelerometer value rejected',
    'imu_implausible': 'IMU message with an implausibly large value rejected',
    'imu_no_gyro': 'IMU message without gyro (angular_velocity_covariance[0] = -1) rejected',
    'imu_zero_stamp': 'IMU message with a zero stamp rejected',
    'imu_duplicate_stamp': 'IMU message with the same stamp as the previous one rejected',
    'imu_out_of_order': 'IMU message older than the previous one dropped',
    'time_jump_back': 'time jumped back (bag loop or clock reset): filter re-initialised',
    'imu_gap': 'gap between IMU messages longer than max_gap: filter re-initialised',
    'imu_gap_bridged': 'gap between IMU messages longer than max_dt bridged: attitude and '
                       'biases kept, covariance grown',
    'imu_gap_inconsistent': 'after a bridged IMU gap the accelerometer disagreed with the '
                            'prior (NIS above gap_nis_threshold): filter re-initialised',
    'imu_no_tilt': 'no usable accelerometer reading to initialise from',
    'mag_nonfinite': 'magnetometer message with a NaN/Inf value rejected',
    'mag_implausible': 'magnetometer message with an implausibly large value rejected',
    'mag_zero_stamp': 'magnetometer message with a zero stamp rejected',
    'mag_stale': 'magnetometer message older than the filter time dropped',
    'accel_not_provided': 'accelerometer not provided (covariance[0] = -1): update skipped',
    'accel_saturated': 'accelerometer saturated (max_accel): update skipped',
    'gyro_saturated': 'gyro saturated (max_gyro_rate): accelerometer update skipped',
    'accel_free_fall': 'accelerometer norm near zero (free fall): update skipped',
    'accel_off_gravity': 'accelerometer norm far from gravity: update skipped',
    'accel_cov_invalid': 'invalid accelerometer covariance in the message: configured noise '
                         'used',
    'mag_cov_invalid': 'invalid magnetometer covariance in the message: configured noise used',
    'mag_disturbed': 'magnetic disturbance (norm or dip off the reference): update skipped',
    'filter_nonfinite': 'filter state not finite: filter reset',
    'accel_nis_gate': 'accelerometer outlier (NIS above accel_nis_gate, e.g. a knock): update '
                      'skipped',
}


# The outcome codes of a message that counted nothing.
_UNCOUNTED = frozenset(layout.REASON[r] for r in layout.UNCOUNTED)
# Where the per-message steps read the state and the record (``Block.slice`` is not free:
# computed once here rather than per message).
_COUNTERS = layout.STATE_I.slice('counters')
_I_HAS_LAST_IMU = layout.STATE_I.offset['has_last_imu']
_I_LAST_IMU_NS = layout.STATE_I.offset['last_imu_ns']
_I_IMU_COUNT = layout.STATE_I.offset['imu_count']
_I_MAG_COUNT = layout.STATE_I.offset['mag_count']
_REC_Q = layout.RECORD.slice('q')
_REC_OCOV = layout.RECORD.slice('orientation_covariance')
# The outcomes of a magnetometer message the rules dropped (not in mag_count).
_MAG_DROPPED = np.zeros(len(layout.REASONS), dtype=bool)
_MAG_DROPPED[[layout.REASON[r] for r in (
    'mag_nonfinite', 'mag_implausible', 'mag_zero_stamp', 'mag_stale')]] = True
_MAG_USED = ~_MAG_DROPPED  # a magnetometer event with any other outcome was used


@dataclass
class ImuEstimate:
    """The estimate for one IMU message, with what the output Imu copies from the input.

    :param stamp_ns: the IMU message's header stamp, int ns.
    :param frame_id: the IMU message's frame_id (the body frame).
    :param orientation: x, y, z, w: orientation of the body frame in the world frame, (4,).
    :param orientation_covariance: row-major (9,) rad^2, rotations about the world's fixed
        x, y, z axes (REP 103).
    :param angular_velocity: the input's gyro reading, rad/s, body, (3,).
    :param angular_velocity_covariance: the input's, (9,).
    :param linear_acceleration: the input's specific force, m/s^2, body, (3,).
    :param linear_acceleration_covariance: the input's, (9,).
    """

    stamp_ns: int
    frame_id: str
    orientation: np.ndarray
    orientation_covariance: np.ndarray
    angular_velocity: np.ndarray
    angular_velocity_covariance: np.ndarray
    linear_acceleration: np.ndarray
    linear_acceleration_covariance: np.ndarray


@dataclass
class DiagnosticReport:
    """A diagnostics summary: ``level`` 0 OK / 1 WARN / 2 ERROR, ``message``, ``values``."""

    level: int
    message: str
    values: list


def stamp_ns(stamp):
    """Return a ``builtin_interfaces/Time`` (``sec``, ``nanosec``) as int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _vec(v):
    """Return the x, y, z of a Vector3-like object as a tuple of floats."""
    return (float(v.x), float(v.y), float(v.z))


def _fmt(x):
    return f'{x:.6g}'


# The filter-state values of a diagnostics report and their strings (each ``_fmt``'s), in one
# format call.
_STATE_KEYS = ('covariance_trace', 'attitude_sigma_x_deg', 'attitude_sigma_y_deg',
               'attitude_sigma_z_deg', 'gyro_bias_x_rad_s', 'gyro_bias_y_rad_s',
               'gyro_bias_z_rad_s', 'accel_bias_x_m_s2', 'accel_bias_y_m_s2',
               'accel_bias_z_m_s2', 'orientation_xyzw', 'heading_sigma_deg')
_STATE_FORMAT = '\0'.join(['{:.6g}'] * 10 + [' '.join(['{:.6g}'] * 4), '{:.6g}'])

_INPUT_KEYS = ('imu_rate_hz', 'mag_rate_hz', 'last_dt_s', 'last_nis_accel', 'last_nis_mag',
               'time_since_last_imu_s', 'time_since_last_mag_s')
_INPUT_FORMAT = '\0'.join(['{:.6g}'] * 7)


def _sqrt(x):
    """Return ``np.sqrt`` of a float as a Python float (NaN for a negative or NaN ``x``)."""
    return math.sqrt(x) if x >= 0.0 else math.nan


def _first(cov):
    """Return element 0 of a covariance field (None when the message has none)."""
    if cov is None:
        return None
    try:
        return float(cov[0])
    except (TypeError, IndexError, ValueError):
        return None


def message_covariance(cov):
    """Return a message's 3x3 covariance as R, None when unknown, or False when invalid.

    :param cov: the 9 row-major values of a ``*_covariance`` field, or None.
    :returns: the (3, 3) array; None when absent, all zero (unknown) or ``cov[0] == -1``;
        False when it is not finite, not symmetric or not positive definite.
    """
    if cov is None:
        return None
    try:
        r = np.array(cov, dtype=float).reshape(3, 3)
    except (TypeError, ValueError):
        return False
    if not np.all(np.isfinite(r)):
        return False
    if r[0, 0] == -1.0 or not np.any(r):
        return None
    scale = float(np.max(np.abs(r)))
    if scale > MAX_COVARIANCE or float(np.max(np.abs(r - r.T))) > \
            COV_SYMMETRY_TOLERANCE * scale:
        return False
    r = 0.5 * (r + r.T)
    try:
        if float(np.linalg.eigvalsh(r)[0]) <= 0.0:
            return False
    except np.linalg.LinAlgError:
        return False
    return r


class EstimatorCore:
    """Turn IMU and magnetometer messages into filter calls and estimates.

    :param filter_settings: ``FilterSettings`` of the filter (default: defaults).
    :param node_settings: ``NodeSettings`` of the front end (diagnostics, frames, hygiene).
    :param backend: ``'kernel'`` (the compiled filter) or ``'reference'`` (its numpy
        specification, slow: tests and debugging).
    """

    def __init__(self, filter_settings=None, node_settings=None, backend='kernel'):
        self.node_settings = node_settings if node_settings is not None else NodeSettings()
        self.filter = KernelEKF(filter_settings if filter_settings is not None
                                else FilterSettings(), self.node_settings, backend)
        self.counters = {}
        self._since_report = {}
        self._log = []
        self._log_state = {}
        # Views into the filter's state and record (written in place by the kernel).
        self._state_i = self.filter.state.i[0]
        self._counters = self._state_i[_COUNTERS]
        rec = self.filter.record
        self.orientation_view = rec[_REC_Q]
        self.orientation_covariance_view = rec[_REC_OCOV]
        self._clear_state()

    # --- state --------------------------------------------------------------------------

    def _clear_state(self):
        self._last_imu_rx_ns = None
        self._imu_rx = deque(maxlen=RATE_WINDOW)
        self._mag_rx = deque(maxlen=RATE_WINDOW)
        self._first_status_ns = None

    def _state_value(self, name):
        return self.filter.state.f[0, layout.STATE_F.offset[name]]

    last_dt = property(lambda self: float(self._state_value('last_dt')),
                       doc='dt of the last predicted step, s (NaN: none yet).')
    last_nis_accel = property(lambda self: float(self._state_value('last_nis_accel')),
                              doc='NIS of the last accelerometer update (NaN: none).')
    last_nis_mag = property(lambda self: float(self._state_value('last_nis_mag')),
                            doc='NIS of the last magnetometer update (NaN: none).')
    imu_count = property(lambda self: int(self._state_i[_I_IMU_COUNT]),
                         doc='IMU messages that yielded an estimate.')
    mag_count = property(lambda self: int(self._state_i[_I_MAG_COUNT]),
                         doc='Magnetometer messages accepted by the rules.')

    @property
    def has_log(self):
        """Return True when log lines are queued (``pop_log`` would return some)."""
        return bool(self._log)

    def _count(self, reason, now_ns=None, detail=''):
        """Count ``reason``; queue its log line unless one was queued < the throttle ago.

        :param detail: the line's detail: a str, or ``f(reason) -> str`` called only when the
            line is queued.
        """
        self.counters[reason] = self.counters.get(reason, 0) + 1
        self._since_report[reason] = self._since_report.get(reason, 0) + 1
        text = REASON_TEXT.get(reason)
        if text is None or now_ns is None:
            return
        period_ns = int(self.node_settings.log_throttle_period * 1e9)
        last, suppressed = self._log_state.get(reason, (None, 0))
        if last is not None and 0 <= now_ns - last < period_ns:
            self._log_state[reason] = (last, suppressed + 1)
            return
        if callable(detail):
            detail = detail(reason)
        line = text + (f' ({detail})' if detail else '')
        if suppressed:
            line += f'; {suppressed} more since the last such line'
        level = ERROR if REASON_LEVELS.get(reason, OK) == ERROR else WARN
        self._log.append((level, reason, line))
        self._log_state[reason] = (now_ns, 0)

    def _count_new(self, before, rx, detail):
        """Count the reasons the kernel counted since the counters were ``before``.

        :param before: a copy of the counters (``layout.STATE_I`` 'counters') before the step.
        :param detail: ``f(reason) -> str``: the log detail of a reason (see ``_count``).
        """
        after = self._counters
        for j in np.flatnonzero(after != before):
            reason = layout.REASONS[j]
            for _ in range(int(after[j] - before[j])):
                self._count(reason, rx, detail)

    def pop_log(self):
        """Return and clear the queued log lines ``[(level, reason, text)]``.

        At most one line per reason is queued per ``log_throttle_period`` (in the clock of
        ``now_ns``); a line says how many events of its reason it stands for.
        """
        out, self._log = self._log, []
        return out

    @property
    def filter_settings(self):
        """Return the filter's current ``FilterSettings``."""
        return self.filter.settings

    def reset(self):
        """Return to the uninitialised state; the next IMU message initialises again.

        Settings and the rejection counters are kept; ``counters['reset']`` counts resets.
        """
        self.filter.reset()
        self._clear_state()
        self._count('reset')

    # --- messages -----------------------------------------------------------------------

    def _cov_flags(self, cov):
        """Return the ``FLAG_COV_*`` bit and R (9 floats or None) of a message covariance."""
        if not self.node_settings.use_message_covariance:
            return 0, None
        r = message_covariance(cov)
        if r is False:
            return layout.FLAG_COV_INVALID, None
        if r is None:
            return 0, None
        return layout.FLAG_COV_GIVEN, r.reshape(9)

    def on_imu(self, msg, now_ns=None):
        """Process one ``sensor_msgs/Imu``; return its ``ImuEstimate``, or None if rejected.

        :param msg: the message (rclpy or rosbags class).
        :param now_ns: arrival time in the clock later passed to ``diagnostic_status``, int ns;
            default: the header stamp (right for a replay in bag time).
        """
        t = stamp_ns(msg.header.stamp)
        gyro = _vec(msg.angular_velocity)
        accel = _vec(msg.linear_acceleration)
        gyro_cov = getattr(msg, 'angular_velocity_covariance', None)
        accel_cov = getattr(msg, 'linear_acceleration_covariance', None)
        if not self.step_imu(t, gyro, accel, gyro_cov, accel_cov, now_ns):
            return None
        return ImuEstimate(
            stamp_ns=t, frame_id=msg.header.frame_id,
            orientation=self.orientation_view.copy(),
            orientation_covariance=self.orientation_covariance_view.copy(),
            angular_velocity=np.array(gyro),
            angular_velocity_covariance=_cov9(gyro_cov),
            linear_acceleration=np.array(accel),
            linear_acceleration_covariance=_cov9(accel_cov))

    def step_imu(self, t, gyro, accel, gyro_cov, accel_cov, now_ns=None):
        """Process the fields of one ``sensor_msgs/Imu``; return True when it gave an estimate.

        ``on_imu`` without building an ``ImuEstimate`` (the live node's raw path): the
        estimate is then in ``orientation_view`` (x, y, z, w) and
        ``orientation_covariance_view`` (row-major (9,), rad^2, world axes), views of the
        kernel's record that the next message overwrites.

        :param t: the header stamp, int ns.
        :param gyro: angular_velocity x, y, z, rad/s, body (3 floats).
        :param accel: linear_acceleration x, y, z, m/s^2, body (3 floats).
        :param gyro_cov: angular_velocity_covariance (9 values, row-major) or None.
        :param accel_cov: linear_acceleration_covariance (9 values, row-major) or None.
        :param now_ns: arrival time, int ns (see ``on_imu``).
        """
        rx = t if now_ns is None else int(now_ns)
        flags = 0
        if _first(gyro_cov) == -1.0:
            flags |= layout.FLAG_NO_GYRO
        if _first(accel_cov) == -1.0:
            flags |= layout.FLAG_NO_ACCEL
        cov_flag, r = self._cov_flags(accel_cov)
        f = self.filter
        before = self._state_i.copy()
        outcome = f.imu(t, gyro, accel, flags | cov_flag, r)
        if outcome not in _UNCOUNTED or cov_flag:
            self._count_new(before[_COUNTERS], rx,
                            lambda reason: self._imu_detail(reason, t, before))
        if not f.estimated:
            return False
        self._last_imu_rx_ns = rx
        self._imu_rx.append(rx)
        return True

    def _imu_detail(self, reason, t, before):
        """Return the log detail of a stamp rule's ``reason`` for a message stamped ``t``.

        :param before: a copy of the state's int row before the message.
        """
        if not before[_I_HAS_LAST_IMU]:
            return ''
        d = (t - int(before[_I_LAST_IMU_NS])) * 1e-9
        ns = self.node_settings
        if reason == 'imu_out_of_order':
            return f'{-d:.6g} s older'
        if reason == 'time_jump_back':
            return f'by {-d:.6g} s'
        if reason == 'imu_gap':
            return f'{d:.6g} s > max_gap {ns.max_gap:g} s'
        if reason == 'imu_gap_bridged':
            return f'{d:.6g} s > max_dt {ns.max_dt:g} s'
        if reason == 'imu_gap_inconsistent':
            return (f'{d:.6g} s gap, NIS {self.last_nis_accel:.4g} > '
                    f'{ns.gap_nis_threshold:g}')
        return ''

    def on_mag(self, msg, now_ns=None):
        """Process one ``sensor_msgs/MagneticField`` (tesla, body axes).

        :param msg: the message (rclpy or rosbags class).
        :param now_ns: arrival time, int ns (see ``on_imu``).
        """
        t = stamp_ns(msg.header.stamp)
        rx = t if now_ns is None else int(now_ns)
        m = _vec(msg.magnetic_field)
        cov_flag, r = self._cov_flags(getattr(msg, 'magnetic_field_covariance', None)) \
            if self.filter.settings.use_mag else (0, None)
        f = self.filter
        before = self._state_i.copy()
        outcome = f.mag(t, m, cov_flag, r)
        if self._state_i[_I_MAG_COUNT] != before[_I_MAG_COUNT]:
            self._mag_rx.append(rx)
        if outcome not in _UNCOUNTED or cov_flag:
            self._count_new(before[_COUNTERS], rx,
                            lambda reason: self._mag_detail(reason, t, before))
        return None

    @staticmethod
    def _mag_detail(reason, t, before):
        """Return the log detail of ``reason`` for a magnetometer message stamped ``t``."""
        if reason != 'mag_stale' or not before[_I_HAS_LAST_IMU]:
            return ''
        return f'{(int(before[_I_LAST_IMU_NS]) - t) * 1e-9:.6g} s old'

    def run_events(self, events, record_mode='full', stops=(), on_stop=None):
        """Run a batch of events (``estimator.filter.kernel.Events``) through the kernel.

        The same as ``on_imu`` / ``on_mag`` on each event in turn (arrival time = stamp),
        without a Python step per event: the counters, the input rates and the diagnostics'
        state are brought up to date from the batch's outcomes; no log lines are queued (a
        replay does not log).

        With ``stops`` the batch runs in pieces (one kernel call each) and ``on_stop(k)`` is
        called once the events ``[0, stops[k])`` have run, with the core (counters, rates,
        filter state) as after ``run_events`` of just those events: ``diagnostic_status``
        there gives the report that splitting the batch at ``stops[k]`` would give.

        :param events: ``Events`` in arrival order.
        :param record_mode: ``'full'`` or ``'q'``: the columns recorded per IMU event.
        :param stops: non-decreasing event indices in ``[0, len(events)]``.
        :param on_stop: ``f(k)``, called at each stop (needed with ``stops``).
        :returns: ``(RunResult, estimated)``: the result (outcome codes and a record row per
            IMU event, NaN where it yielded no estimate) and the (R,) bool of the rows that
            are estimates.
        """
        done = [0, 0, self._counters.copy()]  # events, record rows, counters taken in

        def catch_up(j, res):
            self._take_outcomes(events, res, done, j)

        def stop(k, res):
            catch_up(stops[k], res)
            on_stop(k)

        stops = list(stops)
        res = self.filter.run(events, record='imu', record_mode=record_mode, stops=stops,
                              on_stop=stop if stops else None)
        catch_up(len(events), res)
        return res, ~np.isnan(res.record[:, 0, 0])

    def _take_outcomes(self, events, res, done, j):
        """Bring counters and input rates up to event ``j`` of a batch being run.

        :param done: ``[events, record rows, counter array]`` taken in so far (updated).
        """
        after = self._counters.copy()
        prev = done[2]
        changed = np.flatnonzero(after != prev)
        if len(changed):
            counters, since = self.counters, self._since_report
            for c in changed.tolist():
                reason = layout.REASONS[c]
                n = int(after[c] - prev[c])
                counters[reason] = counters.get(reason, 0) + n
                since[reason] = since.get(reason, 0) + n
        e0, r0 = done[0], done[1]
        r1 = r0 + int(res.record_events[r0:].searchsorted(j))
        if r1 > r0:
            rows = res.record_events[r0:r1]
            missed = np.isnan(res.record[r0:r1, 0, 0])  # no estimate
            if missed.any():
                rows = rows[~missed]
            if len(rows):
                st = events.stamps[rows[-RATE_WINDOW:]].tolist()
                self._imu_rx.extend(st)
                self._last_imu_rx_ns = st[-1]
        if j > e0:
            used = np.flatnonzero((events.kinds[e0:j] == layout.MAG)
                                  & _MAG_USED[res.reasons[e0:j, 0]])[-RATE_WINDOW:]
            if len(used):
                self._mag_rx.extend(events.stamps[e0 + used].tolist())
        done[:] = [j, r1, after]

    # --- parameters ---------------------------------------------------------------------

    def set_parameters(self, changes):
        """Validate all ``{name: value}`` changes, then apply them all, or none.

        Filter settings are applied as ``KernelEKF.set_settings`` does (state kept). Read-only
        parameters (frames, QoS) cannot change once the core exists.

        :returns: ``(ok, reason)``; ``reason`` is '' on success.
        """
        filter_fields = {f.name: f for f in fields(FilterSettings)}
        node_fields = {f.name: f for f in fields(NodeSettings)}
        fs, ns = self.filter.settings, self.node_settings
        f_changes, n_changes = {}, {}
        for name, value in changes.items():
            if name in filter_fields:
                fld, current, target = filter_fields[name], getattr(fs, name), f_changes
            elif name in node_fields:
                fld, current, target = node_fields[name], getattr(ns, name), n_changes
            else:
                return False, f'unknown parameter {name!r}'
            if fld.metadata.get('read_only') and value != current:
                return False, f'{name} is read-only; it can only be set at start-up'
            target[name] = value
        try:
            new_fs = fs.replaced(**f_changes) if f_changes else fs
            new_ns = ns.replaced(**n_changes) if n_changes else ns
        except ValueError as err:
            return False, str(err)
        if new_fs != fs or new_ns != ns:
            self.filter.set_settings(new_fs, new_ns)
        self.node_settings = new_ns
        return True, ''

    # --- diagnostics --------------------------------------------------------------------

    @staticmethod
    def _rate(times):
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / ((times[-1] - times[0]) * 1e-9)

    def heading_sigma_deg(self):
        """Return the std of the attitude error about the world's vertical axis, degrees.

        The world frames (ENU, NED, NWU) all have z vertical: this is the heading's std,
        from the orientation covariance about the world axes. It grows while the heading is
        held by the gyro alone (no magnetometer, or ``use_mag`` off).
        """
        cov = np.asarray(self.filter.orientation_covariance_world(), dtype=float)
        return math.degrees(math.sqrt(max(float(cov[2, 2]), 0.0)))

    def _mag_silence(self, now_ns):
        """Return the diagnostics problem of a quiet magnetometer, or None (``mag_timeout``).

        With ``use_mag`` and ``mag_timeout`` > 0: no accepted magnetometer message for
        ``mag_timeout`` s (in the clock of ``now_ns``), or none at all for that long since
        the first report.
        """
        timeout = self.node_settings.mag_timeout
        if timeout <= 0.0 or not self.filter.settings.use_mag:
            return None
        last = self._mag_rx[-1] if self._mag_rx else None
        since = (now_ns - (last if last is not None else self._first_status_ns)) * 1e-9
        if since < timeout:
            return None
        if last is None:
            return f'no magnetometer message received in {since:.3g} s'
        return f'no magnetometer message for {since:.3g} s: heading from the gyro only'

    def diagnostic_status(self, now_ns):
        """Return a ``DiagnosticReport`` of the filter and its inputs at time ``now_ns``.

        Levels: ERROR when no IMU message arrived for ``input_timeout`` s (or none at all for
        that long since the first call), or a reason of level ERROR (``REASON_LEVELS``)
        occurred since the previous report; WARN when the IMU is late (no message for
        ``LATE_FRACTION * input_timeout``), the filter is not initialised, the covariance
        trace exceeds ``trace_warn_threshold``, the magnetometer is disturbed or quiet
        (``mag_timeout``: no magnetometer message for that long with ``use_mag``) or a reason of
        level WARN occurred since the previous report (the message names the reasons and
        their counts since then); OK otherwise.

        :param now_ns: the current time in the clock of ``on_imu``'s ``now_ns`` (node: ROS
            time; replay: bag time), int ns.
        """
        now_ns = int(now_ns)
        if self._first_status_ns is None:
            self._first_status_ns = now_ns
        ns = self.node_settings
        f = self.filter
        level, problems = OK, []
        if self._last_imu_rx_ns is None:
            silent = (now_ns - self._first_status_ns) * 1e-9
            since = float('nan')
        else:
            silent = since = (now_ns - self._last_imu_rx_ns) * 1e-9
        if silent >= ns.input_timeout:
            level = ERROR
            problems.append(f'no IMU message for {silent:.3g} s' if self._last_imu_rx_ns
                            is not None else 'no IMU message received')
        elif self._last_imu_rx_ns is None:
            level = WARN
            problems.append('waiting for the first IMU message')
        elif silent >= LATE_FRACTION * ns.input_timeout:
            level = WARN
            problems.append(f'IMU late ({silent:.3g} s)')
        initialized = bool(f.initialized)
        values = [('initialized', str(initialized))]
        mag_disturbed = bool(getattr(f, 'mag_disturbed', False)) and initialized
        if initialized:
            trace = float(f.trace_P)
            if trace > ns.trace_warn_threshold:
                level = max(level, WARN)
                problems.append(f'covariance trace {trace:.3g} > {ns.trace_warn_threshold:g}')
            # On Python floats: the same IEEE operations as numpy's sqrt, 2 * and degrees
            # (bit for bit), without numpy's per-call and per-scalar costs.
            p = f.P
            sigma = [math.degrees(2.0 * _sqrt(x)) for x in (p[0, 0], p[1, 1], p[2, 2])]
            bg = f.gyro_bias.tolist()
            ba = f.accel_bias.tolist()
            q = f.q.tolist()
            values += zip(_STATE_KEYS, _STATE_FORMAT.format(
                trace, *sigma, *bg, *ba, *q, self.heading_sigma_deg()).split('\0'))
        quiet = self._mag_silence(now_ns)
        if quiet is not None:
            level = max(level, WARN)
            problems.append(quiet)
        if mag_disturbed and self.filter.settings.use_mag:
            level = max(level, WARN)
            problems.append('magnetic disturbance: magnetometer updates skipped')
        recent = sorted(self._since_report.items())
        self._since_report = {}
        events = [(k, v) for k, v in recent if REASON_LEVELS.get(k, OK) > OK]
        if events:
            level = max([level] + [REASON_LEVELS[k] for k, _ in events])
            problems.append('since the last report: '
                            + ', '.join(f'{k} {v}' for k, v in events))
        values += zip(_INPUT_KEYS, _INPUT_FORMAT.format(
            self._rate(self._imu_rx), self._rate(self._mag_rx), self.last_dt,
            self.last_nis_accel, self.last_nis_mag, since,
            (now_ns - self._mag_rx[-1]) * 1e-9 if self._mag_rx else float('nan')).split('\0'))
        values += [
            ('imu_gaps_bridged', str(self.counters.get('imu_gap_bridged', 0))),
            ('imu_gaps_reinitialized', str(self.counters.get('imu_gap', 0) +
                                           self.counters.get('imu_gap_inconsistent', 0))),
            ('imu_messages', str(self.imu_count)),
            ('mag_messages', str(self.mag_count)),
            ('use_mag', str(bool(f.settings.use_mag))),
            ('mag_disturbed', str(mag_disturbed)),
        ]
        values += [(f'rejected_{k}' if k != 'reset' else 'resets', str(v))
                   for k, v in sorted(self.counters.items())]
        if level == OK:
            message = 'ok'
        else:
            message = '; '.join(problems)
        return DiagnosticReport(level=level, message=message, values=values)


def _cov9(cov):
    """Return a message's covariance field as a (9,) float array (zeros when absent)."""
    if cov is None:
        return np.zeros(9)
    return np.asarray(cov, dtype=float).reshape(9).copy()
