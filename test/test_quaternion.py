"""Tests of ``estimator.quaternion``: every identity of section 1 of the seed notes."""

import math
import re

import numpy as np
import pytest

from estimator import quaternion as qm

SEEDS = [0, 1, 2]
AXES = {'x': [1.0, 0.0, 0.0], 'y': [0.0, 1.0, 0.0], 'z': [0.0, 0.0, 1.0]}


def random_quaternions(rng, n=None):
    """Return uniformly distributed unit quaternions, shape (n, 4) or (4,)."""
    shape = (4,) if n is None else (n, 4)
    q = rng.normal(size=shape)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def same_rotation(q1, q2):
    """Return the component distance of two quaternions, sign ignored, shape (...)."""
    return np.minimum(np.linalg.norm(q1 - q2, axis=-1), np.linalg.norm(q1 + q2, axis=-1))


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --- basic algebra -------------------------------------------------------------------------


@pytest.mark.parametrize('seed', SEEDS)
def test_skew_is_cross_product(seed):
    rng = np.random.default_rng(seed)
    p, r = rng.normal(size=(2, 50, 3))
    got = np.einsum('nij,nj->ni', qm.skew(p), r)
    np.testing.assert_allclose(got, np.cross(p, r), atol=1e-14)
    s = qm.skew(p[0])
    np.testing.assert_array_equal(s, -s.T)


