"""Tests of the mounting rotation, the output frame ids, /tf encoding and the IMU rate check."""

import math

import numpy as np
import pytest

from estimator import bag as bagio
from estimator import quaternion as qm
from estimator import tf_bag
from estimator.core import DiagnosticReport, ImuEstimate
from estimator.diagnostics import RateCheck, status_name
from estimator.mounting import Mounting, mounting_quaternion, world_frame_id
from estimator.settings import NodeSettings

RNG = np.random.default_rng(14)
YAW90 = (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5))


def _r(q):
    """Return R(q), body to world (the ROS reading of an orientation)."""
    return qm.rotation_matrix(q).T


def _random_q(n):
    return qm.normalize(RNG.normal(size=(n, 4)))


def _exp(d):
    """Return the rotation matrix of the rotation vector ``d`` (Rodrigues)."""
    angle = float(np.linalg.norm(d))
    k = qm.skew(d / angle)
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _log(r):
    """Return the rotation vector of a rotation matrix (angle below pi)."""
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w * angle / (2 * math.sin(angle))


def test_known_rotation_yaw_90():
    m = Mounting(YAW90)
    # The IMU's x axis points along the body's y axis.
    np.testing.assert_allclose(m.vectors([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(m.vectors([0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0], atol=1e-15)
    # An IMU aligned with the world: the body is yawed by -90 deg.
    q_wb = m.orientation(qm.IDENTITY)
    np.testing.assert_allclose(qm.to_euler(q_wb), [0.0, 0.0, -math.pi / 2], atol=1e-12)
    # A body aligned with the world: the IMU reads yaw +90.
    np.testing.assert_allclose(m.orientation(YAW90), qm.IDENTITY, atol=1e-15)
    np.testing.assert_allclose(m.covariances(np.diag([1.0, 2.0, 3.0]).ravel()),
                               np.diag([2.0, 1.0, 3.0]).ravel(), atol=1e-15)
    assert m.body_frame_id == 'base_link'


def test_composition_keeps_world_vectors():
    """A vector seen by the IMU and by the body is one world vector."""
    for q_wi, q_bi in zip(_random_q(50), _random_q(50)):
        m = Mounting(q_bi)
        v_imu = RNG.normal(size=3)
        v_world = _r(q_wi) @ v_imu
        np.testing.assert_allclose(_r(m.orientation(q_wi)) @ m.vectors(v_imu), v_world,
                                   atol=1e-12)
        # TF: world <- body <- imu composes to world <- imu.
        np.testing.assert_allclose(_r(m.orientation(q_wi)) @ _r(q_bi), _r(q_wi), atol=1e-12)


def test_angles_equal_the_quaternion_form():
    rpy = (0.3, -0.2, 2.5)
    q = mounting_quaternion(rpy=rpy)
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    np.testing.assert_allclose(_r(q), rz @ ry @ rx, atol=1e-12)  # fixed axes x, y, z
    ns = NodeSettings(mounting_roll=rpy[0], mounting_pitch=rpy[1], mounting_yaw=rpy[2])
    np.testing.assert_allclose(Mounting.from_settings(ns).q_bi, q, atol=1e-15)


def test_vector_covariance_is_rotated():
    q_bi = _random_q(1)[0]
    m = Mounting(q_bi)
    a = RNG.normal(size=(3, 3))
    cov = a @ a.T
    samples = RNG.multivariate_normal(np.zeros(3), cov, size=200000)
    empirical = np.cov(m.vectors(samples).T)
    np.testing.assert_allclose(m.covariances(cov.ravel()).reshape(3, 3), empirical,
                               atol=0.02 * np.abs(cov).max())
    unknown = np.array([-1.0] + [0.0] * 8)
    np.testing.assert_array_equal(m.covariances(unknown), unknown)
    r = m.r_bi
    general = RNG.normal(size=(5, 3, 3))  # not symmetric: checks the order of the products
    np.testing.assert_allclose(m.covariances(general.reshape(5, 9)).reshape(5, 3, 3),
                               r @ general @ r.T, atol=1e-14)


def test_orientation_covariance_about_world_axes_is_unchanged():
    """A world-side error rotation of the IMU's orientation is the same one of the body's."""
    for q_wi, q_bi in zip(_random_q(20), _random_q(20)):
        m = Mounting(q_bi)
        d = RNG.normal(scale=0.05, size=3)
        q_true = qm.from_matrix((_exp(d) @ _r(q_wi)).T)
        r_err = _r(m.orientation(q_true)) @ _r(m.orientation(q_wi)).T
        np.testing.assert_allclose(_log(r_err), d, atol=1e-10)
    est = ImuEstimate(5, 'imu_link', np.array(qm.IDENTITY), np.arange(9.0), np.zeros(3),
                      np.zeros(9), np.array([0.0, 0.0, 9.8]), np.eye(3).ravel())
    out = Mounting(YAW90).estimate(est)
    np.testing.assert_array_equal(out.orientation_covariance, est.orientation_covariance)
    assert out.frame_id == 'base_link' and out.stamp_ns == 5


def test_output_rows_equal_per_estimate():
    m = Mounting(_random_q(1)[0], 'hull')
    n = 7
    vals = RNG.normal(size=(n, 37))
    vals[:, 0:4] = _random_q(n)
    rows, ids = m.output_rows(vals, ['imu'] * n)
    assert ids == ['hull'] * n
    for j in range(n):
        v = vals[j]
        est = ImuEstimate(j, 'imu', v[0:4], v[4:13], v[13:16], v[16:25], v[25:28], v[28:37])
        e = m.estimate(est)
        np.testing.assert_allclose(rows[j], np.concatenate([
            e.orientation, e.orientation_covariance, e.angular_velocity,
            e.angular_velocity_covariance, e.linear_acceleration,
            e.linear_acceleration_covariance]), atol=1e-14)


def test_no_mounting_keeps_everything():
    m = Mounting()
    assert m.is_identity and m.frame_id('imu_link') == 'imu_link'
    vals = RNG.normal(size=(3, 37))
    rows, ids = m.output_rows(vals, ['a', 'b', 'a'])
    assert rows is vals and ids == ['a', 'b', 'a']
    assert Mounting(body_frame_id='base_link').frame_id('imu_link') == 'base_link'


@pytest.mark.parametrize('kwargs, pattern', [
    ({'mounting_qw': 0.0}, 'must not be zero'),
    ({'mounting_yaw': 0.1, 'mounting_qz': 0.5}, 'not both'),
    ({'min_imu_rate': 100.0, 'max_imu_rate': 50.0}, 'below min_imu_rate'),
])
def test_bad_mountings_and_rates_are_refused(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        NodeSettings(**kwargs)


def test_mounting_quaternion_is_normalised():
    ns = NodeSettings(mounting_qz=0.7071, mounting_qw=0.7071)
    np.testing.assert_allclose(Mounting.from_settings(ns).q_bi, YAW90, atol=1e-12)


def test_world_frame_ids_follow_the_world_frame():
    assert world_frame_id('enu') == 'world'
    assert world_frame_id('ned') == 'world_ned'
    assert world_frame_id('nwu') == 'world_nwu'
    assert world_frame_id('ned', 'map') == 'map'
    with pytest.raises(ValueError, match='unknown world frame'):
        world_frame_id('xyz')


def test_tf_bulk_encoding_equals_rosbags():
    stamps = np.array([1_700_000_000_123_456_789, 5, 2**31 * 10**9 - 1])
    q = _random_q(3)
    fast = tf_bag.encode_tf(stamps, 'world_ned', 'base_link', q)
    slow = [bagio.serialize(tf_bag.tf_message(t, 'world_ned', 'base_link', qq),
                            tf_bag.TF_MESSAGE) for t, qq in zip(stamps, q)]
    assert fast == slow
    msg = bagio.deserialize(fast[0], tf_bag.TF_MESSAGE)
    (t,), = [msg.transforms]
    assert t.header.frame_id == 'world_ned' and t.child_frame_id == 'base_link'
    with pytest.raises(ValueError, match='int32'):
        tf_bag.encode_tf([2**31 * 10**9], 'w', 'b', [qm.IDENTITY])


def _report(level=0, message='ok'):
    return DiagnosticReport(level=level, message=message, values=[('k', 'v')])


def test_rate_check_like_frequency_status():
    check = RateCheck(min_rate=90.0, max_rate=110.0, tolerance=0.1, window=5)
    second = 1_000_000_000
    assert check.apply(_report(), 0, 0).level == 0  # nothing measured yet
    r = check.apply(_report(), 100, second)
    assert r.level == 0 and r.message == 'ok'
    assert dict(r.values)['actual_frequency_hz'] == '100'
    assert dict(r.values)['k'] == 'v'
    r = check.apply(_report(), 150, 2 * second)  # 75 Hz over the window: below 81
    assert r.level == 1 and 'too low' in r.message
    check = RateCheck(min_rate=0.0, max_rate=100.0)
    check.apply(_report(), 0, 0)
    r = check.apply(_report(1, 'IMU late'), 130, second)
    assert r.level == 1 and r.message.startswith('IMU late; IMU rate too high')
    r = check.apply(_report(), 130, 2 * second)
    assert r.level == 0  # 65 Hz in the window, no lower bound
    for k in range(3, 8):
        r = check.apply(_report(), 130, k * second)
    assert r.level == 2 and 'no events' in r.message
    r = check.apply(_report(), 5, 8 * second)  # a reset restarts the count
    assert r.level == 0
    off = RateCheck()
    assert off.apply(_report(), 10, second) == _report()


def test_status_name_carries_the_full_name():
    assert status_name('/attitude_estimator') == 'attitude_estimator: filter'
    assert status_name('/auv/attitude_estimator') == 'auv/attitude_estimator: filter'
