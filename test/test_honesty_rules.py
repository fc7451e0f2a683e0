"""The gyro scale's consider term in the published covariance: ``published_gyro_scale_sigma``.

The kernel equals the numpy reference with it (every state field after every event, and the
recorded covariance); it changes the published covariance only (q, P and the biases are those
of the set without it); on a simulated level body turning about the vertical whose gyro reads
``(1 + e)`` times the rate, ``e`` drawn with the setting's standard deviation, the 6D heading
error grows with the rotation and the published heading variance with it, so that the pooled
heading trace ratio is near 1 (without the term: far above 1, overconfident); with the
magnetometer correcting the heading the term stays small.
"""

import math

import numpy as np
import pytest
from reference_cases import motion
from reference_compare import KERNEL
from test_accel_model import compare_every_event
from test_honesty_published import _records

from estimator import quaternion as qm
from estimator.filter import layout, reference as ref
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings

needs_kernel = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')
OCOV = layout.RECORD.slice('orientation_covariance')


def _sets(use_mag):
    base = FilterSettings(rest_detection=True, use_mag=use_mag)
    return [base.replaced(published_gyro_scale_sigma=0.003),
            base.replaced(published_gyro_scale_sigma=0.002, gyro_scale_sigma=0.01),
            base.replaced(published_gyro_scale_sigma=0.01, published_tilt_variance_scale=0.2,
                          published_heading_variance_scale=0.5),
            base]


@needs_kernel
@pytest.mark.parametrize('use_mag', [True, False])
def test_kernel_equals_the_reference_after_every_event(use_mag):
    st = compare_every_event(_sets(use_mag), motion(250, seed=21), f'consider {use_mag}')
    v = st.f[:, layout.STATE_F.slice('gyro_scale_sensitivity')]
    assert np.all(np.abs(v[:3]).max(axis=1) > 0.0) and np.all(v[3] == 0.0)  # tracked, or not


@needs_kernel
@pytest.mark.parametrize('use_mag', [True, False])
def test_kernel_records_the_reference_covariance_and_the_filter_is_unchanged(use_mag):
    sets = _sets(use_mag)
    msgs = motion(300, seed=17)
    r_rec, r_st = _records(ref, sets, msgs)
    k_rec, k_st = _records(KERNEL, sets, msgs)
    ok = np.isfinite(r_rec[:, :, 0])
    assert np.array_equal(ok, np.isfinite(k_rec[:, :, 0])) and ok.sum() > 200
    # 6D: the kernel's and the reference's NIS differ by 1e-9 relative on this recording
    # with or without the term (set 3 as much), its attitude by 1e-12.
    tol = {'rtol': 1e-10, 'atol': 1e-15} if use_mag else {'rtol': 1e-8, 'atol': 1e-11}
    np.testing.assert_allclose(k_rec[ok], r_rec[ok], **tol)
    # The term is published only: set 0 has the filter (q, P, biases) of set 3.
    for name in ('q', 'P', 'gyro_bias', 'accel_bias'):
        sl = layout.STATE_F.slice(name)
        np.testing.assert_array_equal(k_st.f[0, sl], k_st.f[3, sl])
    c = k_rec[:, :, OCOV].reshape(-1, len(sets), 3, 3)[ok[:, 0]]
    extra = c[:, 0] - c[:, 3]
    assert np.all(np.linalg.eigvalsh(extra) > -1e-15)  # a covariance is added
    assert np.max(extra[:, 2, 2]) > 0.0


def test_the_setting_is_off_by_default_and_checked():
    assert FilterSettings().published_gyro_scale_sigma == 0.0
    for bad in (-0.001, 0.2, math.nan):
        with pytest.raises(ValueError, match='published_gyro_scale_sigma'):
            FilterSettings(published_gyro_scale_sigma=bad)


RATE_HZ = 100.0
SIGMA = 0.003  # the scale errors' standard deviation, drawn and stated
FIELD = np.array([0.0, 20e-6, -40e-6])  # ENU field (T): north and down


