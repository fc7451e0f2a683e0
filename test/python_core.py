"""The filter as it was before the compiled kernel: ``EstimatorCore``'s rules driving AttitudeEKF.

The test oracle of ``test_kernel.py``: the core's input rules as Python code (moved here from
``estimator/core.py`` when the core began to drive the kernel), calling ``AttitudeEKF`` per
message. It counts reasons in ``counters`` and keeps the stamp state, as the core did.
"""

import math

import numpy as np

from estimator.core import _cov9, _first, _vec, ImuEstimate, message_covariance, stamp_ns
from estimator.ekf import AttitudeEKF
from estimator.filter.layout import GAP_MAX_SIGMA, PLAUSIBLE_ACCEL, PLAUSIBLE_GYRO, \
    PLAUSIBLE_MAG
from estimator.settings import FilterSettings, NodeSettings


def _finite(t):
    return math.isfinite(t[0]) and math.isfinite(t[1]) and math.isfinite(t[2])


def _max_abs(t):
    return max(abs(t[0]), abs(t[1]), abs(t[2]))


class PythonCore:
    """``EstimatorCore`` of before the kernel: its rules in Python around ``AttitudeEKF``.

    :param filter_settings: ``FilterSettings``.
    :param node_settings: ``NodeSettings``.
    """

    def __init__(self, filter_settings=None, node_settings=None):
        self.filter = AttitudeEKF(filter_settings if filter_settings is not None
                                  else FilterSettings())
        self.node_settings = node_settings if node_settings is not None else NodeSettings()
        self.counters = {}
        self._last_imu_ns = None
        self._pending_mag = None
        self._filter_mag_skips = 0
        self.last_dt = float('nan')
        self.last_nis_accel = float('nan')
        self.last_nis_mag = float('nan')
        self.imu_count = 0
        self.mag_count = 0
        self._imu_rx = []
        self._mag_rx = []
        self._last_imu_rx_ns = None

    def _count(self, reason, now_ns=None, detail=''):
        """Count ``reason`` (the core's counter; no log lines here)."""
        self.counters[reason] = self.counters.get(reason, 0) + 1

    def _restart(self):
        """Reset the filter for a re-initialisation from the current message (jump, gap)."""
        self.filter.reset()
        self._pending_mag = None
        self._filter_mag_skips = 0
        self.last_dt = float('nan')

    def on_imu(self, msg, now_ns=None):
        """Apply the rules to an Imu message in Python; return its ImuEstimate or None."""
        t = stamp_ns(msg.header.stamp)
        rx = t if now_ns is None else int(now_ns)
        gyro = _vec(msg.angular_velocity)
        accel = _vec(msg.linear_acceleration)
        if not (_finite(gyro) and _finite(accel)):
            self._count('imu_nonfinite', rx)
            return None
        if _max_abs(gyro) > PLAUSIBLE_GYRO or _max_abs(accel) > PLAUSIBLE_ACCEL:
            self._count('imu_implausible', rx)
            return None
        if _first(getattr(msg, 'angular_velocity_covariance', None)) == -1.0:
            self._count('imu_no_gyro', rx)
            return None
        if t == 0:
            self._count('imu_zero_stamp', rx)
            return None
        ns = self.node_settings
        f = self.filter
        last = self._last_imu_ns
        bridged = False
        if last is not None and f.initialized:
            dt_ns = t - last
            if dt_ns == 0:
                self._count('imu_duplicate_stamp', rx)
                return None
            if dt_ns < 0:
                if -dt_ns <= ns.time_jump_threshold * 1e9:
                    self._count('imu_out_of_order', rx, f'{-dt_ns * 1e-9:.6g} s older')
                    return None
                self._count('time_jump_back', rx, f'by {-dt_ns * 1e-9:.6g} s')
                self._restart()
            elif dt_ns > ns.max_dt * 1e9:
                if dt_ns > ns.max_gap * 1e9:
                    self._count('imu_gap', rx)
                    self._restart()
                else:
                    bridged = True
        accel_cov = getattr(msg, 'linear_acceleration_covariance', None)
        accel_given = _first(accel_cov) != -1.0
        try:
            if not f.initialized:
                if not self._initialize(t, gyro, accel, accel_given, rx):
                    return None
            else:
                dt = (t - self._last_imu_ns) * 1e-9
                self.last_dt = dt
                if bridged:  # reference.filter_predict's bridge: exact, mean rate
                    kept = f._exact, f._mean_rate
                    f._exact = f._mean_rate = True
                    f.predict(np.array(gyro), dt)
                    f._exact, f._mean_rate = kept
                else:
                    f.predict(np.array(gyro), dt)
                if bridged:  # reference.gap_covariance
                    sigma = min(ns.gap_rate_uncertainty * dt, GAP_MAX_SIGMA)
                    f._P[0:3, 0:3] += 0.25 * sigma * sigma * np.eye(3)
                self._last_imu_ns = t
                skip = self._accel_skip_reason(gyro, accel, accel_given)
                if skip is not None:
                    self._count(skip, rx)
                    self.last_nis_accel = float('nan')
                else:
                    r = None
                    if ns.use_message_covariance:
                        r = message_covariance(accel_cov)
                        if r is False:
                            self._count('accel_cov_invalid', rx)
                            r = None
                    res = f.update_accel(np.array(accel), r)
                    self.last_nis_accel = res.nis
                    if not res.accepted:
                        self._count(_reason('accel', res.reason), rx)
                if bridged:
                    nis = self.last_nis_accel
                    if ns.gap_nis_threshold > 0.0 and nis > ns.gap_nis_threshold:
                        self._count('imu_gap_inconsistent', rx)
                        self._restart()
                        if not self._initialize(t, gyro, accel, accel_given, rx):
                            return None
                    else:
                        self._count('imu_gap_bridged', rx)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
            self._count('filter_nonfinite', rx, str(err))
            self._restart()
            return None
        q = f.q
        trace = f.trace_P
        if not (math.isfinite(trace) and math.isfinite(q[0] + q[1] + q[2] + q[3])):
            self._count('filter_nonfinite', rx)
            self._restart()
            return None
        self.imu_count += 1
        self._last_imu_rx_ns = rx
        self._imu_rx.append(rx)
        return ImuEstimate(
            stamp_ns=t, frame_id=msg.header.frame_id,
            orientation=q,
            orientation_covariance=np.asarray(f.orientation_covariance_world(),
                                              dtype=float).reshape(9).copy(),
            angular_velocity=np.array(gyro),
            angular_velocity_covariance=_cov9(getattr(msg, 'angular_velocity_covariance',
                                                      None)),
            linear_acceleration=np.array(accel),
            linear_acceleration_covariance=_cov9(accel_cov))

    def _initialize(self, t, gyro, accel, accel_given, rx):
        """Initialise the filter from an IMU message; False (counted) when it has no tilt."""
        f = self.filter
        unusable = self._accel_skip_reason(gyro, accel, accel_given)
        if unusable is not None:  # no tilt from it: wait for a usable sample
            self._count('imu_no_tilt', rx, unusable)
            return False
        try:
            f.initialize(np.array(accel), self._pending_mag if f.settings.use_mag else None)
        except ValueError:  # a zero accelerometer reading gives no tilt
            self._count('imu_no_tilt', rx)
            return False
        self._last_imu_ns = t
        return True

    def _accel_skip_reason(self, gyro, accel, accel_given):
        """Return why the accelerometer update of a message is skipped, or None."""
        ns = self.node_settings
        if not accel_given:
            return 'accel_not_provided'
        if ns.max_accel > 0.0 and _max_abs(accel) >= ns.max_accel:
            return 'accel_saturated'
        if ns.max_gyro_rate > 0.0 and _max_abs(gyro) >= ns.max_gyro_rate:
            return 'gyro_saturated'
        norm = math.sqrt(accel[0] * accel[0] + accel[1] * accel[1] + accel[2] * accel[2])
        if norm < ns.free_fall_threshold:
            return 'accel_free_fall'
        thr = ns.accel_rejection_threshold
        if thr > 0.0 and abs(norm - self.filter.settings.gravity) > thr:
            return 'accel_off_gravity'
        return None

    def on_mag(self, msg, now_ns=None):
        """Apply the rules to a MagneticField message in Python (tesla, body axes)."""
        t = stamp_ns(msg.header.stamp)
        rx = t if now_ns is None else int(now_ns)
        m = _vec(msg.magnetic_field)
        if not _finite(m):
            self._count('mag_nonfinite', rx)
            return None
        if _max_abs(m) > PLAUSIBLE_MAG:
            self._count('mag_implausible', rx)
            return None
        if t == 0:
            self._count('mag_zero_stamp', rx)
            return None
        f = self.filter
        ns = self.node_settings
        if f.initialized and self._last_imu_ns is not None and \
                self._last_imu_ns - t > ns.mag_max_lag * 1e9:
            self._count('mag_stale', rx, f'{(self._last_imu_ns - t) * 1e-9:.6g} s old')
            return None
        self.mag_count += 1
        self._mag_rx.append(rx)
        mag = np.array(m)
        if not f.initialized:
            self._pending_mag = mag
            return None
        if not f.settings.use_mag:
            return None
        r = None
        if ns.use_message_covariance:
            r = message_covariance(getattr(msg, 'magnetic_field_covariance', None))
            if r is False:
                self._count('mag_cov_invalid', rx)
                r = None
        try:
            res = f.update_mag(mag, r)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
            self._count('filter_nonfinite', rx, str(err))
            self._restart()
            return None
        self.last_nis_mag = res.nis
        if not res.accepted:
            self._count(_reason('mag', res.reason), rx)
        q = f.q
        if not (math.isfinite(f.trace_P) and math.isfinite(q[0] + q[1] + q[2] + q[3])):
            self._count('filter_nonfinite', rx)
            self._restart()
        return None


def _reason(prefix, reason):
    """Return the counter name of a filter rejection: ``<prefix>_<reason>`` (no doubling)."""
    if not reason:
        return f'{prefix}_rejected'
    return reason if reason.startswith(prefix + '_') else f'{prefix}_{reason}'
