"""The filter's algebra and behaviour, step by step, on the numpy reference (the specification).

The reference's functions (``estimator.filter.reference``) against the quaternion module and
finite differences (transition matrix, measurement Jacobians, integrators, inverses), then the
filter's steps one at a time (``reference_steps.ReferenceSteps``: initialisation in every
world frame, the heading-only magnetometer update, Joseph's form, convergence, the world-frame
covariance), the settings through the facade (both backends), and the seed note's scenario
through the kernel (the reference equals it after every event: ``test_reference_kernel``).
"""

import math

import numpy as np
import pytest
from reference_steps import capture, ReferenceSteps

from estimator import metrics
from estimator import quaternion as quat
from estimator import simulate
from estimator.filter import layout, reference as ref
from estimator.filter.kernel import BACKENDS, Events, KernelEKF, KernelFilter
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


def jacobian(func, rows, eps=1e-6):
    """Return the central-difference Jacobian (rows, 9) of ``func`` at the zero error state."""
    jac = np.empty((rows, 9))
    for i in range(9):
        dx = np.zeros(9)
        dx[i] = eps
        jac[:, i] = (func(dx) - func(-dx)) / (2 * eps)
    return jac


@pytest.mark.parametrize('rate,dt', [(0.3, 0.02), (12.0, 0.02), (3.0, 0.2), (0.0, 0.05),
                                     (0.1, 0.05)])
def test_transition_matches_finite_differences(rate, dt):
    """F of the ``skew`` block is the error state's transition; (0.1, 0.05): F's series."""
    rng = np.random.default_rng(1)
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

    jac = jacobian(propagate, 9)
    branches = {}
    ref.trace_branches(branches)
    try:
        f = ref.transition(y - bg_hat, dt, True)
    finally:
        ref.trace_branches(None)
    assert np.abs(f - jac).max() < 1e-8
    if 0 < rate * dt < ref.SMALL_ANGLE:
        assert set(branches) == {'F: series'}
    # The note's 'zero' block is a different (approximate) model: it must differ when turning.
    f0 = ref.transition(y - bg_hat, dt, False)
    if rate > 0:
        assert np.abs(f0 - jac).max() > 1e-4
    assert np.allclose(f0[0:3, 3:6], -0.5 * dt * np.eye(3))


def test_series_and_closed_forms_agree_at_their_limits():
    """F's and the increment's series equal their closed forms where they switch."""
    rng = np.random.default_rng(14)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        dt = 0.01
        for limit, fn in ((ref.SMALL_ANGLE, lambda w: ref.transition(w, dt, True)),
                          (2.0 * ref.SMALL_HALF_ANGLE, lambda w: ref.exp_increment(w, dt))):
            below = fn(axis * limit / dt * (1.0 - 1e-13))
            above = fn(axis * limit / dt * (1.0 + 1e-13))
            assert np.abs(below - above).max() < 1e-12


def test_reference_algebra_matches_quaternion_module():
    rng = np.random.default_rng(13)
    for _ in range(20):
        q = random_quaternion(rng)
        w, w_prev = rng.normal(scale=5.0, size=3), rng.normal(scale=5.0, size=3)
        suh = ref.qmul(q, ref.suh3_increment(w, w_prev, 0.02))
        assert np.allclose(suh / np.linalg.norm(suh),
                           quat.suh_third_order_step(q, w, w_prev, 0.02), atol=1e-15)
        assert np.allclose(ref.qmul(q, ref.exp_increment(w, 0.02)),
                           quat.multiply(q, quat.exp_increment(w, 0.02)), atol=1e-15)
        assert np.allclose(ref.dcm(q), quat.rotation_matrix(q), atol=1e-15)
        assert np.allclose(ref.skew(w) @ w_prev, np.cross(w, w_prev), atol=1e-14)
    s = rng.normal(size=(3, 3))
    s = s @ s.T + 0.1 * np.eye(3)
    for inverse in (ref.inverse_by_cholesky, ref.inverse_by_cofactors):
        assert np.allclose(inverse(s), np.linalg.inv(s), rtol=1e-12)
        assert inverse(np.zeros((3, 3))) is None
        assert inverse(np.diag([1.0, -1.0, 1.0])) is None
    assert ref.inverse_by_cholesky(np.diag([1.0, 1.0, np.nan])) is None