def _spin(fs, error, seed, n=3000):
    """Return ``(heading error (n,) rad, published heading variance (n,) rad^2)``.

    A level body turning about the vertical at about 2 rad/s (seeded slow variation); the
    gyro reads ``(1 + error)`` times the rate plus white noise (1e-3 rad/s), the
    accelerometer gravity; with ``fs.use_mag`` a magnetometer sample (noise 0.2 uT) follows
    every IMU sample.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    t = np.arange(n) * dt
    w = 2.0 * (1.0 + 0.3 * np.sin(0.5 * t + rng.uniform(0.0, 2.0 * math.pi)))
    yaw = np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)))
    imu = np.zeros((n, 6))
    imu[:, 2] = (1.0 + error) * w + rng.normal(0.0, 1e-3, n)
    imu[:, 5] = fs.gravity
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    if fs.use_mag:
        c, s = np.cos(yaw), np.sin(yaw)  # the world field in body axes
        mag = np.stack((c * FIELD[0] + s * FIELD[1], -s * FIELD[0] + c * FIELD[1],
                        np.full(n, FIELD[2])), axis=1) + rng.normal(0.0, 2e-7, (n, 3))
        values = np.zeros((2 * n, 6))
        values[0::2], values[1::2, 0:3] = imu, mag
        kinds = np.tile(np.array([layout.IMU, layout.MAG], dtype=np.int8), n)
        ev = Events.from_arrays(kinds, np.repeat(stamps, 2), values)
    else:
        ev = Events.from_arrays(np.zeros(n, dtype=np.int8), stamps, imu)
    rec = KernelFilter(fs).run(ev, record='imu').record[:, 0]
    truth = qm.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    e = qm.multiply(rec[:, 0:4], qm.inverse(truth))
    e = np.where(e[:, 3:] < 0.0, -e, e)
    return 2.0 * np.arctan2(e[:, 2], e[:, 3]), rec[:, OCOV].reshape(-1, 3, 3)[:, 2, 2]


def _heading_trace_ratio(fs, errors):
    sq = var = 0.0
    for k, error in enumerate(errors):
        h, p = _spin(fs, error, seed=k)
        sq, var = sq + np.sum(h[500:] ** 2), var + np.sum(p[500:])
    return sq / var


@needs_kernel
def test_the_6d_heading_of_an_unknown_scale_error_is_honest_with_the_term():
    base = FilterSettings(use_mag=False, gyro_step_rate='mean', gyro_bias_noise=0.0,
                          initial_gyro_bias_sigma=0.0, initial_heading_sigma=1e-3)
    errors = np.random.default_rng(5).normal(0.0, SIGMA, 12)
    without = _heading_trace_ratio(base, errors)
    with_term = _heading_trace_ratio(base.replaced(published_gyro_scale_sigma=SIGMA), errors)
    assert without > 20.0  # P knows the gyro's white noise only
    assert 0.5 < with_term < 2.0, with_term
    # The term is sigma^2 times the rotation squared: it grows with the turn.
    _, p = _spin(base.replaced(published_gyro_scale_sigma=SIGMA), 0.0, seed=1)
    _, p0 = _spin(base, 0.0, seed=1)
    turn = 2.0 * np.arange(len(p)) / RATE_HZ
    np.testing.assert_allclose(p[1000:] - p0[1000:], (SIGMA * turn[1000:]) ** 2, rtol=0.35)


@needs_kernel
def test_the_magnetometer_keeps_the_term_small():
    base = FilterSettings(gyro_step_rate='mean', mag_noise=2e-6)
    _, p = _spin(base.replaced(published_gyro_scale_sigma=SIGMA), SIGMA, seed=2)
    _, p0 = _spin(base, SIGMA, seed=2)
    turn = 2.0 * len(p) / RATE_HZ  # 60 rad: 6D would add (SIGMA turn)^2 = 0.03 rad^2
    assert np.all(p >= p0 - 1e-15)
    assert np.max(p[1000:] - p0[1000:]) < 0.05 * (SIGMA * turn) ** 2
