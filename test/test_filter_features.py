"""The filter's robustness features: rest detection, external acceleration, gates.

Synthetic, seeded scenarios in ENU: a body turning at a constant rate (or at rest) with exact
truth, gyro bias and white noise; the accelerometer reads ``C(q) g`` plus an optional external
acceleration, the magnetometer ``C(q) m`` plus an optional disturbance. The filter is the
facade ``KernelEKF`` fed message by message (the kernel; the cheap tests run the numpy
reference too: the two are equal after every event, ``test_reference_kernel``).
"""

import math

import numpy as np
import pytest
from reference_steps import ReferenceSteps

from estimator import metrics
from estimator import quaternion as quat
from estimator.filter import layout
from estimator.filter.kernel import BACKENDS, KernelEKF
from estimator.settings import FilterSettings

G = 9.80665
UP = np.array([0.0, 0.0, 1.0])
FIELD = 5.0e-5 * np.array([0.0, math.cos(1.0), -math.sin(1.0)])  # ENU, dip 57 deg
DT = 0.01
BIAS = np.array([0.02, -0.01, 0.015])


def simulate(rng, steps, rate=(0.0, 0.0, 0.0), q0=None, ext=None, mag_fn=None,
             gyro_sigma=1e-3, accel_sigma=0.05, mag_sigma=5e-7):
    """Return truth (N, 4) and gyro, accel, mag (N, 3) of a constant-rate motion.

    :param ext: function ``k -> external acceleration (3,) m/s^2 in world`` or None.
    :param mag_fn: function ``(k, field_body) -> measured field (3,) T`` or None.
    """
    q = quat.from_euler(0.2, -0.1, 0.5) if q0 is None else np.asarray(q0, dtype=float)
    w = np.asarray(rate, dtype=float)
    inc = quat.exp_increment(w, DT)
    truth = np.empty((steps, 4))
    gyro = BIAS + w + rng.normal(scale=gyro_sigma, size=(steps, 3))
    accel = np.empty((steps, 3))
    mag = np.empty((steps, 3))
    for k in range(steps):
        truth[k] = q
        f = G * UP if ext is None else G * UP + ext(k)
        accel[k] = quat.rotate_to_body(q, f)
        m = quat.rotate_to_body(q, FIELD)
        mag[k] = m if mag_fn is None else mag_fn(k, m)
        q = quat.normalize(quat.multiply(q, inc))
    accel += rng.normal(scale=accel_sigma, size=accel.shape)
    mag += rng.normal(scale=mag_sigma, size=mag.shape)
    return truth, gyro, accel, mag


T0 = 1_000_000_000
DT_NS = 10_000_000


def run(settings, truth, gyro, accel, mag, observe=None, backend='kernel'):
    """Run the filter message by message (sample 0's field first: it initialises with it).

    Sample k: its IMU message (predict, accelerometer update, estimate), then its
    magnetometer message; ``observe(k, filter, imu outcome name)`` after both.

    :returns: estimates (N, 4) and the ``KernelEKF``.
    """
    f = KernelEKF(settings, backend=backend)
    f.mag(T0, mag[0])
    assert layout.REASONS[f.imu(T0, gyro[0], accel[0])] == 'initialized'
    out = np.empty_like(truth)
    out[0] = f.q
    for k in range(1, len(truth)):
        t = T0 + k * DT_NS
        code = f.imu(t, gyro[k], accel[k])
        assert f.estimated
        f.mag(t, mag[k])
        out[k] = f.q
        if observe is not None:
            observe(k, f, layout.REASONS[code])
    return out, f


@pytest.mark.parametrize('backend', BACKENDS)
def test_rest_detected_at_rest_not_in_slow_constant_rotation(backend):
    rng = np.random.default_rng(1)
    s = FilterSettings(rest_detection=True, use_mag=False)
    flags = []
    run(s, *simulate(rng, 300), observe=lambda k, f, c: flags.append(f.at_rest),
        backend=backend)
    flags = np.array(flags)
    # 1 s minimum duration at 100 Hz: from about sample 100 on, at rest throughout
    assert not flags[:90].any()
    assert flags[110:].all()
    # 0.1 rad/s about the vertical: the accelerometer is constant, only the gyro tells
    seen = []
    _, ekf = run(s, *simulate(rng, 600 if backend == 'kernel' else 200, rate=(0.0, 0.0, 0.1)),
                 observe=lambda k, f, c: seen.append(f.at_rest), backend=backend)
    assert not any(seen)
    assert ekf.zero_rate_updates == 0 and ekf.rest_duration == 0.0