def aligned(frame, rng, **settings):
    """Return ``(ReferenceSteps, q_true, m_w)`` initialised at a random attitude, heading set.

    :param settings: further ``FilterSettings`` fields.
    """
    f = ReferenceSteps(FilterSettings(world_frame=frame, **settings))
    q_true = random_quaternion(rng)
    m_w = world_field(frame)
    f.initialize(quat.rotate_to_body(q_true, G * UP[frame]), quat.rotate_to_body(q_true, m_w))
    return f, q_true, m_w


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_measurement_jacobians_match_finite_differences(frame):
    """The H and the prediction each update builds (captured in the reference's calls)."""
    f, q_true, m_w = aligned(frame, np.random.default_rng(2))
    f.x.accel_bias = np.array([0.03, -0.01, 0.02])
    q_hat, ba = f.q, f.accel_bias
    g_w = G * UP[frame]
    assert np.allclose(f.magnetic_reference, m_w, atol=1e-12)

    def accel(x):
        q = quat.normalize(quat.multiply(q_hat, np.append(x[:3], 1.0)))
        return quat.rotate_to_body(q, g_w) + ba + x[6:9]

    def mag(x):
        q = quat.normalize(quat.multiply(q_hat, np.append(x[:3], 1.0)))
        return quat.rotate_to_body(q, m_w)

    y_a = accel(np.zeros(9)) + [0.01, -0.02, 0.03]
    y_m = mag(np.zeros(9)) + [1e-7, 2e-7, -1e-7]
    for update, y, func, scale in ((f.update_accel, y_a, accel, 1.0),
                                   (f.update_mag, y_m, mag, FIELD)):
        f.x.q, f.x.accel_bias = q_hat, ba
        with capture('_gain_terms') as calls:
            res = update(y)
        assert res.accepted and res.reason == 'ok'
        h = calls[-1][1]
        prediction = func(np.zeros(9))
        jac = jacobian(func, 3)
        assert np.abs(h - jac).max() < 1e-7 * max(scale * 1e4, 1.0) * G
        # the innovation z = y - prediction: its NIS with the S of the same P
        p = calls[-1][0]
        r = calls[-1][2]
        z = y - prediction
        s = h @ p @ h.T + r
        assert res.nis == pytest.approx(float(z @ np.linalg.solve(s, z)), rel=1e-6)


