"""The gyro scale-factor calibration ``gyro_scale_x``, ``_y``, ``_z`` (issue 13, 6D heading).

The kernel equals the numpy reference with it (every field after every event, as
``test_accel_model``); the defaults (1) leave the filter bit for bit unchanged; a simulated
gyro that reads ``(1 + e)`` times the true rate turns the 6D heading by ``e`` times the
rotation, and the calibration ``1 / (1 + e)`` removes that drift to the integrator's accuracy;
out-of-range values are refused with a clear error.
"""

import math

import numpy as np
import pytest
from reference_cases import motion
from reference_compare import KERNEL
from test_accel_model import compare_every_event

from estimator import quaternion as qm
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings

needs_kernel = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')


def _scaled_sets():
    """Return four sets of one run: two calibrations (one with the delays), online, none."""
    base = FilterSettings(rest_detection=True)
    return [base.replaced(gyro_scale_x=1.01, gyro_scale_y=0.98, gyro_scale_z=1.003),
            base.replaced(gyro_scale_z=0.95, gyro_delay=0.004, accel_delay=0.004,
                          accel_lowpass_time_constant=0.3),
            base.replaced(gyro_scale_sigma=0.01),
            base]


@needs_kernel
@pytest.mark.parametrize('seed', [17, 18])
def test_kernel_equals_the_reference_after_every_event(seed):
    sets = _scaled_sets()
    q = compare_every_event(sets, motion(250, seed=seed), f'gyro scale {seed}').q
    q = q.reshape(len(sets), 4)
    assert not any(np.allclose(q[k], q[-1]) for k in range(len(sets) - 1))  # they reached q


RATE_HZ = 100.0


def _spin(fs, rate, error, seed, n=1500):
    """Return ``(estimated q (n, 4), true q (n, 4))`` of a level body turning about z.

    The true rate is ``rate`` (rad/s) plus a seeded slow variation; the gyro reads
    ``(1 + error)`` times it plus white noise (1e-3 rad/s); the accelerometer reads gravity
    (level: it does not see the heading, as in 6D).
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    t = np.arange(n) * dt
    w = rate * (1.0 + 0.3 * np.sin(0.7 * t + rng.uniform(0.0, 2.0 * math.pi)))
    values = np.zeros((n, 6))
    values[:, 2] = (1.0 + error) * w + rng.normal(0.0, 1e-3, n)
    values[:, 5] = fs.gravity
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    kf = KernelFilter(fs)
    rec = kf.run(Events.from_arrays(np.zeros(n, dtype=np.int8), stamps, values),
                 record='imu', record_mode='q').record
    yaw = np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)))
    truth = qm.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    return rec[:, 0, 0:4], truth


def _heading_error_deg(q, truth):
    e = qm.multiply(q, qm.inverse(truth))
    return np.degrees(np.abs(2.0 * np.arctan2(e[:, 2], e[:, 3])))


@needs_kernel
@pytest.mark.parametrize('seed', [1, 2, 3])
def test_a_simulated_scale_error_is_removed(seed):
    base = FilterSettings(gyro_step_rate='mean', gyro_bias_noise=0.0,
                          initial_gyro_bias_sigma=0.0)
    error, rate = 0.01, 3.0  # 1 % at about 170 deg/s: 45 rad of rotation in 15 s
    q, truth = _spin(base, rate, error, seed)
    drift = _heading_error_deg(q, truth)
    turned = math.degrees(rate * 15.0)
    # Uncalibrated: the heading is off by about e times the rotation (within 20 %).
    assert drift[-1] == pytest.approx(error * turned, rel=0.2)
    fixed = base.replaced(gyro_scale_z=1.0 / (1.0 + error))
    q, truth = _spin(fixed, rate, error, seed)
    # Calibrated: the noise's random walk only (1e-3 rad/s over 15 s: ~0.01 deg).
    assert np.max(_heading_error_deg(q, truth)) < 0.05 * drift[-1]
    assert np.max(_heading_error_deg(q, truth)) < 0.1


@needs_kernel
def test_the_default_is_bit_for_bit_unchanged():
    msgs = motion(200, seed=5)
    base = FilterSettings(rest_detection=True)
    one = base.replaced(gyro_scale_x=1.0, gyro_scale_y=1.0, gyro_scale_z=1.0)
    a = compare_every_event([base, one], msgs, 'gyro scale default')
    q = a.q.reshape(2, 4)
    assert np.array_equal(q[0], q[1])


@pytest.mark.parametrize('value', [0.0, -1.0, 0.4, 2.5, math.nan])
def test_an_implausible_scale_is_refused(value):
    with pytest.raises(ValueError, match='gyro_scale_y'):
        FilterSettings(gyro_scale_y=value)


def _roll(fs, rate, error, seed, n=3000):
    """Return the kernel's state after a body rolling about its x axis (horizontal) for n/100 s.

    The gyro's x reads ``(1 + error)`` times the true rate ``rate`` (rad/s) plus white noise
    (1e-3 rad/s); the accelerometer reads the true gravity in body axes plus white noise
    (0.05 m/s^2): the tilt the scale error turns is observed.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    t = np.arange(n) * dt
    w = rate * (1.0 + 0.3 * np.sin(0.5 * t + rng.uniform(0.0, 2.0 * math.pi)))
    angle = np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)))
    truth = qm.from_axis_angle(np.array([1.0, 0.0, 0.0]), angle)
    values = np.zeros((n, 6))
    values[:, 0] = (1.0 + error) * w + rng.normal(0.0, 1e-3, n)
    values[:, 3:6] = qm.rotation_matrix(truth) @ np.array([0.0, 0.0, fs.gravity])
    values[:, 3:6] += rng.normal(0.0, 0.05, (n, 3))
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    kf = KernelFilter(fs)
    kf.run(Events.from_arrays(np.zeros(n, dtype=np.int8), stamps, values))
    return kf.state


@needs_kernel
@pytest.mark.parametrize('seed', [1, 2, 3])
def test_the_online_estimate_learns_a_scale_error_from_the_tilt(seed):
    error = 0.01  # the x reading 1 % high: the rate is 1 / 1.01 times it, s = -0.0099
    base = FilterSettings(use_mag=False, gyro_noise=1e-3, accel_noise=0.5)
    st = _roll(base.replaced(gyro_scale_sigma=0.02), 2.0, error, seed)
    s = st.gyro_scale_error[0]
    sigma = np.sqrt(np.diag(st.gyro_scale_covariance[0].reshape(3, 3)))
    want = 1.0 / (1.0 + error) - 1.0
    assert abs(s[0] - want) < 0.1 * abs(want)
    assert abs(s[0] - want) < 3.0 * sigma[0]  # the claimed uncertainty covers the error
    assert sigma[0] < 0.1 * 0.02  # learned: the prior 2 % shrank
    # y and z never turned: their scales stay at the prior (no information).
    assert np.all(np.abs(s[1:]) < 1e-3) and np.all(sigma[1:] > 0.9 * 0.02)
    # Off: nothing learned.
    off = _roll(base, 2.0, error, seed)
    assert np.array_equal(off.gyro_scale_error[0], np.zeros(3))
