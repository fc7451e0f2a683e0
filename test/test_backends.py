"""The facade's two backends on the same recordings, and M sets in one run equal each alone.

``KernelFilter(..., backend='kernel')`` (compiled) and ``backend='reference'`` (numpy, the
specification) on random motion with a random dt per step (Q and F rebuilt every step, both
branches of F's closed form), rest, shocks and a magnet, in each world frame and with every
robustness feature: the same outcome codes per event, the estimates (``layout.RECORD``: q,
world covariance, sigmas, trace P, biases, NIS) after every IMU event and the final state.
Then the tuner's shape: ``M`` parameter sets in one run equal each set run alone (bundled bags,
every feature branch, one predict across the small-angle limits), and the replay's single
filter (``replay.run_inputs``, the node's ``EstimatorCore``) equals its set of a batch.
"""

import dataclasses
import math

from conftest import BAGS_DIR, CONFIG_DIR
import numpy as np
import pytest
from reference_compare import check_states

from estimator import bag, replay
from estimator import quaternion as quat
from estimator.filter import layout
from estimator.filter.kernel import BACKENDS, Events, KernelFilter
from estimator.params import load_settings
from estimator.settings import FilterSettings, NodeSettings

FRAMES = ('enu', 'ned', 'nwu')
UP = {'enu': np.array([0.0, 0.0, 1.0]), 'ned': np.array([0.0, 0.0, -1.0]),
      'nwu': np.array([0.0, 0.0, 1.0])}
NORTH = {'enu': np.array([0.0, 1.0, 0.0]), 'ned': np.array([1.0, 0.0, 0.0]),
         'nwu': np.array([1.0, 0.0, 0.0])}
FEATURES = dict(rest_detection=True, rest_min_duration=0.3, accel_lowpass_time_constant=0.05,
                adaptive_external_accel=True, accel_nis_gate=16.3, mag_norm_tolerance=0.1,
                mag_dip_tolerance=0.1, mag_reference_time_constant=5.0,
                mag_disturbance_timeout=1.0)
T0 = 1_000_000_000
# The record's columns compared relative to max(1, |value|); the NIS carries cond(S).
TOL, NIS_TOL = 1e-12, 1e-10