# ------------------------------------------------------------------- initialisation


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_initialize_any_attitude(frame):
    rng = np.random.default_rng(3)
    for q_true in attitudes(rng):
        accel = quat.rotate_to_body(q_true, G * UP[frame])
        mag = quat.rotate_to_body(q_true, world_field(frame))
        f = ReferenceSteps(FilterSettings(world_frame=frame))
        assert f.initialize(accel, mag)
        assert f.heading_aligned
        assert quat.angle_between(f.q, q_true) < 1e-6
        f.initialize(accel)
        assert not f.heading_aligned
        assert tilt_error(f.q, q_true, frame) < 1e-6
        # 6D: a magnetometer sample is ignored
        f6 = ReferenceSteps(FilterSettings(world_frame=frame, use_mag=False))
        f6.initialize(accel, mag)
        assert not f6.heading_aligned
        assert tilt_error(f6.q, q_true, frame) < 1e-6
    f = ReferenceSteps(FilterSettings(world_frame=frame))
    assert not f.initialize(np.zeros(3))  # no tilt: nothing changed
    assert not f.initialized
    f.initialize(accel)
    s = f.settings.initial_attitude_sigma
    assert np.allclose(f.attitude_sigma, s)
    assert np.allclose(np.diag(f.P)[3:6], f.settings.initial_gyro_bias_sigma ** 2)
    assert np.allclose(np.diag(f.P)[6:9], f.settings.initial_accel_bias_sigma ** 2)


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_first_mag_sample_aligns_heading_at_once(frame):
    rng = np.random.default_rng(4)
    q_true = random_quaternion(rng)
    f = ReferenceSteps(FilterSettings(world_frame=frame))
    f.initialize(quat.rotate_to_body(q_true, G * UP[frame]))
    assert quat.angle_between(f.q, q_true) > 0.1  # heading unknown before
    res = f.update_mag(quat.rotate_to_body(q_true, world_field(frame)))
    assert res.accepted and res.reason == 'heading_aligned'
    assert quat.angle_between(f.q, q_true) < 1e-6
    assert np.allclose(f.magnetic_reference, world_field(frame), atol=1e-12)
    # the next sample is filtered, with a zero innovation on noise-free data
    q0 = f.q
    with capture('_correct_heading') as calls:
        res = f.update_mag(quat.rotate_to_body(q_true, world_field(frame)))
    assert res.reason == 'ok' and np.abs(calls[0][1]).max() < 1e-12 * FIELD * 1e6
    assert np.abs(f.q - q0).max() < 1e-9


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_declination_and_given_reference(frame):
    """A positive declination: magnetic north east of true north; heading stays true."""
    rng = np.random.default_rng(5)
    q_true = random_quaternion(rng)
    decl = math.radians(12.0)
    m_w = world_field(frame, declination=decl)
    accel = quat.rotate_to_body(q_true, G * UP[frame])
    mag = quat.rotate_to_body(q_true, m_w)
    f = ReferenceSteps(FilterSettings(world_frame=frame, magnetic_declination=decl))
    f.initialize(accel, mag)
    assert quat.angle_between(f.q, q_true) < 1e-6
    # a wrong sign would be off by twice the declination
    wrong = ReferenceSteps(FilterSettings(world_frame=frame, magnetic_declination=-decl))
    wrong.initialize(accel, mag)
    assert quat.angle_between(wrong.q, q_true) == pytest.approx(2 * decl, abs=1e-6)
    # given (not learnt) reference: identical result, reference from the settings
    given = FilterSettings(world_frame=frame, magnetic_declination=decl,
                           learn_magnetic_reference=False, magnetic_dip=DIP,
                           magnetic_field_strength=FIELD)
    f2 = ReferenceSteps(given)
    f2.initialize(accel)
    assert np.allclose(f2.magnetic_reference, m_w, atol=1e-15)
    f2.update_mag(mag)
    assert quat.angle_between(f2.q, q_true) < 1e-6


# ------------------------------------------------------------------------ updates


def test_joseph_form_keeps_p_symmetric_positive_definite():
    rng = np.random.default_rng(6)
    for s in (FilterSettings(), FilterSettings(process_noise='per_step', integrator='suh3',
                                               accel_noise=1e-6, mag_noise=1e-12,
                                               gyro_noise=6e-3)):
        # random fields and specific forces: the default norm/dip gate (issue 13) and NIS
        # gate (issue 15) would skip them
        f = ReferenceSteps(s.replaced(mag_norm_tolerance=0.0, mag_dip_tolerance=0.0,
                                      accel_nis_gate=0.0))
        f.initialize([0.1, 0.2, 9.8], [2e-5, 0.0, -4e-5])
        for k in range(300):
            f.predict(rng.normal(scale=2.0, size=3), 0.02)
            assert f.update_accel(rng.normal(scale=5.0, size=3) + [0, 0, 9.8]).accepted
            if k % 5 == 0:
                assert f.update_mag(rng.normal(scale=3e-5, size=3)).accepted
            p = f.P
            assert np.array_equal(p, p.T)
        assert np.linalg.eigvalsh(f.P).min() > 0.0
        assert np.all(np.isfinite(f.P))


