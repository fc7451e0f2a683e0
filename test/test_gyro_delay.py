"""The IMU's delays ``gyro_delay`` and ``accel_delay`` (issue 17): samples that lag their stamps.

The kernel equals the numpy reference with them (every field after every event, as
``test_accel_model``); ``gyro_delay`` dt/2 is ``gyro_step_rate: latest``; with gyro samples
that lag the motion by ``d`` the compensated attitude follows the truth, the uncompensated one
lags it; with accelerometer samples that lag too, ``accel_delay`` keeps a fast turn from
tilting the estimate.
"""

import math

import numpy as np
import pytest
from reference_cases import events, motion
from reference_compare import KERNEL
from test_accel_model import compare_every_event

from estimator import quaternion as qm
from estimator.filter import layout
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings

needs_kernel = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')

SETTINGS = [  # the switches are common to the sets of a run
    FilterSettings(gyro_delay=0.004),
    FilterSettings(gyro_delay=0.02, gyro_rate_noise=0.01, accel_lowpass_time_constant=0.3,
                   accel_delay=0.004),
    FilterSettings(accel_lowpass_time_constant=0.3, accel_delay=0.02),
    FilterSettings(),
]


@needs_kernel
def test_kernel_equals_the_reference_after_every_event():
    msgs = motion(300, seed=13)
    st = compare_every_event(SETTINGS, msgs, 'delays')
    m = len(SETTINGS)
    q = st.q.reshape(m, 4)
    assert not np.any([np.allclose(q[k], q[3]) for k in range(3)])  # they reached q


RATE_HZ = 100.0


def _turn(fs, delay, n=300):
    """Return ``(estimated q (n, 4), true q (n, 4))`` of a turn about z whose rate ramps.

    The rate is ``a t`` (``a`` = 2 rad/s^2); the gyro samples lag it by ``delay`` (s), the
    accelerometer reads gravity (level: it does not see the heading).
    """
    dt = 1.0 / RATE_HZ
    t = np.arange(n) * dt
    a = 2.0
    values = np.zeros((n, 6))
    values[:, 2] = a * np.maximum(t - delay, 0.0)
    values[:, 5] = fs.gravity
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    kf = KernelFilter(fs)
    rec = kf.run(Events.from_arrays(np.zeros(n, dtype=np.int8), stamps, values),
                 record='imu').record[:, 0]
    yaw = 0.5 * a * t ** 2  # the true heading from the first sample on
    truth = np.column_stack([np.zeros(n), np.zeros(n), np.sin(0.5 * yaw), np.cos(0.5 * yaw)])
    return rec[:, layout.RECORD.slice('q')], truth


def _yaw_error(q, truth):
    """Return the heading error (rad, (n,)) of ``q`` against ``truth``."""
    e = qm.multiply(q, qm.inverse(truth))
    return 2.0 * np.arctan2(e[:, 2], e[:, 3])


@needs_kernel
def test_delayed_samples_are_compensated():
    d = 0.004
    base = FilterSettings(gyro_step_rate='mean')
    late = _yaw_error(*_turn(base, d))
    fixed = _yaw_error(*_turn(base.replaced(gyro_delay=d), d))
    # At 6 rad/s (the end), a 4-ms lag is 0.024 rad of heading; compensated: the ramp's start
    # (the samples before the delay) only, 1e-5 rad.
    assert abs(late[-1]) > 0.02
    assert abs(fixed[-1]) < 1e-4


@needs_kernel
def test_half_a_step_is_the_latest_sample():
    msgs = motion(200, seed=5)
    ev = Events.from_arrays(*events(msgs)[:3])
    latest = KernelFilter(FilterSettings(gyro_step_rate='latest')).run(ev, record='imu').record
    half = KernelFilter(FilterSettings(gyro_delay=0.5 / 100.0)).run(ev, record='imu').record
    qs = layout.RECORD.slice('q')
    assert math.isclose(float(np.max(np.abs(latest[:, 0, qs] - half[:, 0, qs]))), 0.0,
                        abs_tol=1e-12)
