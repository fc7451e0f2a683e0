"""The kernel's speed-ups keep its results: memoised libm calls and the per-message calls.

The kernel memoises ``dt^3`` and the low-passes' ``exp(-dt / tau)`` per set and call site (a
steady rate repeats the argument). On a recording whose IMU rate changes twice (the memos hit,
miss and hit again) with every feature that has a memo on, the kernel equals the reference
after every event; the same events in one run and split into two runs (the memos start empty
in each) give the same state bit for bit. ``_kernel.imu`` / ``_kernel.mag`` (the node's
per-message calls, ``METH_FASTCALL``) reject a wrong argument count or type with a clear error
and take numpy scalars as floats.
"""

import math

import numpy as np
import pytest
from test_backends import run_both

from estimator import quaternion as quat
from estimator.filter import _kernel, layout
from estimator.filter.kernel import Events, KernelEKF, KernelFilter
from estimator.settings import FilterSettings

T0 = 1_000_000_000
# Every call site of a memo: rest detector (gyro and accelerometer windows, new-field rule's
# gyro low-pass), the world-frame low-pass, the learned reference, the new-field candidate
# (a magnet), and dt^3 in the continuous process noise and in F's series.
MEMO_FEATURES = dict(rest_detection=True, rest_min_duration=0.3,
                     accel_lowpass_time_constant=0.05, mag_reference_time_constant=5.0,
                     mag_norm_tolerance=0.1, mag_dip_tolerance=0.1, mag_new_field_time=0.5,
                     mag_new_field_min_rate=0.0)


def steady_steps(seed, dts=((0.01, 150), (0.004, 100), (0.01, 150))):
    """Return ``Events`` at piecewise-constant rates: (dt s, IMU samples) per piece.

    A magnetometer sample with every IMU sample (same stamp); slow turns, a rest phase, a
    magnet near the sensor for a while.
    """
    rng = np.random.default_rng(seed)
    dt = np.concatenate([np.full(n, d) for d, n in dts])
    n = len(dt)
    t = np.cumsum(dt)
    rate = np.stack([0.5 * np.sin(0.7 * t), 0.3 * np.sin(0.4 * t + 1.0),
                     0.4 * np.sin(0.2 * t + 2.0)], axis=1)
    rate[0:150] = 0.0  # 1.5 s of rest at the first rate
    q = quat.from_euler(0.2, -0.1, 1.0)
    g, m = np.array([0.0, 0.0, 9.80665]), 5e-5 * np.array([0.0, math.cos(1.0), -math.sin(1.0)])
    accel, mag = np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        q = quat.normalize(quat.multiply(q, quat.exp_increment(rate[k], dt[k])))
        accel[k] = quat.rotate_to_body(q, g)
        mag[k] = quat.rotate_to_body(q, m)
    mag[n // 2:n // 2 + 120] *= 1.6
    gyro = rate + np.array([0.01, -0.02, 0.005]) + rng.normal(0.0, 2e-3, (n, 3))
    accel += rng.normal(0.0, 0.05, (n, 3))
    mag += rng.normal(0.0, 5e-7, (n, 3))
    stamps = T0 + np.cumsum(np.round(dt * 1e9).astype(np.int64))
    kinds = np.tile(np.array([layout.IMU, layout.MAG], dtype=np.int8), n)
    values = np.zeros((2 * n, 6))
    values[0::2, 0:3], values[0::2, 3:6], values[1::2, 0:3] = gyro, accel, mag
    return Events.from_arrays(kinds, np.repeat(stamps, 2), values)


@pytest.mark.parametrize('variant', [{}, MEMO_FEATURES])
def test_kernel_equals_reference_at_changing_steady_rates(variant):
    kf, res = run_both([FilterSettings(**variant)], steady_steps(3))
    if variant:  # the memoised branches ran
        st = kf.state
        assert st.zero_rate_updates[0] > 0 and st.skipped_mag_disturbed[0] > 0


def test_a_run_split_in_two_equals_one_run_bit_for_bit():
    ev = steady_steps(4)
    one = KernelFilter([FilterSettings(**MEMO_FEATURES)])
    one.run(ev)
    two = KernelFilter([FilterSettings(**MEMO_FEATURES)])
    half = len(ev.kinds) // 2 + 1  # an odd split: an IMU event last in the first run
    for part in (slice(0, half), slice(half, None)):
        two.run(Events.from_arrays(ev.kinds[part], ev.stamps[part], ev.values[part]))
    assert np.array_equal(one.state.f, two.state.f, equal_nan=True)
    assert np.array_equal(one.state.i, two.state.i)


def test_per_message_calls_reject_bad_arguments():
    ekf = KernelEKF(FilterSettings())
    b = ekf._bound
    with pytest.raises(TypeError, match='imu\\(\\) takes 9 arguments \\(8 given\\)'):
        _kernel.imu(b, T0, 0.0, 0.0, 0.0, 0.0, 0.0, 9.8)
    with pytest.raises(TypeError, match='mag\\(\\) takes 6 arguments \\(7 given\\)'):
        _kernel.mag(b, T0, 1e-5, 0.0, 0.0, 0, 0)
    with pytest.raises(TypeError):
        _kernel.imu(b, T0, 'x', 0.0, 0.0, 0.0, 0.0, 9.8, 0)
    with pytest.raises(TypeError):
        _kernel.mag(b, 1.5, 1e-5, 0.0, 0.0, 0)
    with pytest.raises(OverflowError, match='int32'):
        _kernel.mag(b, T0, 1e-5, 0.0, 0.0, 2 ** 40)
    with pytest.raises(ValueError):
        _kernel.imu(object(), T0, 0.0, 0.0, 0.0, 0.0, 0.0, 9.8, 0)
    # nothing reached the filter
    assert ekf.counter_array().sum() == 0 and not ekf.initialized


def test_per_message_calls_take_numpy_scalars_as_floats():
    a, b = KernelEKF(FilterSettings()), KernelEKF(FilterSettings())
    g, acc, m = [0.01, -0.02, 0.03], [0.1, 0.2, 9.7], [0.0, 2e-5, -4e-5]
    for k in range(3):
        t = T0 + k * 10_000_000
        assert a.mag(t, m) == b.mag(np.int64(t), np.array(m))
        assert a.imu(t, g, acc) == b.imu(np.int64(t), np.array(g), np.array(acc))
    assert a.initialized and np.array_equal(a.state.f, b.state.f, equal_nan=True)