def test_update_outcomes():
    f = ReferenceSteps()
    res = f.update_accel([0.0, 0.0, G])
    assert not res.accepted and res.reason == 'not_initialized'
    assert f.update_mag([2e-5, 0.0, -4e-5]).reason == 'not_initialized'
    f.predict([0.1, 0.0, 0.0], 0.01)  # before initialize: no effect but the sample kept
    assert np.allclose(f.q, [0, 0, 0, 1]) and f.x.has_gyro_prev
    f.initialize([0.0, 0.0, G])
    assert np.allclose(f.q, [0, 0, 0, 1])
    res = f.update_accel([0.1, 0.0, G])
    assert res.accepted and res.reason == 'ok' and res.nis > 0.0
    res = f.update_accel([np.nan, 0.0, G])
    assert not res.accepted and res.reason == 'non_finite'
    res = f.update_accel([0.0, 0.0, G], np.diag([1.0, np.inf, 1.0]))
    assert res.reason == 'non_finite'
    f6 = ReferenceSteps(FilterSettings(use_mag=False))
    f6.initialize([0.0, 0.0, G])
    res = f6.update_mag([2e-5, 0.0, -4e-5])
    assert not res.accepted and res.reason == 'mag_disabled'


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_mag_update_changes_heading_only(frame):
    rng = np.random.default_rng(7)
    # a sample off in dip on purpose: the default norm/dip gate (issue 13) off
    f, q_true, _ = aligned(frame, rng, mag_norm_tolerance=0.0, mag_dip_tolerance=0.0)
    # correlate heading with the biases and tilt, then give a magnetometer sample that
    # disagrees in heading and in dip
    for _ in range(50):
        f.predict(rng.normal(scale=0.5, size=3), 0.02)
        a = quat.rotate_to_body(f.q, G * UP[frame])
        f.update_accel(a + rng.normal(scale=0.05, size=3))
    q_wrong = quat.multiply(q_true, quat.from_axis_angle(rng.normal(size=3), 0.3))
    before_up = quat.rotate_to_body(f.q, UP[frame])
    bg, ba, q0 = f.gyro_bias, f.accel_bias, f.q
    res = f.update_mag(quat.rotate_to_body(q_wrong, world_field(frame, dip=0.9)))
    assert res.accepted and res.reason == 'ok'
    after_up = quat.rotate_to_body(f.q, UP[frame])
    assert np.abs(after_up - before_up).max() < 1e-9
    assert np.array_equal(f.gyro_bias, bg) and np.array_equal(f.accel_bias, ba)
    assert quat.angle_between(f.q, q0) > 1e-3  # heading did move, in this same call
    # ... and toward the heading the sample shows: the sample's horizontal part, taken to the
    # world with the estimate, points closer to north after the update than before.
    m_body = quat.rotate_to_body(q_wrong, world_field(frame, dip=0.9))
    before, after = field_azimuth(q0, m_body, frame), field_azimuth(f.q, m_body, frame)
    assert abs(after) < 0.9 * abs(before), (math.degrees(before), math.degrees(after))