def test_zero_rate_update_finds_the_bias_at_rest():
    # 6D at rest: the vertical gyro bias is unobservable from the accelerometer alone.
    rng = np.random.default_rng(2)
    data = simulate(rng, 2000)
    _, plain = run(FilterSettings(use_mag=False), *data)
    _, rest = run(FilterSettings(use_mag=False, rest_detection=True), *data)
    assert np.abs(rest.gyro_bias - BIAS).max() < 1e-3
    assert abs(plain.gyro_bias[2] - BIAS[2]) > 0.01
    assert rest.zero_rate_updates > 1500


def test_adaptive_external_acceleration_bounds_the_tilt_error():
    rng = np.random.default_rng(3)
    burst = np.array([3.0, -2.0, 0.0])  # m/s^2, world, 2 s

    def ext(k):
        return burst if 300 <= k < 500 else np.zeros(3)

    truth, *sensors = simulate(rng, 800, rate=(0.0, 0.0, 0.2), ext=ext)
    detected = []
    s = FilterSettings(use_mag=False, accel_nis_gate=0.0)  # the plain filter: no gate
    q_plain, _ = run(s, truth, *sensors)
    q_adapt, ekf = run(s.replaced(adaptive_external_accel=True), truth, *sensors,
                       observe=lambda k, f, c: detected.append(f.external_accel_detected))
    tilt_plain = metrics.angle_errors(q_plain, truth).inclination
    tilt_adapt = metrics.angle_errors(q_adapt, truth).inclination
    assert math.degrees(tilt_plain[300:600].max()) > 10.0
    assert math.degrees(tilt_adapt[300:600].max()) < 4.0
    assert math.degrees(tilt_adapt[700:].max()) < 1.0  # converged back after the burst
    detected = np.array(detected)  # index k - 1
    assert detected[300:499].mean() > 0.9
    assert detected[100:290].mean() < 0.1
    assert ekf.external_accel_updates > 200


def test_nis_gate_skips_outliers():
    rng = np.random.default_rng(4)
    truth, gyro, accel, mag = simulate(rng, 1000, rate=(0.05, 0.0, 0.1))
    outliers = np.arange(20, 1000, 50)
    accel[outliers] += [25.0, 0.0, 0.0]
    s = FilterSettings(use_mag=False, accel_nis_gate=16.3)
    gated = []
    q, ekf = run(s, truth, gyro, accel, mag,
                 observe=lambda k, f, c: gated.append(c == 'accel_nis_gate'))
    gated = np.nonzero(gated)[0] + 1  # sample indices
    assert set(outliers) <= set(gated)
    assert len(gated) <= len(outliers) + 3  # chi-square 0.1 %: about one normal sample
    assert ekf.skipped_updates['accel_nis_gate'] == len(gated)
    assert math.degrees(metrics.angle_errors(q, truth).inclination[100:].max()) < 1.0
    q_plain, _ = run(s.replaced(accel_nis_gate=0.0), truth, gyro, accel, mag)
    assert math.degrees(metrics.angle_errors(q_plain, truth).inclination[100:].max()) > 3.0


def _magnet(k0, k1, scale=1.3, angle=1.0):
    """Return a mag_fn: the field rotated by ``angle`` about body x and scaled in [k0, k1)."""
    rot = quat.from_axis_angle([1.0, 0.0, 0.0], angle)

    def fn(k, m):
        if k0 <= k < k1:
            return scale * quat.rotate_to_body(rot, m)
        return m
    return fn


