"""Diagnostics beyond the core's report: the IMU rate check and the status name (no ROS).

``RateCheck`` follows diagnostic_updater's ``FrequencyStatus``: at each report it takes the
number of IMU messages since the oldest of the last ``window`` reports and the time between,
and reports WARN when that rate is below ``min_imu_rate * (1 - imu_rate_tolerance)`` or above
``max_imu_rate * (1 + imu_rate_tolerance)`` (ERROR when no message came in the window), with
the same keys. Off (nothing added) while both bounds are 0.
"""

from collections import deque
from dataclasses import replace

OK, WARN, ERROR = 0, 1, 2
WINDOW = 5  # FrequencyStatusParam's default window_size


def status_name(fully_qualified_name):
    """Return the DiagnosticStatus name of a node: ``<ns/name>: filter``.

    :param fully_qualified_name: e.g. ``/auv/attitude_estimator``.
    """
    return f'{str(fully_qualified_name).lstrip("/")}: filter'


class RateCheck:
    """The expected-rate check of the IMU input (diagnostic_updater's FrequencyStatus).

    :param min_rate: lowest acceptable rate in Hz (0 = no lower bound).
    :param max_rate: highest acceptable rate in Hz (0 = no upper bound).
    :param tolerance: fraction of the bounds the rate may pass them by.
    :param window: number of past reports the rate is measured over.
    """

    def __init__(self, min_rate=0.0, max_rate=0.0, tolerance=0.1, window=WINDOW):
        """Store the bounds; see the class docstring."""
        if min_rate < 0 or max_rate < 0 or tolerance < 0 or int(window) < 1:
            raise ValueError('rates and tolerance must be >= 0 and window >= 1')
        self.min_rate, self.max_rate, self.tolerance = float(min_rate), float(max_rate), \
            float(tolerance)
        self._history = deque(maxlen=int(window) + 1)

    @property
    def enabled(self):
        """Return True when a bound is set."""
        return self.min_rate > 0.0 or self.max_rate > 0.0

    def apply(self, report, count, now_ns):
        """Return ``report`` (a ``core.DiagnosticReport``) with the rate check added.

        :param report: the core's report at ``now_ns``.
        :param count: IMU messages accepted since start-up or the last reset (a running
            total, ``EstimatorCore.imu_count``).
        :param now_ns: the report's time, int ns (the clock of the diagnostics timer).
        """
        if not self.enabled:
            return report
        if self._history and int(count) < self._history[-1][1]:
            self._history.clear()  # the core was reset: its count starts again
        self._history.append((int(now_ns), int(count)))
        t0, c0 = self._history[0]
        events = int(count) - c0
        span = (int(now_ns) - t0) * 1e-9
        rate = events / span if span > 0 else 0.0
        level, text = OK, None
        if len(self._history) < 2:
            text = None  # nothing measured yet
        elif events == 0:
            level, text = ERROR, 'IMU rate: no events recorded'
        elif self.min_rate > 0.0 and rate < self.min_rate * (1.0 - self.tolerance):
            level, text = WARN, f'IMU rate too low ({rate:.4g} Hz < {self.min_rate:g} Hz)'
        elif self.max_rate > 0.0 and rate > self.max_rate * (1.0 + self.tolerance):
            level, text = WARN, f'IMU rate too high ({rate:.4g} Hz > {self.max_rate:g} Hz)'
        values = list(report.values) + [
            ('events_in_window', str(events)),
            ('events_since_startup', str(int(count))),
            ('duration_of_window_s', f'{span:.6g}'),
            ('actual_frequency_hz', f'{rate:.6g}'),
            ('minimum_acceptable_frequency_hz', f'{self.min_rate * (1 - self.tolerance):.6g}'),
            ('maximum_acceptable_frequency_hz',
             f'{self.max_rate * (1 + self.tolerance):.6g}' if self.max_rate else 'inf'),
        ]
        if level > report.level:
            message = text
        elif text is not None and level > OK:
            message = f'{report.message}; {text}'
        else:
            message = report.message
        return replace(report, level=max(level, report.level), message=message, values=values)

    @classmethod
    def from_settings(cls, node_settings):
        """Return the check of ``NodeSettings`` (``min_imu_rate``, ``max_imu_rate``, ...)."""
        ns = node_settings
        return cls(ns.min_imu_rate, ns.max_imu_rate, ns.imu_rate_tolerance)