def stationary_events(frame, rng, steps, dt=0.02, start_error=0.5, bias=(0.0, 0.0, 0.0)):
    """Return ``(Events, q_true)``: at rest, the first sample tilted by ``start_error``."""
    q_true = random_quaternion(rng)
    m_w = world_field(frame)
    q_start = quat.multiply(q_true, quat.from_axis_angle(rng.normal(size=3), start_error))
    a_true = quat.rotate_to_body(q_true, G * UP[frame])
    m_true = quat.rotate_to_body(q_true, m_w)
    dt_ns = int(round(dt * 1e9))
    kinds, stamps, values = [layout.MAG, layout.IMU], [T0, T0], [
        np.r_[quat.rotate_to_body(q_start, m_w), 0, 0, 0],
        np.r_[0, 0, 0, quat.rotate_to_body(q_start, G * UP[frame])]]
    for k in range(1, steps):
        t = T0 + k * dt_ns
        gyro = np.asarray(bias) + rng.normal(scale=8.5e-4 / math.sqrt(dt), size=3)
        kinds += [layout.IMU, layout.MAG]
        stamps += [t, t]
        values += [np.r_[gyro, a_true + rng.normal(scale=0.05, size=3)],
                   np.r_[m_true + rng.normal(scale=2e-6, size=3), 0, 0, 0]]
    return Events.from_arrays(kinds, stamps, np.array(values)), q_true


T0 = 1_000_000_000


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_stationary_filter_converges(frame):
    rng = np.random.default_rng(8)
    ev, q_true = stationary_events(frame, rng, 1500)
    f = KernelEKF(FilterSettings(world_frame=frame))
    f.run(ev)
    # From 29 degrees off to within 2 degrees (sign invariant). At rest the horizontal
    # accelerometer bias and the tilt cannot be told apart, hence ~0.4 degree tilt sigma.
    assert math.degrees(quat.angle_between(f.q, q_true)) < 2.0
    assert np.all(f.attitude_sigma < math.radians(1.0))


@pytest.mark.parametrize('frame', WORLD_FRAMES)
def test_6d_mode_tilt_converges(frame):
    rng = np.random.default_rng(9)
    ev, q_true = stationary_events(frame, rng, 1500, start_error=0.3)
    f = KernelEKF(FilterSettings(world_frame=frame, use_mag=False))
    res = f.run(ev)
    assert math.degrees(tilt_error(f.q, q_true, frame)) < 0.5
    mags = res.reasons[ev.kinds == layout.MAG, 0]
    assert np.all(mags[1:] == layout.REASON['mag_disabled'])


def test_gyro_bias_converges_while_rotating():
    rng = np.random.default_rng(10)
    frame = 'ned'
    dt, dt_ns = 0.01, 10_000_000
    bias = np.array([-0.019, 0.013, -0.006])
    s = FilterSettings(world_frame=frame, initial_gyro_bias_sigma=0.05)
    q = random_quaternion(rng)
    m_w = world_field(frame)
    n = 6000
    t = np.arange(n) * dt
    rates = np.stack([0.6 * np.sin(0.5 * t), 0.4 * np.cos(0.3 * t), 0.5 * np.sin(0.2 * t + 1)],
                     axis=1)
    kinds, stamps, values = [layout.MAG, layout.IMU], [T0, T0], [
        np.r_[quat.rotate_to_body(q, m_w), 0, 0, 0],
        np.r_[0, 0, 0, quat.rotate_to_body(q, G * UP[frame])]]
    for k in range(1, n):
        w = rates[k]
        q = quat.multiply(q, quat.exp_increment(w, dt))
        kinds.append(layout.IMU)
        stamps.append(T0 + k * dt_ns)
        values.append(np.r_[w + bias + rng.normal(scale=8.5e-3, size=3),
                            quat.rotate_to_body(q, G * UP[frame]) +
                            rng.normal(scale=0.05, size=3)])
        if k % 2 == 0:
            kinds.append(layout.MAG)
            stamps.append(T0 + k * dt_ns)
            values.append(np.r_[quat.rotate_to_body(q, m_w) + rng.normal(scale=2e-6, size=3),
                                0, 0, 0])
    f = KernelEKF(s)
    f.run(Events.from_arrays(kinds, stamps, np.array(values)))
    assert np.abs(f.gyro_bias - bias).max() < 1.5e-3
    assert math.degrees(quat.angle_between(f.q, q)) < 1.0


