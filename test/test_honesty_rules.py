"""Consider terms of the published covariance: ``published_gyro_scale_sigma``, ``_accel_bias_``.

The kernel equals the numpy reference with them (every state field after every event, and the
recorded covariance); they change the published covariance only (q, P and the biases are those
of the set without them); on a simulated level body turning about the vertical whose gyro reads
``(1 + e)`` times the rate, ``e`` drawn with the setting's standard deviation, the 6D heading
error grows with the rotation and the published heading variance with it, so that the pooled
heading trace ratio is near 1 (without the term: far above 1, overconfident); with the
magnetometer correcting the heading the term stays small. An accelerometer bias the filter
does not estimate (frozen), drawn with ``published_accel_bias_sigma``: the pooled tilt trace
ratio near 1 with the term (exactly ``(sigma / g)^2`` added to each horizontal axis), far above
without.
"""

import math

import numpy as np
import pytest
from reference_cases import motion
from reference_compare import KERNEL
from test_accel_model import compare_every_event
from test_honesty_published import _records

from estimator import metrics, quaternion as qm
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
                          published_heading_variance_scale=0.5, published_accel_bias_sigma=0.05),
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


def test_the_settings_are_off_by_default_and_checked():
    fs = FilterSettings()
    assert fs.published_gyro_scale_sigma == 0.0 == fs.published_accel_bias_sigma
    for bad in (-0.001, 0.2, math.nan):
        with pytest.raises(ValueError, match='published_gyro_scale_sigma'):
            FilterSettings(published_gyro_scale_sigma=bad)
    for bad in (-0.001, 11.0, math.nan):
        with pytest.raises(ValueError, match='published_accel_bias_sigma'):
            FilterSettings(published_accel_bias_sigma=bad)


RATE_HZ = 100.0
SIGMA = 0.003  # the scale errors' standard deviation, drawn and stated
FIELD = np.array([0.0, 20e-6, -40e-6])  # ENU field (T): north and down


def _spin(fs, error, seed, n=3000, rate=2.0, accel_bias=(0.0, 0.0, 0.0)):
    """Return ``(attitude error (n, 3) rad, published covariance (n, 3, 3) rad^2)``, world.

    A level body turning about the vertical at about ``rate`` rad/s (seeded slow variation);
    the gyro reads ``(1 + error)`` times the rate plus white noise (1e-3 rad/s), the
    accelerometer gravity plus ``accel_bias`` (m/s^2, body) and white noise (0.01 m/s^2);
    with ``fs.use_mag`` a magnetometer sample (noise 0.2 uT) follows every IMU sample.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    t = np.arange(n) * dt
    w = rate * (1.0 + 0.3 * np.sin(0.5 * t + rng.uniform(0.0, 2.0 * math.pi)))
    yaw = np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)))
    imu = np.zeros((n, 6))
    imu[:, 2] = (1.0 + error) * w + rng.normal(0.0, 1e-3, n)
    imu[:, 3:6] = np.array((0.0, 0.0, fs.gravity)) + np.asarray(accel_bias) + rng.normal(
        0.0, 0.01, (n, 3))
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
    return metrics.rotation_vector_world(e), rec[:, OCOV].reshape(-1, 3, 3)


def _heading_trace_ratio(fs, errors):
    sq = var = 0.0
    for k, error in enumerate(errors):
        e, c = _spin(fs, error, seed=k)
        sq, var = sq + np.sum(e[500:, 2] ** 2), var + np.sum(c[500:, 2, 2])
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
    p = _spin(base.replaced(published_gyro_scale_sigma=SIGMA), 0.0, seed=1)[1][:, 2, 2]
    p0 = _spin(base, 0.0, seed=1)[1][:, 2, 2]
    turn = 2.0 * np.arange(len(p)) / RATE_HZ
    np.testing.assert_allclose(p[1000:] - p0[1000:], (SIGMA * turn[1000:]) ** 2, rtol=0.35)


@needs_kernel
def test_the_magnetometer_keeps_the_term_small():
    base = FilterSettings(gyro_step_rate='mean', mag_noise=2e-6)
    p = _spin(base.replaced(published_gyro_scale_sigma=SIGMA), SIGMA, seed=2)[1][:, 2, 2]
    p0 = _spin(base, SIGMA, seed=2)[1][:, 2, 2]
    turn = 2.0 * len(p) / RATE_HZ  # 60 rad: 6D would add (SIGMA turn)^2 = 0.03 rad^2
    assert np.all(p >= p0 - 1e-15)
    assert np.max(p[1000:] - p0[1000:]) < 0.05 * (SIGMA * turn) ** 2


BIAS_SIGMA = 0.05  # m/s^2 per axis, drawn and stated


@needs_kernel
def test_a_frozen_accelerometer_bias_is_honest_with_the_term():
    """The tilt trace ratio of biases drawn with the term's sigma: near 1 with it, not without."""
    base = FilterSettings(use_mag=False, accel_bias_noise=0.0, initial_accel_bias_sigma=1e-6)
    with_term = base.replaced(published_accel_bias_sigma=BIAS_SIGMA)
    biases = np.random.default_rng(7).normal(0.0, BIAS_SIGMA, (12, 3))
    sums = {'without': [0.0, 0.0], 'with': [0.0, 0.0]}
    tilt = (BIAS_SIGMA / base.gravity) ** 2 * np.eye(2)
    for k, b in enumerate(biases):
        runs = {name: _spin(fs, 0.0, seed=k, n=2000, rate=0.2, accel_bias=b)
                for name, fs in (('without', base), ('with', with_term))}
        for name, (e, c) in runs.items():
            sums[name][0] += np.sum(e[500:, 0:2] ** 2)
            sums[name][1] += np.sum(c[500:, 0, 0] + c[500:, 1, 1])
        c, c0 = runs['with'][1], runs['without'][1]
        np.testing.assert_allclose(c[:, 0:2, 0:2] - c0[:, 0:2, 0:2],
                                   np.broadcast_to(tilt, (len(c), 2, 2)), rtol=1e-9, atol=1e-15)
        np.testing.assert_array_equal(c[:, 2], c0[:, 2])
    without = sums['without'][0] / sums['without'][1]
    with_ratio = sums['with'][0] / sums['with'][1]
    assert without > 5.0, without
    assert 0.5 < with_ratio < 2.0, with_ratio
