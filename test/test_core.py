"""Tests of estimator.core: the message-to-filter adapter shared by the node and the replay."""

import math

import numpy as np
import pytest
from reference_steps import ReferenceSteps

from estimator import bag
from estimator import quaternion as quat
from estimator.core import ERROR, EstimatorCore, OK, WARN
from estimator.settings import FilterSettings, NodeSettings

G = 9.80665
DT_NS = 10_000_000  # 100 Hz
T0 = 1_000_000_000  # first stamp (a zero stamp is rejected)
MAG_WORLD = np.array([0.0, 2.0e-5, -4.0e-5])  # ENU, T


def _scenario(n=300, seed=3):
    """Return stamps, gyro, accel, mag (body) of a slow rotation about a tilted axis."""
    rng = np.random.default_rng(seed)
    w = np.array([0.2, -0.1, 0.3])
    q = quat.from_euler(0.1, -0.2, 0.5)
    out = []
    for i in range(n):
        c = quat.rotation_matrix(q)
        out.append((T0 + i * DT_NS, w + rng.normal(0, 1e-3, 3) + [0.01, 0.0, -0.005],
                    c @ [0.0, 0.0, G] + rng.normal(0, 0.02, 3),
                    c @ MAG_WORLD + rng.normal(0, 2e-7, 3), q))
        half = 0.5 * np.linalg.norm(w) * DT_NS * 1e-9
        step = np.r_[np.sin(half) * w / np.linalg.norm(w), np.cos(half)]
        q = quat.normalize(quat.multiply(q, step))
    return out