def test_orientation_covariance_world_matches_monte_carlo():
    rng = np.random.default_rng(11)
    f = ReferenceSteps()
    f.initialize(quat.rotate_to_body(random_quaternion(rng), [0, 0, G]))
    a = rng.normal(size=(3, 3)) * 0.02
    p = f.P
    p[0:3, 0:3] = a @ a.T
    f.x.P = p
    cov = f.record()['orientation_covariance']
    q_hat = f.q
    r_hat = quat.rotation_matrix(q_hat).T  # body to world
    samples = rng.multivariate_normal(np.zeros(3), f.P[0:3, 0:3], size=4000)
    vecs = []
    for q_e in samples:
        q = quat.normalize(quat.multiply(q_hat, np.append(q_e, 1.0)))
        dq = quat.from_matrix(quat.rotation_matrix(q).T @ r_hat.T)  # world-side error
        # from_matrix reads its argument as a C (world to body): its rotation vector is -angle
        vecs.append(-2.0 * dq[:3] * np.sign(dq[3]))
    mc = np.cov(np.array(vecs).T)
    assert np.abs(mc - cov).max() < 0.1 * np.abs(cov).max()
    assert np.allclose(cov, cov.T)
    # the facade's (KernelEKF) world covariance is the record's
    k = KernelEKF()
    k.state.f[0] = f.state.f[0]
    k.state.i[0] = f.state.i[0]
    np.testing.assert_allclose(k.orientation_covariance_world(), cov, rtol=1e-12, atol=1e-20)


# ----------------------------------------------------------------------- settings


def _initialised(backend, settings=None):
    """Return a KernelEKF of ``backend`` after 100 IMU and magnetometer samples at rest."""
    rng = np.random.default_rng(12)
    ev, _ = stationary_events('enu', rng, 100)
    f = KernelEKF(settings, backend=backend)
    f.run(ev)
    return f, int(ev.stamps[-1])


@pytest.mark.parametrize('backend', BACKENDS)
def test_set_settings_keeps_state(backend):
    f, t = _initialised(backend)
    t += 20_000_000
    f.imu(t, [0.2, -0.1, 0.3], [0.0, 0.0, G], flags=layout.FLAG_NO_ACCEL)
    q, p, bg, ba = f.q, f.P, f.gyro_bias, f.accel_bias
    f.set_settings(f.settings.replaced(sign_flip=True, a_matrix_block='zero', gyro_noise=0.01,
                                       integrator='suh3', process_noise='per_step'))
    assert f.initialized
    assert quat.angle_between(f.q, q) == 0.0 and f.q[3] >= 0.0
    assert np.array_equal(f.P, p)
    assert np.array_equal(f.gyro_bias, bg) and np.array_equal(f.accel_bias, ba)
    assert f.settings.a_matrix_block == 'zero' and f.settings.gyro_noise == 0.01
    # the new noise acts on the next step: per-step Q is 0.25 * 0.01^2 on q_e
    f.set_settings(f.settings.replaced(integrator='exact'))
    p0 = f.P
    code = f.imu(t + 20_000_000, f.gyro_bias, [0.0, 0.0, G], flags=layout.FLAG_NO_ACCEL)
    assert layout.REASONS[code] == 'accel_not_provided' and f.estimated
    fm = np.eye(9)
    fm[0:3, 3:6] = -0.01 * np.eye(3)
    expected = fm @ p0 @ fm.T
    expected[0:3, 0:3] += 0.25e-4 * np.eye(3)
    expected[3:6, 3:6] += f.settings.gyro_bias_noise ** 2 * np.eye(3)
    expected[6:9, 6:9] += f.settings.accel_bias_noise ** 2 * np.eye(3)
    assert np.allclose(f.P, expected, rtol=1e-12, atol=1e-18)
    f.set_settings(FilterSettings())
    assert f.initialized and f.settings == FilterSettings()


