"""The rate-proportional angle random walk ``gyro_rate_noise`` (issue 17).

The kernel equals the numpy reference with it (every field after every event, as
``test_accel_model``); it adds exactly ``0.25 (k |w|)^2 dt`` per step to the attitude variance
about each horizontal axis, nothing about the vertical, nothing while the body is still, and
nothing when off.
"""

import numpy as np
import pytest
from reference_cases import motion
from reference_compare import KERNEL
from test_accel_model import compare_every_event

from estimator.filter import layout
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings

needs_kernel = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')

SETTINGS = [  # the switches are common to the sets of a run
    FilterSettings(rest_detection=True, gyro_rate_noise=0.02),
    FilterSettings(rest_detection=True, gyro_rate_noise=0.5, accel_lowpass_time_constant=0.3,
                   accel_external_gain=0.5, accel_noise=1.0),
    FilterSettings(rest_detection=True),
]


@needs_kernel
def test_kernel_equals_the_reference_after_every_event():
    msgs = motion(300, seed=11)
    st = compare_every_event(SETTINGS, msgs, 'rate noise')
    m = len(SETTINGS)
    # The setting reached the covariance: more noise, larger attitude variances.
    p = st.P.reshape(m, 9, 9)
    att = [float(np.trace(p[k, 0:3, 0:3])) for k in range(m)]
    assert att[1] > att[0] > att[2]


def _spin(fs, rate, n=200, rate_hz=100.0):
    """Return the kernel's record (n, NREC) of a body turning at ``rate`` (rad/s) about z.

    Gyro only (no accelerometer update: ``FLAG_NO_ACCEL`` after the first sample), so that
    the attitude covariance is the prediction's alone.
    """
    dt = 1.0 / rate_hz
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * int(round(dt * 1e9))
    values = np.zeros((n, 6))
    values[:, 2] = rate
    values[:, 5] = fs.gravity
    flags = np.full(n, layout.FLAG_NO_ACCEL, dtype=np.int32)
    flags[0] = 0
    kf = KernelFilter(fs)
    rec = kf.run(Events.from_arrays(np.zeros(n, dtype=np.int8), stamps, values, flags),
                 record='imu').record
    return rec[:, 0]


@needs_kernel
def test_the_variance_grows_by_the_rate_squared():
    base = FilterSettings(gyro_bias_noise=0.0, initial_gyro_bias_sigma=0.0)
    k, rate, n = 0.05, 3.0, 200
    sig = layout.RECORD.slice('attitude_sigma')
    var = {}
    for name, fs, w in (('off', base, rate), ('on', base.replaced(gyro_rate_noise=k), rate),
                        ('still', base.replaced(gyro_rate_noise=k), 0.0)):
        rec = _spin(fs, w, n)
        var[name] = rec[-1, sig] ** 2 - rec[0, sig] ** 2  # per body axis, rad^2
    grown = var['on'] - var['off']
    # Full-angle variance: (k |w|)^2 per second over the n - 1 steps of 10 ms, about the
    # level body's x and y (horizontal), none about z (the vertical: the heading).
    want = (k * rate) ** 2 * (n - 1) * 0.01 * np.array([1.0, 1.0, 0.0])
    np.testing.assert_allclose(grown, want, rtol=1e-6, atol=1e-15)
    assert np.array_equal(var['still'], _spin(base, 0.0, n)[-1, sig] ** 2
                          - _spin(base, 0.0, n)[0, sig] ** 2)  # no rotation, no noise
