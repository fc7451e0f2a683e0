"""The one adapter from sensor messages to filter calls, shared by the node and the replay.

``EstimatorCore`` takes duck-typed ``sensor_msgs/Imu`` and ``sensor_msgs/MagneticField``
messages (rclpy or rosbags classes: same field names) and drives ``AttitudeEKF``:

1. The first valid IMU message initialises the filter from its accelerometer (and from the
   latest magnetometer message when one has arrived and ``use_mag`` is on) and already yields
   an estimate: one estimate per IMU message from the first one on.
2. Every later IMU message: ``dt`` from the previous IMU header stamp, ``predict`` with its
   gyro, then ``update_accel`` with its accelerometer.
3. Every magnetometer message: ``update_mag`` when it arrives (no pairing by stamp), when
   ``use_mag`` is on and the filter is initialised; before that the latest one is kept for the
   initialisation.

Input hygiene: a message with a non-finite value is rejected (counted as
``imu_nonfinite`` / ``mag_nonfinite``); an IMU ``dt <= 0`` skips the prediction (counted as
``imu_dt_nonpositive``; the update still runs and the stamp does not move backwards). The
filter's own rejections are counted as ``accel_<reason>`` / ``mag_<reason>``.

No ROS import here: stamps are read as ``msg.header.stamp.sec`` / ``.nanosec`` and handled as
int nanoseconds.
"""

from collections import deque
from dataclasses import dataclass, fields
import math

import numpy as np

from estimator.ekf import AttitudeEKF
from estimator.settings import FilterSettings, NodeSettings

OK, WARN, ERROR = 0, 1, 2

# Diagnostics WARN when no IMU message arrived for this fraction of input_timeout.
LATE_FRACTION = 0.5
# Number of recent message times the input rates are measured over.
RATE_WINDOW = 200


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


def _finite(t):
    return math.isfinite(t[0]) and math.isfinite(t[1]) and math.isfinite(t[2])


def _fmt(x):
    return f'{x:.6g}'