@pytest.mark.parametrize('backend', BACKENDS)
def test_invalid_settings_raise_naming_the_setting(backend):
    with pytest.raises(ValueError, match='gyro_noise'):
        FilterSettings(gyro_noise=-1.0)
    for name, value in (('a_matrix_block', 'one'), ('integrator', 'rk4'),
                        ('process_noise', 'white'), ('sign_flip', 'yes'),
                        ('accel_noise', 0.0), ('initial_attitude_sigma', float('nan'))):
        with pytest.raises(ValueError, match=name):
            FilterSettings(**{name: value})
    with pytest.raises(ValueError, match='settings'):
        KernelFilter('enu', backend=backend)
    with pytest.raises(ValueError, match='backend'):
        KernelFilter(backend='python')
    f, _ = _initialised(backend)
    with pytest.raises(ValueError, match='world_frame'):
        f.set_settings(FilterSettings(world_frame='ned'))
    assert f.settings == FilterSettings()
    f.reset()
    f.set_settings(FilterSettings(world_frame='ned'))
    assert f.settings.world_frame == 'ned'


# ------------------------------------------------- the seed note's scenario (simulate)

# The reference tuning of seed-notes section 4: P0 = diag(0.04, 1e-6, 4e-4) per block,
# Q = diag(9e-6, 1e-6, 1e-6) per step (0.25 * 0.006^2 = 9e-6), R = diag(2.304e-3, 4 uT^2).
REFERENCE_TUNING = dict(
    world_frame='nwu', gravity=simulate.SEED_GRAVITY, process_noise='per_step',
    integrator='suh3', gyro_noise=6e-3, gyro_bias_noise=1e-3, accel_bias_noise=1e-3,
    accel_noise=0.048, mag_noise=2e-6, initial_attitude_sigma=0.4,
    initial_gyro_bias_sigma=1e-3, initial_accel_bias_sigma=0.02)
SEED_FRAME = dict(world_frame='nwu', gravity=simulate.SEED_GRAVITY)


def scenario_events(sc):
    """Return a scenario's samples as events: sample 0's field first (it initialises with it).

    Then sample k's IMU message before its magnetometer message: predict with gyro k, the
    accelerometer update, the estimate, the magnetometer update (the core's order).
    """
    n = len(sc.gyro)
    dt_ns = int(round(sc.dt * 1e9))
    kinds = np.tile(np.array([layout.IMU, layout.MAG], dtype=np.int8), n)
    kinds[0], kinds[1] = layout.MAG, layout.IMU
    stamps = np.repeat(T0 + dt_ns * np.arange(n, dtype=np.int64), 2)
    values = np.zeros((2 * n, 6))
    values[0::2, 0:3], values[0::2, 3:6] = sc.gyro, sc.accel
    values[1::2, 0:3] = sc.mag
    values[0:2] = values[[1, 0]]
    return Events.from_arrays(kinds, stamps, values)


def run_scenario(settings, sc):
    """Run the filter (the kernel, with the core's rules) over a scenario; return (N, 4) q."""
    kf = KernelFilter([settings])
    res = kf.run(scenario_events(sc), record='imu', record_mode='q')
    assert not np.any(np.isnan(res.record))
    return res.record[:, 0], kf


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
    q_est, kf = run_scenario(FilterSettings(**SEED_FRAME), sc)
    _, rmse = metrics.raw_component_mse(q_est, sc.q_true)
    assert rmse <= 0.0020
    angle_rms = math.degrees(math.sqrt(np.mean(quat.angle_between(q_est, sc.q_true)[1:] ** 2)))
    assert angle_rms < 0.45
    assert np.abs(kf.state.gyro_bias[0] - simulate.SEED_GYRO_BIAS).max() < 1e-3
    # the note's "Q_d discretised properly": suh3 on the reference's truth reaches it too
    sc = seed_suh3_truth
    q_est, _ = run_scenario(FilterSettings(**SEED_FRAME, integrator='suh3'), sc)
    assert metrics.raw_component_mse(q_est, sc.q_true)[1] <= 0.0020