def test_first_imu_initialises_and_gives_an_estimate_then_matches_the_filter():
    fs = FilterSettings(accel_noise=0.05)
    core = EstimatorCore(fs, NodeSettings())
    ekf = ReferenceSteps(fs)
    data = _scenario()
    for k, (t, gyro, accel, mag, _) in enumerate(data):
        core.on_mag(bag.mag_msg(t, 'imu', mag))
        est = core.on_imu(bag.imu_msg(t, 'imu', gyro, accel, gyro_cov=np.eye(3).ravel()))
        # The same calls made by hand: mag first (pending before init), then IMU.
        if k == 0:
            ekf.initialize(accel, mag)
        else:
            ekf.update_mag(mag)
            ekf.predict(gyro, DT_NS * 1e-9)
            ekf.update_accel(accel)
        assert est is not None
        assert est.stamp_ns == t and est.frame_id == 'imu'
        # the core runs the compiled kernel: the reference's steps to round-off
        np.testing.assert_allclose(est.orientation, ekf.q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(est.orientation_covariance,
                                   ekf.record()['orientation_covariance'].ravel(), rtol=1e-10,
                                   atol=1e-14)
        np.testing.assert_array_equal(est.angular_velocity, gyro)
        np.testing.assert_array_equal(est.angular_velocity_covariance, np.eye(3).ravel())
    err = quat.angle_between(est.orientation, data[-1][4])
    assert err < math.radians(1.0)
    assert core.counters == {}
    assert core.imu_count == len(data) and core.mag_count == len(data)


def test_orientation_covariance_is_symmetric_and_in_world_axes():
    core = EstimatorCore(FilterSettings(use_mag=False), NodeSettings())
    t, gyro, accel, _, _ = _scenario(1)[0]
    est = core.on_imu(bag.imu_msg(t, 'imu', gyro, accel))
    cov = est.orientation_covariance.reshape(3, 3)
    np.testing.assert_allclose(cov, cov.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # Trace is frame-invariant: 4 trace(P_qe) = sum of the body sigmas squared.
    np.testing.assert_allclose(np.trace(cov), np.sum(core.filter.attitude_sigma ** 2))


def test_non_finite_messages_are_rejected_and_counted():
    core = EstimatorCore(FilterSettings(), NodeSettings())
    assert core.on_imu(bag.imu_msg(T0, 'imu', [math.nan, 0, 0], [0, 0, G])) is None
    assert not core.filter.initialized
    assert core.on_imu(bag.imu_msg(T0, 'imu', [0, 0, 0], [0, 0, math.inf])) is None
    core.on_mag(bag.mag_msg(T0, 'imu', [math.nan, 0, 0]))
    assert core.counters == {'imu_nonfinite': 2, 'mag_nonfinite': 1}
    assert core.on_imu(bag.imu_msg(T0, 'imu', [0, 0, 0], [0, 0, 0])) is None
    assert core.counters['imu_no_tilt'] == 1
    assert core.on_imu(bag.imu_msg(T0, 'imu', [0, 0, 0], [0, 0, G])) is not None


def test_duplicate_and_older_stamps_are_dropped_and_the_stamp_never_moves_back():
    core = EstimatorCore(FilterSettings(use_mag=False), NodeSettings())
    core.on_imu(bag.imu_msg(T0 + DT_NS, 'imu', [0, 0, 1.0], [0, 0, G]))
    q0 = core.filter.q
    assert core.on_imu(bag.imu_msg(T0 + DT_NS, 'imu', [0, 0, 1.0], [0, 0, G])) is None  # dt 0
    assert core.on_imu(bag.imu_msg(T0, 'imu', [0, 0, 1.0], [0, 0, G])) is None  # dt < 0
    assert core.counters == {'imu_duplicate_stamp': 1, 'imu_out_of_order': 1}
    np.testing.assert_array_equal(core.filter.q, q0)
    core.on_imu(bag.imu_msg(T0 + 2 * DT_NS, 'imu', [0, 0, 1.0], [0, 0, G]))
    assert core.last_dt == pytest.approx(0.01)
    assert quat.angle_between(core.filter.q, q0) == pytest.approx(0.01, rel=1e-3)


def test_mag_ignored_when_use_mag_is_false():
    core = EstimatorCore(FilterSettings(use_mag=False), NodeSettings())
    core.on_imu(bag.imu_msg(T0, 'imu', [0, 0, 0], [0, 0, G]))
    q0 = core.filter.q
    core.on_mag(bag.mag_msg(T0, 'imu', [1e-5, 1e-5, -4e-5]))
    np.testing.assert_array_equal(core.filter.q, q0)
    assert not core.filter.heading_aligned


def test_set_parameters_all_or_nothing_and_read_only():
    core = EstimatorCore(FilterSettings(), NodeSettings())
    for t, gyro, accel, mag, _ in _scenario(20):
        core.on_imu(bag.imu_msg(t, 'imu', gyro, accel))
    q, p = core.filter.q, core.filter.P
    ok, reason = core.set_parameters({'gyro_noise': 2e-3, 'world_frame': 'ned'})
    assert not ok and 'world_frame is read-only' in reason
    assert core.filter.settings.gyro_noise == FilterSettings().gyro_noise
    ok, reason = core.set_parameters({'gyro_noise': 2e-3, 'accel_noise': -1.0})
    assert not ok and 'accel_noise must be in' in reason
    assert core.filter.settings.gyro_noise == FilterSettings().gyro_noise
    ok, reason = core.set_parameters({'no_such': 1})
    assert not ok and "unknown parameter 'no_such'" in reason
    ok, reason = core.set_parameters({'world_frame': 'enu'})  # unchanged value is fine
    assert ok, reason
    ok, reason = core.set_parameters({'gyro_noise': 2, 'trace_warn_threshold': 0.5})
    assert ok and reason == ''
    assert core.filter.settings.gyro_noise == 2.0
    assert core.node_settings.trace_warn_threshold == 0.5
    np.testing.assert_array_equal(core.filter.q, q)  # state kept
    np.testing.assert_array_equal(core.filter.P, p)


def test_reset_reinitialises_from_the_next_message():
    core = EstimatorCore(FilterSettings(use_mag=False), NodeSettings())
    core.on_imu(bag.imu_msg(T0, 'imu', [0, 0, 0], [0, 0, G]))
    core.reset()
    assert not core.filter.initialized and core.counters == {'reset': 1}
    est = core.on_imu(bag.imu_msg(T0 + 5, 'imu', [0, 0, 0], [0, G, 0]))
    assert est is not None and core.filter.initialized
    assert math.isnan(core.last_dt)


def _values(report):
    return dict(report.values)


def test_diagnostics_levels_and_values():
    ns = NodeSettings(input_timeout=1.0, trace_warn_threshold=1.0)
    core = EstimatorCore(FilterSettings(), ns)
    r = core.diagnostic_status(0)
    assert r.level == WARN and 'waiting' in r.message
    assert core.diagnostic_status(2_000_000_000).level == ERROR
    data = _scenario(200)
    for t, gyro, accel, mag, _ in data:
        core.on_mag(bag.mag_msg(t, 'imu', mag))
        core.on_imu(bag.imu_msg(t, 'imu', gyro, accel))
    last = data[-1][0]
    r = core.diagnostic_status(last + 10_000_000)
    assert r.level == OK and r.message == 'ok', r.message
    v = _values(r)
    assert float(v['imu_rate_hz']) == pytest.approx(100.0)
    assert float(v['mag_rate_hz']) == pytest.approx(100.0)
    assert float(v['last_dt_s']) == pytest.approx(0.01)
    assert float(v['time_since_last_imu_s']) == pytest.approx(0.01)
    assert float(v['covariance_trace']) == pytest.approx(core.filter.trace_P, rel=1e-5)
    for a, s in zip('xyz', np.degrees(core.filter.attitude_sigma)):
        assert float(v[f'attitude_sigma_{a}_deg']) == pytest.approx(s, rel=1e-5)
    for key in ('gyro_bias_x_rad_s', 'accel_bias_z_m_s2', 'last_nis_accel', 'last_nis_mag'):
        assert math.isfinite(float(v[key])), key
    assert core.diagnostic_status(last + 600_000_000).level == WARN  # late: > 0.5 timeout
    r = core.diagnostic_status(last + 1_500_000_000)
    assert r.level == ERROR and 'no IMU message for 1.5 s' in r.message
    core.set_parameters({'trace_warn_threshold': 0.0})
    r = core.diagnostic_status(last + 10_000_000)
    assert r.level == WARN and 'covariance trace' in r.message
    core.on_imu(bag.imu_msg(last + DT_NS, 'imu', [math.nan] * 3, [0, 0, G]))
    assert _values(core.diagnostic_status(last))['rejected_imu_nonfinite'] == '1'


def test_now_ns_is_the_clock_of_the_diagnostics():
    ns = NodeSettings(input_timeout=1.0, trace_warn_threshold=1.0)
    core = EstimatorCore(FilterSettings(use_mag=False), ns)
    core.on_imu(bag.imu_msg(T0, 'imu', [0, 0, 0], [0, 0, G]), now_ns=10**12)
    assert core.diagnostic_status(10**12 + 100_000_000).level == OK
    assert core.diagnostic_status(10**12 + 2_000_000_000).level == ERROR
