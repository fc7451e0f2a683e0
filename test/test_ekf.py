"""Tests of the quaternion indirect Kalman filter (estimator.ekf)."""

import math

import numpy as np
import pytest

from estimator import ekf as ekf_module
from estimator import metrics
from estimator import quaternion as quat
from estimator import simulate
from estimator.ekf import AttitudeEKF, UpdateResult
from estimator.settings import FilterSettings, WORLD_FRAMES

UP = {'enu': np.array([0.0, 0.0, 1.0]), 'ned': np.array([0.0, 0.0, -1.0]),
      'nwu': np.array([0.0, 0.0, 1.0])}
NORTH = {'enu': np.array([0.0, 1.0, 0.0]), 'ned': np.array([1.0, 0.0, 0.0]),
         'nwu': np.array([1.0, 0.0, 0.0])}
EAST = {'enu': np.array([1.0, 0.0, 0.0]), 'ned': np.array([0.0, 1.0, 0.0]),
        'nwu': np.array([0.0, -1.0, 0.0])}
G = 9.80665
DIP = math.radians(60.0)
FIELD = 5.0e-5


def world_field(frame, declination=0.0, dip=DIP, strength=FIELD):
    """Return the magnetic field in world axes (T) with the filter's conventions."""
    north = math.cos(declination) * NORTH[frame] + math.sin(declination) * EAST[frame]
    return strength * (math.cos(dip) * north - math.sin(dip) * UP[frame])