class EstimatorCore:
    """Turn IMU and magnetometer messages into filter calls and estimates.

    :param filter_settings: ``FilterSettings`` of the filter (default: defaults).
    :param node_settings: ``NodeSettings`` of the front end (diagnostics, frames).
    """

    def __init__(self, filter_settings=None, node_settings=None):
        self.filter = AttitudeEKF(filter_settings if filter_settings is not None
                                  else FilterSettings())
        self.node_settings = node_settings if node_settings is not None else NodeSettings()
        self.counters = {}
        self._clear_state()

    # --- state --------------------------------------------------------------------------

    def _clear_state(self):
        self._last_imu_ns = None
        self._last_imu_rx_ns = None
        self._pending_mag = None
        self._imu_rx = deque(maxlen=RATE_WINDOW)
        self._mag_rx = deque(maxlen=RATE_WINDOW)
        self._first_status_ns = None
        self.last_dt = float('nan')
        self.last_nis_accel = float('nan')
        self.last_nis_mag = float('nan')
        self.imu_count = 0
        self.mag_count = 0

    def _count(self, reason):
        self.counters[reason] = self.counters.get(reason, 0) + 1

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

    def on_imu(self, msg, now_ns=None):
        """Process one ``sensor_msgs/Imu``; return its ``ImuEstimate``, or None if rejected.

        :param msg: the message (rclpy or rosbags class).
        :param now_ns: arrival time in the clock later passed to ``diagnostic_status``, int ns;
            default: the header stamp (right for a replay in bag time).
        """
        t = stamp_ns(msg.header.stamp)
        gyro = _vec(msg.angular_velocity)
        accel = _vec(msg.linear_acceleration)
        if not (_finite(gyro) and _finite(accel)):
            self._count('imu_nonfinite')
            return None
        f = self.filter
        if not f.initialized:
            try:
                f.initialize(np.array(accel), self._pending_mag
                             if f.settings.use_mag else None)
            except ValueError:  # a zero accelerometer reading gives no tilt
                self._count('imu_no_tilt')
                return None
            self._last_imu_ns = t
        else:
            dt_ns = t - self._last_imu_ns
            if dt_ns <= 0:
                self._count('imu_dt_nonpositive')
            else:
                dt = dt_ns * 1e-9
                self.last_dt = dt
                f.predict(np.array(gyro), dt)
                self._last_imu_ns = t
            res = f.update_accel(np.array(accel))
            self.last_nis_accel = res.nis
            if not res.accepted:
                self._count(f'accel_{res.reason}' if res.reason else 'accel_rejected')
        self.imu_count += 1
        rx = t if now_ns is None else int(now_ns)
        self._last_imu_rx_ns = rx
        self._imu_rx.append(rx)
        return ImuEstimate(
            stamp_ns=t, frame_id=msg.header.frame_id,
            orientation=f.q.copy(),
            orientation_covariance=np.asarray(f.orientation_covariance_world(),
                                              dtype=float).reshape(9).copy(),
            angular_velocity=np.array(gyro),
            angular_velocity_covariance=np.asarray(msg.angular_velocity_covariance,
                                                   dtype=float).reshape(9).copy(),
            linear_acceleration=np.array(accel),
            linear_acceleration_covariance=np.asarray(msg.linear_acceleration_covariance,
                                                      dtype=float).reshape(9).copy())

    def on_mag(self, msg, now_ns=None):
        """Process one ``sensor_msgs/MagneticField`` (tesla, body axes).

        :param msg: the message (rclpy or rosbags class).
        :param now_ns: arrival time, int ns (see ``on_imu``).
        """
        m = _vec(msg.magnetic_field)
        if not _finite(m):
            self._count('mag_nonfinite')
            return None
        self.mag_count += 1
        self._mag_rx.append(stamp_ns(msg.header.stamp) if now_ns is None else int(now_ns))
        mag = np.array(m)
        f = self.filter
        if not f.initialized:
            self._pending_mag = mag
            return None
        if not f.settings.use_mag:
            return None
        res = f.update_mag(mag)
        self.last_nis_mag = res.nis
        if not res.accepted:
            self._count(f'mag_{res.reason}' if res.reason else 'mag_rejected')
        return None

    # --- parameters ---------------------------------------------------------------------

    def set_parameters(self, changes):
        """Validate all ``{name: value}`` changes, then apply them all, or none.

        Filter settings are applied with ``AttitudeEKF.set_settings`` (state kept). Read-only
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
        if new_fs != fs:
            self.filter.set_settings(new_fs)
        self.node_settings = new_ns
        return True, ''

    # --- diagnostics --------------------------------------------------------------------

    @staticmethod
    def _rate(times):
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / ((times[-1] - times[0]) * 1e-9)

    def diagnostic_status(self, now_ns):
        """Return a ``DiagnosticReport`` of the filter and its inputs at time ``now_ns``.

        Levels: ERROR when no IMU message arrived for ``input_timeout`` s (or none at all for
        that long since the first call); WARN when the IMU is late (no message for
        ``LATE_FRACTION * input_timeout``), the filter is not initialised or the covariance
        trace exceeds ``trace_warn_threshold``; OK otherwise.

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
        values = [('initialized', str(bool(f.initialized)))]
        if f.initialized:
            trace = float(f.trace_P)
            if trace > ns.trace_warn_threshold:
                level = max(level, WARN)
                problems.append(f'covariance trace {trace:.3g} > {ns.trace_warn_threshold:g}')
            sigma = np.degrees(np.asarray(f.attitude_sigma, dtype=float))
            bg = np.asarray(f.gyro_bias, dtype=float)
            ba = np.asarray(f.accel_bias, dtype=float)
            q = f.q
            values += [('covariance_trace', _fmt(trace))]
            values += [(f'attitude_sigma_{a}_deg', _fmt(s)) for a, s in zip('xyz', sigma)]
            values += [(f'gyro_bias_{a}_rad_s', _fmt(b)) for a, b in zip('xyz', bg)]
            values += [(f'accel_bias_{a}_m_s2', _fmt(b)) for a, b in zip('xyz', ba)]
            values += [('orientation_xyzw', ' '.join(_fmt(c) for c in q))]
        values += [
            ('imu_rate_hz', _fmt(self._rate(self._imu_rx))),
            ('mag_rate_hz', _fmt(self._rate(self._mag_rx))),
            ('last_dt_s', _fmt(self.last_dt)),
            ('last_nis_accel', _fmt(self.last_nis_accel)),
            ('last_nis_mag', _fmt(self.last_nis_mag)),
            ('time_since_last_imu_s', _fmt(since)),
            ('imu_messages', str(self.imu_count)),
            ('mag_messages', str(self.mag_count)),
            ('use_mag', str(bool(f.settings.use_mag))),
        ]
        values += [(f'rejected_{k}' if k != 'reset' else 'resets', str(v))
                   for k, v in sorted(self.counters.items())]
        if level == OK:
            message = 'ok'
        else:
            message = '; '.join(problems)
        return DiagnosticReport(level=level, message=message, values=values)