def test_mag_disturbance_is_skipped_then_recovered():
    rng = np.random.default_rng(5)
    truth, *sensors = simulate(rng, 6000, rate=(0.0, 0.0, 0.05),
                               mag_fn=_magnet(2000, 4000), gyro_sigma=2e-3)
    base = FilterSettings(initial_gyro_bias_sigma=0.03, rest_detection=False)
    flags = []
    q_gate, ekf = run(base.replaced(mag_norm_tolerance=0.1, mag_dip_tolerance=0.1), truth,
                      *sensors, observe=lambda k, f, c: flags.append(f.mag_disturbed))
    # plain: without the norm/dip gate (on by default since issue 13)
    q_plain, _ = run(base.replaced(mag_norm_tolerance=0.0, mag_dip_tolerance=0.0), truth,
                     *sensors)
    heading_gate = np.abs(metrics.angle_errors(q_gate, truth).heading)
    heading_plain = np.abs(metrics.angle_errors(q_plain, truth).heading)
    assert math.degrees(heading_plain[2000:4000].max()) > 20.0
    assert math.degrees(heading_gate[2000:4000].max()) < 2.0
    flags = np.array(flags)
    assert flags[1999:3999].all() and not flags[:1999].any() and not flags[4000:].any()
    assert ekf.skipped_updates['mag_disturbed'] == 2000
    assert ekf.state.last_mag_reason[0] == layout.REASON['ok']
    assert ekf.mag_reference_renewals == 0
    assert math.degrees(heading_gate[5000:].max()) < 1.0


def test_long_disturbance_renews_the_reference():
    rng = np.random.default_rng(6)
    # a lasting change of strength and dip (e.g. a new site), from sample 1000 on
    truth, *sensors = simulate(rng, 3000, rate=(0.0, 0.0, 0.05),
                               mag_fn=_magnet(1000, 10 ** 9, scale=1.2, angle=0.0))
    s = FilterSettings(mag_norm_tolerance=0.1, mag_disturbance_timeout=5.0)
    _, ekf = run(s, truth, *sensors)
    assert ekf.mag_reference_renewals == 1
    assert ekf.skipped_updates['mag_disturbed'] in (500, 501)  # 5 s at 100 Hz
    assert not ekf.mag_disturbed and ekf.state.last_mag_reason[0] == layout.REASON['ok']
    assert abs(np.linalg.norm(ekf.magnetic_reference) / np.linalg.norm(FIELD) - 1.2) < 0.02


def test_learned_reference_averages_the_samples():
    rng = np.random.default_rng(7)
    data = simulate(rng, 1000, mag_sigma=2e-6)
    s = FilterSettings(mag_reference_time_constant=100.0)
    _, learned = run(s, *data)
    _, first = run(s.replaced(mag_reference_time_constant=0.0), *data)
    true_dip = 1.0
    ref = learned.magnetic_reference
    dip = math.asin(-ref[2] / np.linalg.norm(ref))
    ref1 = first.magnetic_reference
    dip1 = math.asin(-ref1[2] / np.linalg.norm(ref1))
    assert abs(dip - true_dip) < 0.005 < abs(dip1 - true_dip)
    assert abs(np.linalg.norm(ref) / 5e-5 - 1.0) < 0.005


def test_initial_heading_sigma():
    s = FilterSettings(use_mag=False, initial_attitude_sigma=0.2, initial_heading_sigma=0.01)
    ekf = ReferenceSteps(s)
    q = quat.from_euler(0.3, -0.4, 1.0)
    ekf.initialize(quat.rotate_to_body(q, G * UP))
    v = quat.rotate_to_body(ekf.q, UP)  # the world vertical in body axes
    p = ekf.P[0:3, 0:3]
    assert abs(math.sqrt(4.0 * v @ p @ v) - 0.01) < 1e-12
    h = np.cross(v, [1.0, 0.0, 0.0])
    h /= np.linalg.norm(h)
    assert abs(math.sqrt(4.0 * h @ p @ h) - 0.2) < 1e-12
    # 9D: the magnetometer sets the heading, with initial_attitude_sigma
    ekf9 = ReferenceSteps(s.replaced(use_mag=True))
    ekf9.initialize(quat.rotate_to_body(q, G * UP))
    assert ekf9.update_mag(quat.rotate_to_body(q, FIELD)).reason == 'heading_aligned'
    v = quat.rotate_to_body(ekf9.q, UP)
    assert abs(math.sqrt(4.0 * v @ ekf9.P[0:3, 0:3] @ v) - 0.2) < 1e-9