def random_quaternion(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def tilt_error(q1, q2, frame):
    """Return the angle (rad) between the world's up seen in the body by q1 and by q2."""
    a = quat.rotate_to_body(q1, UP[frame])
    b = quat.rotate_to_body(q2, UP[frame])
    return math.acos(min(1.0, float(a @ b)))


def field_azimuth(q, m_body, frame):
    """Return the angle (rad) from north to a body-frame field seen in the world with ``q``.

    Signed about the world's up, east of north positive in every frame.

    :param q: body orientation in the world, x, y, z, w.
    :param m_body: magnetometer reading in body axes, shape (3,).
    :param frame: the world frame, ``enu``, ``ned`` or ``nwu``.
    """
    m_world = quat.rotation_matrix(q).T @ np.asarray(m_body)
    return math.atan2(float(m_world @ EAST[frame]), float(m_world @ NORTH[frame]))


def attitudes(rng):
    """Return test attitudes: random ones and the awkward ones (upside down, near vertical)."""
    qs = [random_quaternion(rng) for _ in range(6)]
    qs.append(quat.from_euler(math.pi, 0.0, 0.3))        # upside down
    qs.append(quat.from_euler(0.2, math.radians(89.0), -2.0))  # nose up
    qs.append(quat.from_euler(-2.5, math.radians(-80.0), 1.0))
    qs.append(quat.from_axis_angle([1.0, 1.0, 0.0], math.pi))  # 180 deg, eta = 0
    return qs


def error_state(q_hat, q):
    """Return q_e with q = q_hat (x) [q_e, 1] (vector part of the unit error quaternion)."""
    d = quat.multiply(quat.inverse(q_hat), q)
    return d[:3] * np.sign(d[3])


# --------------------------------------------------------------------------- Jacobians


@pytest.mark.parametrize('rate,dt', [(0.3, 0.02), (12.0, 0.02), (3.0, 0.2), (0.0, 0.05)])
def test_transition_matches_finite_differences(rate, dt):
    rng = np.random.default_rng(1)
    ekf = AttitudeEKF()
    q_hat = random_quaternion(rng)
    bg_hat = np.array([0.01, -0.02, 0.005])
    axis = rng.normal(size=3)
    y = rate * axis / np.linalg.norm(axis) + bg_hat

    def propagate(x):
        q = quat.normalize(quat.multiply(q_hat, np.append(x[:3], 1.0)))
        bg = bg_hat + x[3:6]
        q1 = quat.multiply(q, quat.exp_increment(y - bg, dt))
        q_hat1 = quat.multiply(q_hat, quat.exp_increment(y - bg_hat, dt))
        return np.concatenate([error_state(q_hat1, q1), x[3:6], x[6:9]])

    eps = 1e-6
    jac = np.empty((9, 9))
    for i in range(9):
        dx = np.zeros(9)
        dx[i] = eps
        jac[:, i] = (propagate(dx) - propagate(-dx)) / (2 * eps)
    f = ekf._transition(y - bg_hat, dt).copy()
    assert np.abs(f - jac).max() < 1e-8
    # The note's 'zero' block is a different (approximate) model: it must differ when turning.
    ekf.set_settings({'a_matrix_block': 'zero'})
    f0 = ekf._transition(y - bg_hat, dt)
    if rate > 0:
        assert np.abs(f0 - jac).max() > 1e-4
    assert np.allclose(f0[0:3, 3:6], -0.5 * dt * np.eye(3))


def test_inlined_integrators_match_quaternion_module():
    rng = np.random.default_rng(13)
    for _ in range(20):
        q = random_quaternion(rng)
        w, w_prev = rng.normal(scale=5.0, size=3), rng.normal(scale=5.0, size=3)
        assert np.allclose(ekf_module._suh3_step(q, w, w_prev, 0.02),
                           quat.suh_third_order_step(q, w, w_prev, 0.02), atol=1e-15)
        assert np.allclose(AttitudeEKF._q_exact_step(q, w, 0.02),
                           quat.multiply(q, quat.exp_increment(w, 0.02)), atol=1e-15)
        assert np.allclose(ekf_module._dcm(q), quat.rotation_matrix(q), atol=1e-15)
    s = rng.normal(size=(3, 3))
    s = s @ s.T + 0.1 * np.eye(3)
    assert np.allclose(ekf_module._inv_spd3(s), np.linalg.inv(s), rtol=1e-12)
    assert ekf_module._inv_spd3(np.zeros((3, 3))) is None


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_measurement_jacobians_match_finite_differences(frame):
    rng = np.random.default_rng(2)
    ekf = AttitudeEKF(FilterSettings(world_frame=frame))
    q_true = random_quaternion(rng)
    m_w = world_field(frame)
    ekf.initialize(quat.rotate_to_body(q_true, G * UP[frame]),
                   quat.rotate_to_body(q_true, m_w))
    ekf._ba = np.array([0.03, -0.01, 0.02])
    q_hat = ekf.q
    g_w = G * UP[frame]
    assert np.allclose(ekf.magnetic_reference, m_w, atol=1e-12)

    def accel(x):
        q = quat.normalize(quat.multiply(q_hat, np.append(x[:3], 1.0)))
        return quat.rotate_to_body(q, g_w) + ekf.accel_bias + x[6:9]

    def mag(x):
        q = quat.normalize(quat.multiply(q_hat, np.append(x[:3], 1.0)))
        return quat.rotate_to_body(q, m_w)

    for model, func, scale in ((ekf._accel_model, accel, 1.0), (ekf._mag_model, mag, FIELD)):
        prediction, h = model()
        h = h.copy()
        assert np.allclose(prediction, func(np.zeros(9)), atol=1e-12 * max(scale, 1.0))
        eps = 1e-6
        jac = np.empty((3, 9))
        for i in range(9):
            dx = np.zeros(9)
            dx[i] = eps
            jac[:, i] = (func(dx) - func(-dx)) / (2 * eps)
        assert np.abs(h - jac).max() < 1e-7 * max(scale * 1e4, 1.0) * G


# ------------------------------------------------------------------- initialisation


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_initialize_any_attitude(frame):
    rng = np.random.default_rng(3)
    for q_true in attitudes(rng):
        accel = quat.rotate_to_body(q_true, G * UP[frame])
        mag = quat.rotate_to_body(q_true, world_field(frame))
        ekf = AttitudeEKF(FilterSettings(world_frame=frame))
        ekf.initialize(accel, mag)
        assert ekf.heading_aligned
        assert math.degrees(quat.angle_between(ekf.q, q_true)) < 0.5
        assert quat.angle_between(ekf.q, q_true) < 1e-6
        ekf.initialize(accel)
        assert not ekf.heading_aligned
        assert math.degrees(tilt_error(ekf.q, q_true, frame)) < 0.5
        assert tilt_error(ekf.q, q_true, frame) < 1e-6
        # 6D: a magnetometer sample is ignored
        ekf6 = AttitudeEKF(FilterSettings(world_frame=frame, use_mag=False))
        ekf6.initialize(accel, mag)
        assert not ekf6.heading_aligned
        assert tilt_error(ekf6.q, q_true, frame) < 1e-6
    ekf = AttitudeEKF(FilterSettings(world_frame=frame))
    ekf.initialize(accel)
    s = ekf.settings.initial_attitude_sigma
    assert np.allclose(ekf.attitude_sigma, s)
    assert np.allclose(np.diag(ekf.P)[3:6], ekf.settings.initial_gyro_bias_sigma ** 2)
    assert np.allclose(np.diag(ekf.P)[6:9], ekf.settings.initial_accel_bias_sigma ** 2)


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_first_mag_sample_aligns_heading_at_once(frame):
    rng = np.random.default_rng(4)
    q_true = random_quaternion(rng)
    ekf = AttitudeEKF(FilterSettings(world_frame=frame))
    ekf.initialize(quat.rotate_to_body(q_true, G * UP[frame]))
    assert quat.angle_between(ekf.q, q_true) > 0.1  # heading unknown before
    res = ekf.update_mag(quat.rotate_to_body(q_true, world_field(frame)))
    assert res.accepted and res.reason == 'heading_aligned'
    assert quat.angle_between(ekf.q, q_true) < 1e-6
    assert np.allclose(ekf.magnetic_reference, world_field(frame), atol=1e-12)
    # the next sample is filtered, with a zero innovation on noise-free data
    res = ekf.update_mag(quat.rotate_to_body(q_true, world_field(frame)))
    assert res.reason == 'ok' and np.abs(res.innovation).max() < 1e-12


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_declination_and_given_reference(frame):
    """A positive declination: magnetic north east of true north; heading stays true."""
    rng = np.random.default_rng(5)
    q_true = random_quaternion(rng)
    decl = math.radians(12.0)
    m_w = world_field(frame, declination=decl)
    accel = quat.rotate_to_body(q_true, G * UP[frame])
    mag = quat.rotate_to_body(q_true, m_w)
    ekf = AttitudeEKF(FilterSettings(world_frame=frame, magnetic_declination=decl))
    ekf.initialize(accel, mag)
    assert quat.angle_between(ekf.q, q_true) < 1e-6
    # a wrong sign would be off by twice the declination
    ekf_wrong = AttitudeEKF(FilterSettings(world_frame=frame, magnetic_declination=-decl))
    ekf_wrong.initialize(accel, mag)
    assert quat.angle_between(ekf_wrong.q, q_true) == pytest.approx(2 * decl, abs=1e-6)
    # given (not learnt) reference: identical result, reference from the settings
    given = FilterSettings(world_frame=frame, magnetic_declination=decl,
                           learn_magnetic_reference=False, magnetic_dip=DIP,
                           magnetic_field_strength=FIELD)
    ekf2 = AttitudeEKF(given)
    ekf2.initialize(accel)
    assert np.allclose(ekf2.magnetic_reference, m_w, atol=1e-15)
    ekf2.update_mag(mag)
    assert quat.angle_between(ekf2.q, q_true) < 1e-6


# ------------------------------------------------------------------------ updates


def test_joseph_form_keeps_p_symmetric_positive_definite():
    rng = np.random.default_rng(6)
    for s in (FilterSettings(accel_nis_gate=0.0),  # every update applied, none gated
              FilterSettings(process_noise='per_step', integrator='suh3', accel_noise=1e-6,
                             mag_noise=1e-12, gyro_noise=6e-3, accel_nis_gate=0.0)):
        ekf = AttitudeEKF(s)
        ekf.initialize([0.1, 0.2, 9.8], [2e-5, 0.0, -4e-5])
        for k in range(1500):
            ekf.predict(rng.normal(scale=2.0, size=3), 0.02)
            res = ekf.update_accel(rng.normal(scale=5.0, size=3) + [0, 0, 9.8])
            assert res.accepted
            if k % 5 == 0:
                assert ekf.update_mag(rng.normal(scale=3e-5, size=3)).accepted
            p = ekf.P
            assert np.array_equal(p, p.T)
        assert np.linalg.eigvalsh(ekf.P).min() > 0.0
        assert np.all(np.isfinite(ekf.P))


def test_update_result_fields_and_last_results():
    ekf = AttitudeEKF()
    res = ekf.update_accel([0.0, 0.0, G])
    assert not res.accepted and res.reason == 'not_initialized'
    ekf.predict([0.1, 0.0, 0.0], 0.01)  # before initialize: no effect
    ekf.initialize([0.0, 0.0, G])
    assert np.allclose(ekf.q, [0, 0, 0, 1])
    res = ekf.update_accel([0.1, 0.0, G])
    assert isinstance(res, UpdateResult) and res.accepted and res.reason == 'ok'
    assert res.innovation.shape == (3,) and res.S.shape == (3, 3)
    expected = res.innovation @ np.linalg.solve(res.S, res.innovation)
    assert res.nis == pytest.approx(expected)
    assert ekf.last_accel_update is res
    res = ekf.update_accel([np.nan, 0.0, G])
    assert not res.accepted and res.reason == 'non_finite'
    with pytest.raises(ValueError, match='accel'):
        ekf.update_accel([0.0, G])
    with pytest.raises(ValueError, match='cov'):
        ekf.update_accel([0.0, 0.0, G], np.eye(2))
    with pytest.raises(ValueError, match='dt'):
        ekf.predict([0.0, 0.0, 0.0], 0.0)
    ekf6 = AttitudeEKF(FilterSettings(use_mag=False))
    ekf6.initialize([0.0, 0.0, G])
    res = ekf6.update_mag([2e-5, 0.0, -4e-5])
    assert not res.accepted and res.reason == 'mag_disabled'


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_mag_update_changes_heading_only(frame):
    rng = np.random.default_rng(7)
    ekf = AttitudeEKF(FilterSettings(world_frame=frame))
    q_true = random_quaternion(rng)
    m_w = world_field(frame)
    ekf.initialize(quat.rotate_to_body(q_true, G * UP[frame]),
                   quat.rotate_to_body(q_true, m_w))
    # correlate heading with the biases and tilt, then give a magnetometer sample that
    # disagrees in heading and in dip
    for _ in range(50):
        ekf.predict(rng.normal(scale=0.5, size=3), 0.02)
        a = quat.rotate_to_body(ekf.q, G * UP[frame])
        ekf.update_accel(a + rng.normal(scale=0.05, size=3))
    q_wrong = quat.multiply(q_true, quat.from_axis_angle(rng.normal(size=3), 0.3))
    before_up = quat.rotate_to_body(ekf.q, UP[frame])
    bg, ba, q0 = ekf.gyro_bias, ekf.accel_bias, ekf.q
    res = ekf.update_mag(quat.rotate_to_body(q_wrong, world_field(frame, dip=0.9)))
    assert res.accepted and res.reason == 'ok'
    after_up = quat.rotate_to_body(ekf.q, UP[frame])
    assert np.abs(after_up - before_up).max() < 1e-9
    assert np.array_equal(ekf.gyro_bias, bg) and np.array_equal(ekf.accel_bias, ba)
    assert quat.angle_between(ekf.q, q0) > 1e-3  # heading did move, in this same call
    # ... and toward the heading the sample shows: the sample's horizontal part, taken to the
    # world with the estimate, points closer to north after the update than before.
    m_body = quat.rotate_to_body(q_wrong, world_field(frame, dip=0.9))
    before, after = field_azimuth(q0, m_body, frame), field_azimuth(ekf.q, m_body, frame)
    assert abs(after) < 0.9 * abs(before), (math.degrees(before), math.degrees(after))


def run_stationary(frame, rng, steps=1500, dt=0.02, use_mag=True, start_error=0.5,
                   bias=(0.0, 0.0, 0.0)):
    # accel_nis_gate 0: estimator.ekf has the default gate but not its timeout, and a start
    # this far off is gated for good there (the kernel's timeout: test_accel_model).
    s = FilterSettings(world_frame=frame, use_mag=use_mag, accel_nis_gate=0.0)
    ekf = AttitudeEKF(s)
    q_true = random_quaternion(rng)
    m_w = world_field(frame)
    q_start = quat.multiply(q_true, quat.from_axis_angle(rng.normal(size=3), start_error))
    ekf.initialize(quat.rotate_to_body(q_start, G * UP[frame]),
                   quat.rotate_to_body(q_start, m_w))
    a_true = quat.rotate_to_body(q_true, G * UP[frame])
    m_true = quat.rotate_to_body(q_true, m_w)
    for _ in range(steps):
        ekf.predict(np.asarray(bias) + rng.normal(scale=8.5e-4 / math.sqrt(dt), size=3), dt)
        ekf.update_accel(a_true + rng.normal(scale=0.05, size=3))
        ekf.update_mag(m_true + rng.normal(scale=2e-6, size=3))
    return ekf, q_true


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_stationary_filter_converges(frame):
    rng = np.random.default_rng(8)
    ekf, q_true = run_stationary(frame, rng)
    # From 29 degrees off to within 2 degrees (sign invariant). At rest the horizontal
    # accelerometer bias and the tilt cannot be told apart, hence ~0.4 degree tilt sigma.
    err = math.degrees(quat.angle_between(ekf.q, q_true))
    assert err < 2.0
    assert np.all(ekf.attitude_sigma < math.radians(1.0))


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_6d_mode_tilt_converges(frame):
    rng = np.random.default_rng(9)
    ekf, q_true = run_stationary(frame, rng, use_mag=False, start_error=0.3)
    assert math.degrees(tilt_error(ekf.q, q_true, frame)) < 0.5
    assert ekf.last_mag_update.reason == 'mag_disabled'


def test_gyro_bias_converges_while_rotating():
    rng = np.random.default_rng(10)
    frame = 'ned'
    dt = 0.01
    bias = np.array([-0.019, 0.013, -0.006])
    s = FilterSettings(world_frame=frame, initial_gyro_bias_sigma=0.05)
    ekf = AttitudeEKF(s)
    q = random_quaternion(rng)
    m_w = world_field(frame)
    ekf.initialize(quat.rotate_to_body(q, G * UP[frame]), quat.rotate_to_body(q, m_w))
    n = 6000
    t = np.arange(n) * dt
    rates = np.stack([0.6 * np.sin(0.5 * t), 0.4 * np.cos(0.3 * t), 0.5 * np.sin(0.2 * t + 1)],
                     axis=1)
    for k in range(n):
        w = rates[k]
        ekf.predict(w + bias + rng.normal(scale=8.5e-3, size=3), dt)
        q = quat.multiply(q, quat.exp_increment(w, dt))
        ekf.update_accel(quat.rotate_to_body(q, G * UP[frame]) + rng.normal(scale=0.05, size=3))
        if k % 2 == 0:
            ekf.update_mag(quat.rotate_to_body(q, m_w) + rng.normal(scale=2e-6, size=3))
    assert np.abs(ekf.gyro_bias - bias).max() < 1.5e-3
    assert math.degrees(quat.angle_between(ekf.q, q)) < 1.0


def test_orientation_covariance_world_matches_monte_carlo():
    rng = np.random.default_rng(11)
    ekf = AttitudeEKF()
    ekf.initialize(quat.rotate_to_body(random_quaternion(rng), [0, 0, G]))
    a = rng.normal(size=(3, 3)) * 0.02
    ekf._P[0:3, 0:3] = a @ a.T
    cov = ekf.orientation_covariance_world()
    q_hat = ekf.q
    r_hat = quat.rotation_matrix(q_hat).T  # body to world
    samples = rng.multivariate_normal(np.zeros(3), ekf.P[0:3, 0:3], size=4000)
    vecs = []
    for q_e in samples:
        q = quat.normalize(quat.multiply(q_hat, np.append(q_e, 1.0)))
        dq = quat.from_matrix(quat.rotation_matrix(q).T @ r_hat.T)  # world-side error
        # from_matrix reads its argument as a C (world to body): its rotation vector is -angle
        vecs.append(-2.0 * dq[:3] * np.sign(dq[3]))
    mc = np.cov(np.array(vecs).T)
    assert np.abs(mc - cov).max() < 0.1 * np.abs(cov).max()
    assert np.allclose(cov, cov.T)


# ----------------------------------------------------------------------- settings


def test_set_settings_keeps_state():
    rng = np.random.default_rng(12)
    ekf, _ = run_stationary('enu', rng, steps=100)
    ekf.predict([0.2, -0.1, 0.3], 0.02)
    q, p, bg, ba = ekf.q, ekf.P, ekf.gyro_bias, ekf.accel_bias
    ekf.set_settings({'sign_flip': True, 'a_matrix_block': 'zero', 'gyro_noise': 0.01,
                      'integrator': 'suh3', 'process_noise': 'per_step'})
    assert ekf.initialized
    assert quat.angle_between(ekf.q, q) == 0.0 and ekf.q[3] >= 0.0
    assert np.array_equal(ekf.P, p)
    assert np.array_equal(ekf.gyro_bias, bg) and np.array_equal(ekf.accel_bias, ba)
    assert ekf.settings.a_matrix_block == 'zero' and ekf.settings.gyro_noise == 0.01
    # the new noise acts on the next step: per-step Q is 0.25 * 0.01^2 on q_e
    ekf.set_settings({'process_noise': 'per_step', 'a_matrix_block': 'zero'})
    p0 = ekf.P
    ekf.predict([0.0, 0.0, 0.0], 0.02)
    f = np.eye(9)
    f[0:3, 3:6] = -0.01 * np.eye(3)
    expected = f @ p0 @ f.T
    expected[0:3, 0:3] += 0.25e-4 * np.eye(3)
    expected[3:6, 3:6] += ekf.settings.gyro_bias_noise ** 2 * np.eye(3)
    expected[6:9, 6:9] += ekf.settings.accel_bias_noise ** 2 * np.eye(3)
    assert np.allclose(ekf.P, expected, rtol=1e-12, atol=1e-18)
    ekf.set_settings(FilterSettings())
    assert ekf.initialized and ekf.settings == FilterSettings()


def test_invalid_settings_raise_naming_the_setting():
    with pytest.raises(ValueError, match='gyro_noise'):
        FilterSettings(gyro_noise=-1.0)
    ekf = AttitudeEKF()
    for name, value in (('a_matrix_block', 'one'), ('integrator', 'rk4'),
                        ('process_noise', 'white'), ('sign_flip', 'yes'),
                        ('accel_noise', 0.0), ('initial_attitude_sigma', float('nan'))):
        with pytest.raises(ValueError, match=name):
            ekf.set_settings({name: value})
    with pytest.raises(ValueError, match='no_such_setting'):
        ekf.set_settings({'no_such_setting': 1.0})
    with pytest.raises(ValueError, match='settings'):
        AttitudeEKF('enu')
    ekf.initialize([0.0, 0.0, G])
    with pytest.raises(ValueError, match='world_frame'):
        ekf.set_settings({'world_frame': 'ned'})
    assert ekf.settings == FilterSettings()
    ekf.reset()
    ekf.set_settings({'world_frame': 'ned'})
    assert ekf.settings.world_frame == 'ned'


# ------------------------------------------------- the seed note's scenario (simulate)

# The reference tuning of seed-notes section 4: P0 = diag(0.04, 1e-6, 4e-4) per block,
# Q = diag(9e-6, 1e-6, 1e-6) per step (0.25 * 0.006^2 = 9e-6), R = diag(2.304e-3, 4 uT^2).
REFERENCE_TUNING = dict(
    world_frame='nwu', gravity=simulate.SEED_GRAVITY, process_noise='per_step',
    integrator='suh3', gyro_noise=6e-3, gyro_bias_noise=1e-3, accel_bias_noise=1e-3,
    accel_noise=0.048, mag_noise=2e-6, initial_attitude_sigma=0.4,
    initial_gyro_bias_sigma=1e-3, initial_accel_bias_sigma=0.02)
SEED_FRAME = dict(world_frame='nwu', gravity=simulate.SEED_GRAVITY)


def run_scenario(settings, sc):
    """Run the filter over a scenario the way the core does; return (N, 4) estimates.

    Sample 0 initialises (accelerometer and magnetometer); every later sample k: predict with
    gyro k over dt, then the accelerometer and magnetometer updates of sample k.
    """
    ekf = AttitudeEKF(settings)
    ekf.initialize(sc.accel[0], sc.mag[0])
    out = np.empty((len(sc.gyro), 4))
    out[0] = ekf.q
    for k in range(1, len(sc.gyro)):
        ekf.predict(sc.gyro[k], sc.dt)
        ekf.update_accel(sc.accel[k])
        ekf.update_mag(sc.mag[k])
        out[k] = ekf._q
    return out, ekf


@pytest.fixture(scope='module')
def seed_suh3_truth():
    return simulate.seed_scenario(seed=0, truth='suh3')


@pytest.fixture(scope='module')
def seed_fine_truth():
    return simulate.seed_scenario(seed=0)


def test_seed_note_table(seed_suh3_truth):
    """The note's table: reference tuning, truth integrated the reference's way."""
    sc = seed_suh3_truth
    note = {'skew': 0.004317, 'zero': 0.004158}
    angles = {}
    for block in ('skew', 'zero'):
        for flip in (False, True):
            s = FilterSettings(**REFERENCE_TUNING, sign_flip=flip, a_matrix_block=block)
            q_est, _ = run_scenario(s, sc)
            _, rmse = metrics.raw_component_mse(q_est, sc.q_true)
            angles[block, flip] = quat.angle_between(q_est, sc.q_true)
            if not flip:
                assert rmse == pytest.approx(note[block], rel=0.10)
            else:
                assert np.all(q_est[:, 3] >= 0.0)
        # the flip changes the sign of the estimate only: bit-identical attitude errors
        assert np.array_equal(angles[block, False], angles[block, True])


def test_seed_defaults(seed_fine_truth, seed_suh3_truth):
    """Defaults (continuous noise, exact integrator, mean rate) on the seed scenario."""
    sc = seed_fine_truth
    q_est, ekf = run_scenario(FilterSettings(**SEED_FRAME), sc)
    _, rmse = metrics.raw_component_mse(q_est, sc.q_true)
    assert rmse <= 0.0020
    angle_rms = math.degrees(math.sqrt(np.mean(quat.angle_between(q_est, sc.q_true)[1:] ** 2)))
    assert angle_rms < 0.45
    assert np.abs(ekf.gyro_bias - simulate.SEED_GYRO_BIAS).max() < 1e-3
    # the note's "Q_d discretised properly": suh3 on the reference's truth reaches it too
    sc = seed_suh3_truth
    q_est, _ = run_scenario(FilterSettings(**SEED_FRAME, integrator='suh3'), sc)
    assert metrics.raw_component_mse(q_est, sc.q_true)[1] <= 0.0020