@pytest.mark.parametrize('seed', SEEDS)
def test_rotation_matrix_is_a_rotation(seed):
    q = random_quaternions(np.random.default_rng(seed), 200)
    c = qm.rotation_matrix(q)
    np.testing.assert_allclose(c @ np.swapaxes(c, -1, -2), np.broadcast_to(np.eye(3), c.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(c), 1.0, atol=1e-14)
    # q and -q are the same rotation.
    np.testing.assert_allclose(qm.rotation_matrix(-q), c, atol=1e-15)


def test_rotation_matrix_maps_world_to_body():
    # Body yawed +90 deg about world z (ROS orientation): the world x axis appears as -y in
    # body axes, and C^T takes the body x axis to the world y axis.
    q = qm.from_axis_angle([0.0, 0.0, 1.0], math.pi / 2)
    np.testing.assert_allclose(q, [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-15)
    c = qm.rotation_matrix(q)
    np.testing.assert_allclose(c @ [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(c.T @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(qm.rotate_to_body(q, [1.0, 0.0, 0.0]), [0.0, -1.0, 0.0],
                               atol=1e-15)
    np.testing.assert_array_equal(qm.rotation_matrix(qm.IDENTITY), np.eye(3))


@pytest.mark.parametrize('seed', SEEDS)
def test_composition_matches_matrix_product(seed):
    """Check ``C(q31) = C(q32) C(q21)`` for ``q31 = q21 (x) q32``; the order matters."""
    rng = np.random.default_rng(seed)
    q21, q32 = random_quaternions(rng, 100), random_quaternions(rng, 100)
    q31 = qm.multiply(q21, q32)
    np.testing.assert_allclose(np.linalg.norm(q31, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(qm.rotation_matrix(q31),
                               qm.rotation_matrix(q32) @ qm.rotation_matrix(q21), atol=1e-14)
    wrong = qm.rotation_matrix(q21) @ qm.rotation_matrix(q32)
    assert np.abs(qm.rotation_matrix(q31) - wrong).max() > 0.1
    # Element formulas of the note.
    e21, n21, e32, n32 = q21[:, :3], q21[:, 3:], q32[:, :3], q32[:, 3:]
    np.testing.assert_allclose(q31[:, 3], n21[:, 0] * n32[:, 0] - np.sum(e21 * e32, axis=-1),
                               atol=1e-15)
    np.testing.assert_allclose(q31[:, :3], n21 * e32 + n32 * e21 + np.cross(e21, e32),
                               atol=1e-15)


@pytest.mark.parametrize('seed', SEEDS)
def test_operator_forms(seed):
    """Check ``q31 = q32^+ q21 = q21^(+) q32``; the note's ``q31^+ = q21^+ q32^+`` fails."""
    rng = np.random.default_rng(seed)
    q21, q32 = random_quaternions(rng, 50), random_quaternions(rng, 50)
    q31 = qm.multiply(q21, q32)
    np.testing.assert_allclose(np.einsum('nij,nj->ni', qm.plus(q32), q21), q31, atol=1e-15)
    np.testing.assert_allclose(np.einsum('nij,nj->ni', qm.oplus(q21), q32), q31, atol=1e-15)
    # What does hold: q31^+ = q32^+ q21^+ and q31^(+) = q21^(+) q32^(+).
    np.testing.assert_allclose(qm.plus(q31), qm.plus(q32) @ qm.plus(q21), atol=1e-14)
    np.testing.assert_allclose(qm.oplus(q31), qm.oplus(q21) @ qm.oplus(q32), atol=1e-14)
    assert np.abs(qm.plus(q31) - qm.plus(q21) @ qm.plus(q32)).max() > 0.1
    # The two operators commute with each other.
    np.testing.assert_allclose(qm.plus(q21) @ qm.oplus(q32), qm.oplus(q32) @ qm.plus(q21),
                               atol=1e-14)


@pytest.mark.parametrize('seed', SEEDS)
def test_inverse(seed):
    q = random_quaternions(np.random.default_rng(seed), 50)
    qi = qm.inverse(q)
    np.testing.assert_array_equal(qi[:, :3], -q[:, :3])
    np.testing.assert_array_equal(qi[:, 3], q[:, 3])
    np.testing.assert_allclose(qm.multiply(q, qi), np.broadcast_to(qm.IDENTITY, q.shape),
                               atol=1e-15)
    np.testing.assert_allclose(qm.multiply(qi, q), np.broadcast_to(qm.IDENTITY, q.shape),
                               atol=1e-15)
    np.testing.assert_allclose(qm.rotation_matrix(qi), np.swapaxes(qm.rotation_matrix(q), -1, -2),
                               atol=1e-15)


@pytest.mark.parametrize('seed', SEEDS)
def test_eq_6_26(seed):
    """Check eq. 6.26 as written: ``q^+ (q^-1)^(+) = (q^-1)^(+) q^+ = diag(C(q), 1)``."""
    q = random_quaternions(np.random.default_rng(seed), 50)
    expected = np.zeros((50, 4, 4))
    expected[:, :3, :3] = qm.rotation_matrix(q)
    expected[:, 3, 3] = 1.0
    a = qm.plus(q) @ qm.oplus(qm.inverse(q))
    b = qm.oplus(qm.inverse(q)) @ qm.plus(q)
    np.testing.assert_allclose(a, expected, atol=1e-14)
    np.testing.assert_allclose(b, expected, atol=1e-14)


@pytest.mark.parametrize('seed', SEEDS)
def test_eq_6_12_equals_eq_6_15(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(100, 3))
    angle = rng.uniform(-2.0 * math.pi, 2.0 * math.pi, size=100)
    q = qm.from_axis_angle(axis, angle)
    a = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    np.testing.assert_allclose(q[:, :3], a * np.sin(angle / 2)[:, None], atol=1e-15)
    np.testing.assert_allclose(q[:, 3], np.cos(angle / 2), atol=1e-15)
    np.testing.assert_allclose(qm.matrix_from_axis_angle(axis, angle), qm.rotation_matrix(q),
                               atol=1e-14)
    # Rotating a frame by +phi about its x axis: C_21 = Rx(phi)^T.
    np.testing.assert_allclose(qm.matrix_from_axis_angle([1.0, 0.0, 0.0], 0.3), rx(0.3).T,
                               atol=1e-15)


def test_normalize():
    np.testing.assert_allclose(qm.normalize([0.0, 0.0, 0.0, 2.0]), qm.IDENTITY)
    q = qm.normalize([[1.0, 2.0, 3.0, -4.0], [0.5, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    assert q[0, 3] < 0.0  # the sign is kept


# --- kinematics and increments -------------------------------------------------------------


@pytest.mark.parametrize('seed', SEEDS)
def test_small_angle_step_equals_omega_form(seed):
    """Check ``q (x) a_k == (I + dt/2 Omega(w)) q`` with ``a_k = [dt/2 w, 1]``."""
    rng = np.random.default_rng(seed)
    q = random_quaternions(rng, 20)
    w = rng.normal(scale=2.0, size=(20, 3))
    dt = 0.01
    a = qm.small_angle_increment(w, dt)
    np.testing.assert_array_equal(a[:, 3], 1.0)
    np.testing.assert_allclose(a[:, :3], 0.5 * dt * w, atol=1e-17)
    lhs = qm.multiply(q, a)
    rhs = np.einsum('nij,nj->ni', np.eye(4) + 0.5 * dt * qm.omega(w), q)
    np.testing.assert_allclose(lhs, rhs, atol=1e-15)


@pytest.mark.parametrize('seed', SEEDS)
def test_kinematics(seed):
    """Check ``dq/dt = 1/2 Omega(w) q = 1/2 q (x) [w, 0]`` and ``dC/dt = -[w x] C``."""
    rng = np.random.default_rng(seed)
    q0 = random_quaternions(rng)
    w = rng.normal(scale=1.5, size=3)
    w_quat = np.append(w, 0.0)
    np.testing.assert_allclose(0.5 * qm.omega(w) @ q0, 0.5 * qm.multiply(q0, w_quat), atol=1e-15)
    np.testing.assert_allclose(qm.omega(w), qm.plus(w_quat), atol=0.0)

    def q_at(t):
        return qm.multiply(q0, qm.exp_increment(w, t))

    h = 1e-5
    dq = (q_at(h) - q_at(-h)) / (2 * h)
    np.testing.assert_allclose(dq, 0.5 * qm.omega(w) @ q0, atol=1e-9)
    dc = (qm.rotation_matrix(q_at(h)) - qm.rotation_matrix(q_at(-h))) / (2 * h)
    np.testing.assert_allclose(dc, -qm.skew(w) @ qm.rotation_matrix(q0), atol=1e-8)


@pytest.mark.parametrize('seed', SEEDS)
def test_exp_increment_is_exact_for_constant_rate(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rate, dt = 3.0, 0.37
    inc = qm.exp_increment(rate * axis, dt)
    np.testing.assert_allclose(inc, qm.from_axis_angle(axis, rate * dt), atol=1e-15)
    # Composition of n small exact steps equals one big one.
    q = qm.IDENTITY
    for _ in range(10):
        q = qm.multiply(q, qm.exp_increment(rate * axis, dt / 10))
    np.testing.assert_allclose(q, inc, atol=1e-14)
    # Near-zero rate uses the series: continuous and unit.
    for r in (0.0, 1e-12, 1e-6, 2e-4, 1e-3):
        small = qm.exp_increment(r * axis, 0.5)
        np.testing.assert_allclose(small, qm.from_axis_angle(axis, r * 0.5), atol=1e-16)
        assert abs(np.linalg.norm(small) - 1.0) < 1e-15


@pytest.mark.parametrize('seed', SEEDS)
@pytest.mark.parametrize('theta', [0.05, 0.1, 0.2])
def test_small_angle_error_is_third_order(seed, theta):
    """Check that the small-angle step rotates by ``2 atan(theta / 2)``, not ``theta``."""
    rng = np.random.default_rng(seed)
    q = random_quaternions(rng)
    axis = rng.normal(size=3)
    w = theta / 0.01 * axis / np.linalg.norm(axis)
    exact = qm.multiply(q, qm.exp_increment(w, 0.01))
    approx = qm.normalize(qm.multiply(q, qm.small_angle_increment(w, 0.01)))
    err = qm.angle_between(exact, approx)
    assert err == pytest.approx(theta - 2 * math.atan(theta / 2), rel=1e-6, abs=1e-15)
    assert err == pytest.approx(theta ** 3 / 12, rel=0.01)


@pytest.mark.parametrize('seed', SEEDS)
def test_suh_third_order_constant_rate(seed):
    """Check that for a constant rate Suh's step agrees with the exact one to O(theta^5)."""
    rng = np.random.default_rng(seed)
    q = random_quaternions(rng)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    errors = []
    for theta in (0.2, 0.1, 0.05):
        w = theta / 0.02 * axis
        exact = qm.multiply(q, qm.exp_increment(w, 0.02))
        suh = qm.suh_third_order_step(q, w, w, 0.02)
        assert abs(np.linalg.norm(suh) - 1.0) < 1e-14
        errors.append(qm.angle_between(exact, suh))
        assert errors[-1] < theta ** 5 / 400
        assert errors[-1] < qm.angle_between(
            exact, qm.normalize(qm.multiply(q, qm.small_angle_increment(w, 0.02)))) / 100
    # Fifth order: halving the step divides the error by about 32.
    assert 25 < errors[0] / errors[1] < 40
    assert 25 < errors[1] / errors[2] < 40


@pytest.mark.parametrize('seed', SEEDS)
def test_suh_third_order_linear_rate(seed):
    """Check that with a linearly changing rate Suh's step has an O(T^4) local error."""
    rng = np.random.default_rng(seed)
    q0 = random_quaternions(rng)
    w0, w1 = rng.normal(size=(2, 3))

    def rate(t):
        return w0 + w1 * t

    def reference(t0, step, n=2000):
        q = q0
        h = step / n
        for i in range(n):
            q = qm.multiply(q, qm.exp_increment(rate(t0 + (i + 0.5) * h), h))
        return q

    errors = []
    for step in (0.1, 0.05, 0.025):
        truth = reference(1.0, step)
        suh = qm.suh_third_order_step(q0, rate(1.0), rate(1.0 - step), step)
        errors.append(qm.angle_between(truth, suh))
        # Holding the rate over the step is only first order.
        held = qm.multiply(q0, qm.exp_increment(rate(1.0), step))
        assert errors[-1] < qm.angle_between(truth, held) / 30
    # Fourth order: halving the step divides the error by about 16 (8 with the product of the
    # two Omega matrices in the other order).
    assert 12 < errors[0] / errors[1] < 22
    assert 12 < errors[1] / errors[2] < 22


# --- matrix to quaternion ------------------------------------------------------------------


def test_from_matrix_round_trip_vectorised():
    rng = np.random.default_rng(12345)
    q = random_quaternions(rng, 10_000)
    c = qm.rotation_matrix(q)
    pivots = np.argmax(np.stack([np.trace(c, axis1=-2, axis2=-1), c[:, 0, 0], c[:, 1, 1],
                                 c[:, 2, 2]], axis=-1), axis=-1)
    assert set(np.unique(pivots)) == {0, 1, 2, 3}, 'every Shepperd branch must be exercised'
    back = qm.from_matrix(c)
    assert back.shape == (10_000, 4)
    assert same_rotation(back, q).max() < 1e-14
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(qm.rotation_matrix(back), c, atol=1e-14)
    # eta pivot gives eta >= 0.
    assert np.all(back[pivots == 0, 3] > 0.0)


@pytest.mark.parametrize('axis_name', ['x', 'y', 'z', 'random'])
@pytest.mark.parametrize('angle', [math.pi, math.pi - 1e-9, math.pi - 1e-6, -math.pi,
                                   1e-9, 0.0])
def test_from_matrix_edge_cases(axis_name, angle):
    rng = np.random.default_rng(7)
    axis = np.asarray(AXES.get(axis_name, rng.normal(size=3)))
    q = qm.from_axis_angle(axis, angle)
    back = qm.from_matrix(qm.rotation_matrix(q))
    assert same_rotation(back, q) < 1e-14
    assert abs(np.linalg.norm(back) - 1.0) < 1e-15


@pytest.mark.parametrize('c, expected', [
    (np.eye(3), [0.0, 0.0, 0.0, 1.0]),
    (np.diag([1.0, -1.0, -1.0]), [1.0, 0.0, 0.0, 0.0]),
    (np.diag([-1.0, 1.0, -1.0]), [0.0, 1.0, 0.0, 0.0]),
    (np.diag([-1.0, -1.0, 1.0]), [0.0, 0.0, 1.0, 0.0]),
])
def test_from_matrix_exact(c, expected):
    np.testing.assert_array_equal(qm.from_matrix(c), expected)


@pytest.mark.parametrize('seed', SEEDS)
def test_from_matrix_tolerates_round_off(seed):
    """Check that a matrix orthonormal only to ~1e-12 gives a unit quaternion near the truth."""
    rng = np.random.default_rng(seed)
    q = random_quaternions(rng, 1000)
    # Include eta near 0 (180 deg) and near 1, where one pivot is close to 0.
    q[:3] = qm.from_axis_angle(rng.normal(size=(3, 3)), math.pi)
    q[3] = qm.IDENTITY
    c = qm.rotation_matrix(q) + rng.normal(scale=1e-12, size=(1000, 3, 3))
    back = qm.from_matrix(c)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1.0, atol=1e-15)
    assert np.all(np.isfinite(back))
    assert same_rotation(back, q).max() < 1e-11


# --- Euler angles and angle_between --------------------------------------------------------


@pytest.mark.parametrize('seed', SEEDS)
def test_euler_round_trip(seed):
    rng = np.random.default_rng(seed)
    roll = rng.uniform(-math.pi, math.pi, 500)
    pitch = rng.uniform(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, 500)
    yaw = rng.uniform(-math.pi, math.pi, 500)
    q = qm.from_euler(roll, pitch, yaw)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(qm.to_euler(q), np.stack([roll, pitch, yaw], axis=-1),
                               atol=1e-9)
    # The convention: C(q)^T = Rz(yaw) Ry(pitch) Rx(roll), body to world (REP 103).
    for i in range(5):
        np.testing.assert_allclose(qm.rotation_matrix(q[i]).T,
                                   rz(yaw[i]) @ ry(pitch[i]) @ rx(roll[i]), atol=1e-14)
    # And from quaternions: to_euler then from_euler gives the same rotation.
    q2 = random_quaternions(rng, 500)
    assert same_rotation(qm.from_euler(*qm.to_euler(q2).T), q2).max() < 1e-12


def test_euler_single_axes():
    np.testing.assert_allclose(qm.from_euler(0.0, 0.0, 0.5),
                               qm.from_axis_angle([0.0, 0.0, 1.0], 0.5), atol=1e-16)
    np.testing.assert_allclose(qm.from_euler(0.5, 0.0, 0.0),
                               qm.from_axis_angle([1.0, 0.0, 0.0], 0.5), atol=1e-16)
    np.testing.assert_allclose(qm.to_euler(qm.from_axis_angle([0.0, 1.0, 0.0], 0.5)),
                               [0.0, 0.5, 0.0], atol=1e-15)


@pytest.mark.parametrize('seed', SEEDS)
def test_angle_between(seed):
    rng = np.random.default_rng(seed)
    q1 = random_quaternions(rng, 200)
    axis = rng.normal(size=(200, 3))
    angle = rng.uniform(0.0, math.pi, 200)
    q2 = qm.multiply(q1, qm.from_axis_angle(axis, angle))
    a = qm.angle_between(q1, q2)
    np.testing.assert_allclose(a, angle, atol=1e-12)
    np.testing.assert_array_equal(qm.angle_between(q1, -q2), a)
    np.testing.assert_array_equal(qm.angle_between(-q1, q2), a)
    np.testing.assert_allclose(qm.angle_between(q2, q1), a, atol=1e-15)
    # Angles above pi are folded back: q and -q are one attitude.
    q3 = qm.multiply(q1, qm.from_axis_angle(axis, 2 * math.pi - angle))
    np.testing.assert_allclose(qm.angle_between(q1, q3), angle, atol=1e-12)
    assert np.all((a >= 0.0) & (a <= math.pi))
    assert qm.angle_between(q1[0], q1[0]) == 0.0


@pytest.mark.parametrize('small', [1e-10, 1e-8, 1e-6, 1e-4])
def test_angle_between_small_angles(small):
    """Check accuracy where ``2 acos(<q1, q2>)`` fails (it returns 0 below about 1e-8)."""
    rng = np.random.default_rng(3)
    q1 = random_quaternions(rng)
    q2 = qm.multiply(q1, qm.from_axis_angle(rng.normal(size=3), small))
    assert qm.angle_between(q1, q2) == pytest.approx(small, rel=1e-6)
    assert qm.angle_between(q1, -q2) == pytest.approx(small, rel=1e-6)


# --- argument validation -------------------------------------------------------------------

Q = [0.0, 0.0, 0.0, 1.0]
V = [0.1, 0.2, 0.3]
NOT_UNIT = [0.0, 0.0, 0.0, 1.01]
NAN4 = [np.nan, 0.0, 0.0, 1.0]
INF3 = [np.inf, 0.0, 0.0]

# (function, valid arguments); each argument is replaced in turn by a bad value below.
PUBLIC = {
    'skew': (qm.skew, [V]),
    'normalize': (qm.normalize, [Q]),
    'rotation_matrix': (qm.rotation_matrix, [Q]),
    'matrix_from_axis_angle': (qm.matrix_from_axis_angle, [V, 0.5]),
    'from_axis_angle': (qm.from_axis_angle, [V, 0.5]),
    'from_matrix': (qm.from_matrix, [np.eye(3)]),
    'plus': (qm.plus, [Q]),
    'oplus': (qm.oplus, [Q]),
    'inverse': (qm.inverse, [Q]),
    'multiply': (qm.multiply, [Q, Q]),
    'omega': (qm.omega, [V]),
    'small_angle_increment': (qm.small_angle_increment, [V, 0.01]),
    'exp_increment': (qm.exp_increment, [V, 0.01]),
    'suh_third_order_step': (qm.suh_third_order_step, [Q, V, V, 0.01]),
    'angle_between': (qm.angle_between, [Q, Q]),
    'to_euler': (qm.to_euler, [Q]),
    'from_euler': (qm.from_euler, [0.1, 0.2, 0.3]),
    'rotate_to_body': (qm.rotate_to_body, [Q, V]),
}

# Functions whose quaternion argument must be a unit quaternion (index of that argument).
UNIT_ARGS = {
    'rotation_matrix': [0], 'inverse': [0], 'suh_third_order_step': [0],
    'angle_between': [0, 1], 'to_euler': [0], 'rotate_to_body': [0],
}


FINITE = 'must be finite'


def _bad_values(valid):
    """Return non-finite and wrongly shaped replacements for one valid argument.

    Each comes with the message (a regular expression) of the check it targets.
    """
    a = np.asarray(valid, dtype=float)
    if a.ndim == 0:
        return [(np.nan, FINITE), (np.inf, FINITE), (-np.inf, FINITE)]
    nan, inf = a.copy(), a.copy()
    nan.flat[0] = np.nan
    inf.flat[-1] = np.inf
    n = a.shape[-1]
    wrong_shape = np.zeros(a.shape[:-1] + (n + 1,))
    if a.shape[-2:] == (3, 3):  # a matrix: its own shape check
        shape = re.escape('must have shape (..., 3, 3), got ' + str(wrong_shape.shape))
    else:
        shape = re.escape(f'must have a last axis of length {n}, got shape '
                          + str(wrong_shape.shape))
    return [(nan, FINITE), (inf, FINITE), (wrong_shape, shape)]


def _cases():
    for name, (func, args) in PUBLIC.items():
        for i in range(len(args)):
            for k, (bad, message) in enumerate(_bad_values(args[i])):
                yield pytest.param(func, args, i, bad, message, id=f'{name}-arg{i}-{k}')


def test_every_public_function_is_covered():
    public = {n for n in dir(qm) if not n.startswith('_') and callable(getattr(qm, n))}
    assert public == set(PUBLIC)


@pytest.mark.parametrize('name', sorted(PUBLIC))
def test_valid_arguments_are_accepted(name):
    func, args = PUBLIC[name]
    out = np.asarray(func(*args))
    assert np.all(np.isfinite(out))


@pytest.mark.parametrize('func, args, index, bad, message', list(_cases()))
def test_bad_arguments_raise(func, args, index, bad, message):
    bad_args = list(args)
    bad_args[index] = bad
    with pytest.raises(ValueError, match=message):
        func(*bad_args)


@pytest.mark.parametrize('name, index', [(n, i) for n, idx in UNIT_ARGS.items() for i in idx])
def test_non_unit_quaternion_raises(name, index):
    func, args = PUBLIC[name]
    bad_args = list(args)
    bad_args[index] = NOT_UNIT
    with pytest.raises(ValueError, match='unit quaternion'):
        func(*bad_args)
    # Within the tolerance is accepted.
    bad_args[index] = [0.0, 0.0, 0.0, 1.0 + 0.5 * qm.UNIT_TOLERANCE]
    func(*bad_args)


@pytest.mark.parametrize('c', [
    np.diag([1.0, 1.0, -1.0]),  # a reflection
    2.0 * np.eye(3),  # not orthonormal
    np.eye(3) + 1e-4,  # far from orthonormal
    np.zeros((3, 3)),
])
def test_from_matrix_rejects_non_rotations(c):
    with pytest.raises(ValueError, match=re.escape('must be a rotation matrix')):
        qm.from_matrix(c)


@pytest.mark.parametrize('func, args, message', [
    (qm.normalize, [[0.0, 0.0, 0.0, 0.0]], 'zero norm'),
    (qm.from_axis_angle, [[0.0, 0.0, 0.0], 1.0], 'axis must be non-zero'),
    (qm.matrix_from_axis_angle, [[0.0, 0.0, 0.0], 1.0], 'axis must be non-zero'),
    (qm.exp_increment, [V, [0.1, 0.2]], 'dt must be a scalar'),
    (qm.small_angle_increment, [V, 'a'], 'dt must be a scalar'),
    (qm.suh_third_order_step, [[Q, Q], V, V, 0.01], re.escape('q must have shape (4,)')),
])
def test_degenerate_arguments_raise(func, args, message):
    with pytest.raises(ValueError, match=message):
        func(*args)