def steps(seed, frame, n, cov=False):
    """Return ``Events`` of random motion with rest, shocks and a magnet (n IMU samples).

    Rates up to about 3 rad/s, a random dt (2 to 30 ms) per step, a rest phase, external
    acceleration and a magnetic disturbance; a magnetometer sample after every third IMU
    sample (same stamp). With ``cov`` the messages carry their R (``FLAG_COV_GIVEN``).
    """
    rng = np.random.default_rng(seed)
    dt = rng.uniform(0.002, 0.03, n)
    rate = np.cumsum(rng.normal(0.0, 0.3, (n, 3)), axis=0)
    rate = 3.0 * np.tanh(rate / 3.0)
    rest = slice(n // 5, n // 5 + n // 4)
    rate[rest] = 0.0
    q = quat.from_euler(0.4, -0.3, 2.0)
    g = 9.80665 * UP[frame]
    m = 5e-5 * (math.cos(1.0) * NORTH[frame] - math.sin(1.0) * UP[frame])
    accel, mag = np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        q = quat.normalize(quat.multiply(q, quat.exp_increment(rate[k], dt[k])))
        accel[k] = quat.rotate_to_body(q, g)
        mag[k] = quat.rotate_to_body(q, m)
    accel[n // 2:n // 2 + 60] += rng.normal(0.0, 4.0, 3)  # a shock
    mag[2 * n // 3:2 * n // 3 + 80] *= 1.6  # a magnet nearby
    bias = np.array([0.01, -0.02, 0.005])
    gyro = rate + bias + rng.normal(0.0, 2e-3, (n, 3))
    accel += rng.normal(0.0, 0.05, (n, 3))
    mag += rng.normal(0.0, 5e-7, (n, 3))
    stamps = T0 + np.cumsum(np.round(dt * 1e9).astype(np.int64))
    kinds, st, values, covs = [], [], [], []
    ra, rm = np.diag([0.003, 0.002, 0.004]).ravel(), np.diag([3e-13, 2e-13, 4e-13]).ravel()
    for k in range(n):
        kinds.append(layout.IMU)
        st.append(stamps[k])
        values.append(np.r_[gyro[k], accel[k]])
        covs.append(ra)
        if k % 3 == 0:
            kinds.append(layout.MAG)
            st.append(stamps[k])
            values.append(np.r_[mag[k], 0.0, 0.0, 0.0])
            covs.append(rm)
    flags = np.full(len(kinds), layout.FLAG_COV_GIVEN if cov else 0, dtype=np.int32)
    return Events.from_arrays(kinds, st, np.array(values), flags,
                              np.array(covs) if cov else None)


def run_both(settings_list, events, ns=None):
    """Run both backends on ``events``; assert they agree; return the kernel's filter."""
    out = {}
    for backend in BACKENDS:
        kf = KernelFilter(settings_list, ns, backend=backend)
        out[backend] = kf, kf.run(events, reasons=True, record='imu')
    (kk, rk), (kr, rr) = out['kernel'], out['reference']
    assert np.array_equal(rk.reasons, rr.reasons)
    a, b = rr.record, rk.record
    assert np.array_equal(np.isnan(a), np.isnan(b))
    err = np.nan_to_num(np.abs(a - b) / np.maximum(1.0, np.abs(a)))
    nis = layout.RECORD.offset['nis_accel']
    assert np.max(np.delete(err, nis, axis=2)) <= TOL
    assert np.max(err[:, :, nis]) <= NIS_TOL
    check_states(kr.state.f, kr.state.i, kk.state.f, kk.state.i, 'final state')
    return kk, rk


def _count(res, reason):
    return int(np.sum(res.reasons == layout.REASON[reason]))


@pytest.mark.parametrize('frame', FRAMES)
@pytest.mark.parametrize('variant', [{}, {'gyro_step_rate': 'latest'},
                                     {'a_matrix_block': 'zero', 'magnetic_declination': 0.2}])
def test_kernel_equals_reference_on_random_steps(frame, variant):
    run_both([FilterSettings(world_frame=frame, **variant)], steps(1, frame, 400))


@pytest.mark.parametrize('frame', FRAMES)
def test_kernel_equals_reference_with_every_feature(frame):
    kf, res = run_both([FilterSettings(world_frame=frame, **FEATURES)], steps(2, frame, 1000))
    # Every feature branch ran (in both, with the same decisions: the reasons agree).
    st = kf.state
    assert st.zero_rate_updates[0] > 0 and st.external_accel_updates[0] > 0
    assert st.skipped_mag_disturbed[0] > 0


def test_kernel_equals_reference_broad_settings():
    # config/broad.yaml: rest detection and zero-rate updates, the world-frame accelerometer
    # low-pass, the learned and gated magnetic reference, the frozen accelerometer bias.
    fs, ns = load_settings([CONFIG_DIR / 'broad.yaml'])
    kf, _ = run_both([fs], steps(4, 'enu', 1000), ns)
    assert kf.state.zero_rate_updates[0] > 0 and kf.state.skipped_mag_disturbed[0] > 0


@pytest.mark.parametrize('variant', [
    dict(integrator='suh3', process_noise='per_step', sign_flip=True,
         learn_magnetic_reference=False, magnetic_field_strength=5e-5, magnetic_dip=1.0),
    dict(use_mag=False, initial_heading_sigma=0.05),
    dict(accel_nis_gate=16.3)])
def test_kernel_equals_reference_other_settings_message_covariances(variant):
    run_both([FilterSettings(world_frame='nwu', **variant)], steps(3, 'nwu', 500, cov=True),
             NodeSettings(use_message_covariance=True))


# ----------------------------------------------------------------- M sets in one run


def _check_sets(events, sets, ns=None, backend='kernel'):
    """Assert the sets run at once equal each set run alone; return the batch's filter."""
    kf = KernelFilter(sets, ns, backend=backend)
    res = kf.run(events, reasons=True, record='imu')
    for k, s in enumerate(sets):
        one = KernelFilter([s], ns, backend=backend)
        r1 = one.run(events, reasons=True, record='imu')
        assert np.array_equal(r1.reasons[:, 0], res.reasons[:, k]), k
        assert np.array_equal(r1.record[:, 0], res.record[:, k], equal_nan=True), k
        assert np.array_equal(one.state.f[0], kf.state.f[k], equal_nan=True), k
        assert np.array_equal(one.state.i[0], kf.state.i[k]), k
    return kf, res


def _bag_events(path, n=None):
    a = bag.load_arrays(path)
    n = len(a.kinds) if n is None else n
    return Events.from_arrays(a.kinds[:n], a.stamps_ns[:n], a.values[:n])


def test_sets_of_a_bag_equal_the_replays_single_filter():
    """auv_waves (NED): a batch of three sets; each equals ``replay.run_inputs``' estimates."""
    path = BAGS_DIR / 'auv_waves'
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    variants = [{}, {'gyro_noise': 3e-3, 'accel_noise': 0.1},
                {'mag_noise': 1e-5, 'gyro_bias_noise': 1e-4, 'initial_heading_sigma': 0.05,
                 'accel_bias_noise': 1e-3, 'initial_attitude_sigma': 0.2}]
    sets = [fs.replaced(**v) for v in variants]
    n = 6000
    events = _bag_events(path, n)
    kf = KernelFilter(sets)
    res = kf.run(events, record='imu', record_mode='q')
    inputs = replay.load_inputs(path)
    inputs = dataclasses.replace(inputs, events=inputs.events[:n])
    for k, s in enumerate(sets):
        single = replay.run_inputs(inputs, s).q
        ok = ~np.isnan(res.record[:, k, 0])
        assert ok.sum() == single.shape[0]
        assert np.abs(res.record[ok, k] - single).max() < 1e-12, variants[k]


def test_sets_of_the_seed_substeps_bag_suh3_nwu():
    fs = FilterSettings(world_frame='nwu', integrator='suh3', process_noise='per_step',
                        sign_flip=True, learn_magnetic_reference=False,
                        magnetic_field_strength=4.7e-5, magnetic_dip=1.05)
    # still, then the x, y and z turns of the seed scenario
    _check_sets(_bag_events(BAGS_DIR / 'seed_substeps', 12000), [
        fs, fs.replaced(gyro_noise=1e-2, magnetic_dip=1.0),
        fs.replaced(accel_noise=0.5, mag_noise=1e-6)])


@pytest.mark.parametrize('backend', BACKENDS)
def test_sets_with_features_take_their_own_branches(backend):
    """Sets with different rest, gate and magnetometer settings: every feature branch."""
    base = FilterSettings(rest_detection=True, adaptive_external_accel=True,
                          initial_heading_sigma=0.1)
    variants = [
        {'accel_nis_gate': 40.0, 'mag_norm_tolerance': 0.1, 'mag_disturbance_timeout': 3.0,
         'accel_lowpass_time_constant': 0.2, 'mag_reference_time_constant': 20.0},
        {'accel_noise': 0.3, 'rest_gyro_threshold': 0.1, 'rest_min_duration': 0.5,
         'mag_dip_tolerance': 0.05, 'external_accel_gamma': 0.5, 'zero_rate_noise': 0.003},
        {'gyro_noise': 3e-3, 'accel_nis_gate': 3.0, 'mag_norm_tolerance': 0.05,
         'rest_filter_time_constant': 1.0, 'initial_heading_sigma': 0.4},
    ]
    n = 1500 if backend == 'kernel' else 600
    ev = steps(5, 'enu', n)
    kf, res = _check_sets(ev, [base.replaced(**v) for v in variants], backend=backend)
    assert np.any(res.reasons != res.reasons[:, :1])  # the sets took different branches
    st = kf.state
    for name in ('zero_rate_updates', 'external_accel_updates', 'skipped_mag_disturbed'):
        assert np.sum(getattr(st, name)) > 0, name
    assert 0 < np.count_nonzero(st.skipped_nis) < len(variants)  # the gate: some sets only


@pytest.mark.parametrize('integrator, block', [('exact', 'skew'), ('suh3', 'skew'),
                                               ('exact', 'zero')])
def test_one_predict_across_the_small_angle_limits_per_set(integrator, block):
    """One predict from the same state, per-set biases across every small-angle limit.

    |y - b_g| dt from 1e-7 to 0.05: the increment's series (half angle < 1e-4) and F's series
    (|w| dt < 0.01) in some sets, the closed forms in the others; the kernel equals the
    reference set by set, and each set equals the same set alone.
    """
    rng = np.random.default_rng(7)
    dt_ns = 10_000_000
    y = np.array([0.3, -0.2, 0.5])
    rates = np.array([1e-5, 0.005, 0.019, 0.021, 0.5, 0.99, 1.01, 3.0, 5.0])
    axes = rng.normal(size=(len(rates), 3))
    w = rates[:, None] * axes / np.linalg.norm(axes, axis=1, keepdims=True)
    a = rng.normal(size=(9, 9))
    p0 = a @ a.T * 1e-3 + np.eye(9) * 1e-4
    s = FilterSettings(integrator=integrator, a_matrix_block=block)
    sets = [s.replaced(gyro_noise=1e-3 * (1 + k)) for k in range(len(rates))]
    first = Events.from_arrays([layout.IMU, layout.IMU], [T0, T0 + dt_ns],
                               [np.r_[y + 0.02, 0.1, 0.2, 9.8], np.r_[y + 0.01, 0.1, 0.2, 9.8]])
    step = Events.from_arrays([layout.IMU], [T0 + 2 * dt_ns], [np.r_[y, 0.1, 0.2, 9.8]],
                              [layout.FLAG_NO_ACCEL])
    states = {}
    for backend in BACKENDS:
        kf = KernelFilter(sets, backend=backend)
        kf.run(first)  # initialise, then a sample for the mean rate and suh3's w_prev
        kf.state.gyro_bias = y - w
        kf.state.P = p0
        start = kf.state.copy()
        kf.run(step)
        states[backend] = kf.state
        for k, sk in enumerate(sets):
            one = KernelFilter([sk], backend=backend)
            one.state.f[0], one.state.i[0] = start.f[k], start.i[k]
            one.run(step)
            assert np.array_equal(one.state.f[0], kf.state.f[k], equal_nan=True), rates[k]
    kr, kk = states['reference'], states['kernel']
    assert np.abs(kr.q - kk.q).max() < 1e-15
    assert np.abs(kr.P - kk.P).max() < 1e-15 * np.abs(p0).max()
    check_states(kr.f, kr.i, kk.f, kk.i, 'one predict')


def test_shared_settings_must_agree():
    for backend in BACKENDS:
        with pytest.raises(ValueError, match='use_mag'):
            KernelFilter([FilterSettings(), FilterSettings(use_mag=False)], backend=backend)
        with pytest.raises(ValueError, match='at least one'):
            KernelFilter([], backend=backend)
