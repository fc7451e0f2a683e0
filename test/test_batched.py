"""The batched filter reproduces AttitudeEKF (driven by EstimatorCore) set by set to 1e-12."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import BAGS_DIR, CONFIG_DIR
from estimator import batched, replay
from estimator import quaternion as qm
from estimator.core import EstimatorCore
from estimator.ekf import AttitudeEKF
from estimator.params import load_settings
from estimator.settings import FilterSettings


# The batched filter (estimator.batched) has the NIS gate but neither its timeout nor the
# external-acceleration gain (issue 17): the comparisons with the kernel run without them.
WITHOUT_NEW = {'accel_gate_timeout': 0.0, 'accel_external_gain': 0.0}


def _single(inputs, settings):
    return replay.run_inputs(inputs, settings).q


def _check_bag(bag, base, variants, n_events=None):
    inputs = replay.load_inputs(bag)
    arrays = batched.load_arrays(bag)
    if n_events is not None:
        inputs = dataclasses.replace(inputs, events=inputs.events[:n_events])
        arrays = batched.BagArrays(arrays.kinds[:n_events], arrays.stamps_ns[:n_events],
                                   arrays.values[:n_events])
    sets = [base.replaced(**{**WITHOUT_NEW, **v}) for v in variants]
    q = batched.run_arrays(arrays, sets)
    for k, s in enumerate(sets):
        ref = _single(inputs, s)
        assert q.shape[0] == ref.shape[0]
        assert np.abs(q[:, :, k] - ref).max() < 1e-12, variants[k]


def test_auv_waves_ned_matches_single_filter():
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    _check_bag(BAGS_DIR / 'auv_waves', fs, [
        {}, {'gyro_noise': 3e-3, 'accel_noise': 0.1},
        {'mag_noise': 1e-5, 'gyro_bias_noise': 1e-4, 'initial_heading_sigma': 0.05,
         'accel_bias_noise': 1e-3, 'initial_attitude_sigma': 0.2}])


def test_seed_substeps_nwu_matches_single_filter():
    fs = FilterSettings(world_frame='nwu', integrator='suh3', process_noise='per_step',
                        sign_flip=True, learn_magnetic_reference=False,
                        magnetic_field_strength=4.7e-5, magnetic_dip=1.05)
    # 120 s: still, then the x, y and z turns of the seed scenario.
    _check_bag(BAGS_DIR / 'seed_substeps', fs, [
        {}, {'gyro_noise': 1e-2, 'magnetic_dip': 1.0}, {'accel_noise': 0.5, 'mag_noise': 1e-6}],
        n_events=12000)


# --- synthetic case for the robustness features --------------------------------------------

def _msg(t_ns, **fields):
    stamp = SimpleNamespace(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
    vec = {k: SimpleNamespace(x=v[0], y=v[1], z=v[2]) for k, v in fields.items()}
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id='imu'),
                           angular_velocity_covariance=np.zeros(9),
                           linear_acceleration_covariance=np.zeros(9), **vec)


def _synthetic(seed=3, fast=False):
    """Return events of 40 s at 100 Hz (mag 25 Hz, ENU) with rest, shocks and a magnet.

    With ``fast`` a turn of up to 2.5 rad/s follows the slow motion (22 s to 26 s), so that
    ``|w| dt`` crosses the small-angle limit of ``F``'s series.
    """
    rng = np.random.default_rng(seed)
    dt, n = 0.01, 4000
    t = np.arange(n) * dt
    w = np.zeros((n, 3))
    move = (t > 6.0) & (t < 22.0)
    w[move, 0] = 0.8 * np.sin(0.9 * t[move])
    w[move, 2] = 0.6 * np.sin(0.5 * t[move] + 1.0)
    if fast:
        turn = (t >= 22.0) & (t < 26.0)
        w[turn, 1] = 2.5 * np.sin(0.25 * np.pi * (t[turn] - 22.0))
    q = np.empty((n, 4))
    q[0] = qm.from_euler(0.1, -0.2, 0.3)
    for k in range(1, n):
        q[k] = qm.normalize(qm.multiply(q[k - 1], qm.exp_increment(w[k], dt)))
    g = np.array([0.0, 0.0, 9.81])
    m = 4.5e-5 * np.array([0.0, np.cos(1.1), -np.sin(1.1)])
    c = qm.rotation_matrix(q)
    accel = c @ g + rng.normal(0.0, 0.05, (n, 3))
    shocks = (t > 10.0) & (t < 11.0)
    accel[shocks] += rng.normal(0.0, 4.0, (int(shocks.sum()), 3))
    accel[50::97] += 3.0  # spikes for the NIS gate (not on the initialising sample)
    gyro = w + np.array([0.01, -0.02, 0.005]) + rng.normal(0.0, 0.003, (n, 3))
    mag = c @ m + rng.normal(0.0, 3e-7, (n, 3))
    magnet = (t > 14.0) & (t < 27.0)
    mag[magnet] *= 1.4
    t0 = 1_700_000_000 * 1_000_000_000
    events = []
    for k in range(n):
        ts = t0 + k * 10_000_000
        events.append((ts, 0, _msg(ts, angular_velocity=gyro[k], linear_acceleration=accel[k])))
        if k % 4 == 0:
            events.append((ts, 1, _msg(ts, magnetic_field=mag[k])))
    return events


def _arrays(events):
    n = len(events)
    arrays = batched.BagArrays(np.array([e[1] for e in events], dtype=np.int8),
                               np.array([e[0] for e in events], dtype=np.int64), np.zeros((n, 6)))
    for i, (_, kind, msg) in enumerate(events):
        if kind == 0:
            a, b = msg.angular_velocity, msg.linear_acceleration
            arrays.values[i] = (a.x, a.y, a.z, b.x, b.y, b.z)
        else:
            f = msg.magnetic_field
            arrays.values[i, 0:3] = (f.x, f.y, f.z)
    return arrays


def _check_events(events, sets, labels):
    """Assert the batched estimates equal EstimatorCore's per set; return the branch counts."""
    sets = [s.replaced(**WITHOUT_NEW) for s in sets]
    q = batched.run_arrays(_arrays(events), sets)
    hits = {'zero_rate': [], 'gate': [], 'external': [], 'disturbed': [], 'renewed': []}
    for k, s in enumerate(sets):
        core = EstimatorCore(s)
        ref = []
        for _, kind, msg in events:
            if kind == 0:
                est = core.on_imu(msg)
                ref.append(est.orientation)
            else:
                core.on_mag(msg)
        f = core.filter
        hits['zero_rate'].append(f.zero_rate_updates)
        hits['gate'].append(f.skipped_updates['accel_nis_gate'])
        hits['external'].append(f.external_accel_updates)
        hits['disturbed'].append(f.skipped_updates['mag_disturbed'])
        hits['renewed'].append(f.mag_reference_renewals)
        assert np.abs(q[:, :, k] - np.array(ref)).max() < 1e-12, labels[k]
    return hits


def test_features_match_single_filter_in_every_branch():
    events = _synthetic()
    base = FilterSettings(rest_detection=True, adaptive_external_accel=True,
                          learn_magnetic_reference=True, initial_heading_sigma=0.1)
    variants = [
        {'accel_nis_gate': 40.0, 'mag_norm_tolerance': 0.1, 'mag_disturbance_timeout': 3.0,
         'accel_lowpass_time_constant': 0.2, 'mag_reference_time_constant': 20.0},
        {'accel_noise': 0.3, 'rest_gyro_threshold': 0.1, 'rest_min_duration': 0.5,
         'mag_dip_tolerance': 0.05, 'external_accel_gamma': 0.5, 'zero_rate_noise': 0.003},
        {'gyro_noise': 3e-3, 'accel_nis_gate': 20.0, 'mag_norm_tolerance': 0.05,
         'rest_filter_time_constant': 1.0, 'initial_heading_sigma': 0.4},
    ]
    sets = [base.replaced(**v) for v in variants]
    # Different rest settings: the rest detector runs per set (masked zero-rate updates).
    assert not batched.BatchedEKF(sets)._rest_shared
    hits = _check_events(events, sets, variants)
    assert all(sum(v) > 0 for v in hits.values()), hits


@pytest.mark.parametrize('learn', [True, False])
def test_tuner_sets_match_single_filter_on_the_shared_fast_paths(learn):
    """Sets that differ only in the noises (as the tuner's): one rest detector for all sets.

    Every feature is on with the same settings in all sets, so the low-pass, the gate and the
    magnetometer's gating run unmasked unless the sets' own state makes them differ (the gate
    rejects in some sets only, the magnet is detected at different samples); the fast turn
    takes ``F`` past its series. With a fixed reference (``learn`` False) the magnetometer
    model is a constant map until the first renewal.
    """
    events = _synthetic(seed=5, fast=True)
    base = FilterSettings(rest_detection=True, accel_lowpass_time_constant=0.3,
                          accel_nis_gate=30.0, mag_norm_tolerance=0.1, mag_dip_tolerance=0.1,
                          mag_disturbance_timeout=2.0, learn_magnetic_reference=learn,
                          mag_reference_time_constant=20.0 if learn else 0.0,
                          magnetic_field_strength=4.5e-5, magnetic_dip=1.1,
                          initial_heading_sigma=0.1, gyro_step_rate='latest',
                          rest_min_duration=0.5)
    variants = [
        {},
        {'gyro_noise': 3e-3, 'accel_noise': 0.2, 'zero_rate_noise': 0.003},
        {'gyro_noise': 3e-4, 'gyro_bias_noise': 1e-4, 'mag_noise': 1e-6, 'accel_noise': 0.02},
        {'accel_bias_noise': 1e-3, 'mag_noise': 1e-5, 'accel_noise': 0.5},
    ]
    sets = [base.replaced(**v) for v in variants]
    ekf = batched.BatchedEKF(sets)
    assert ekf._rest_shared and ekf._lp_n == len(sets) and ekf._mag_fixed is not learn
    hits = _check_events(events, sets, variants)
    assert min(hits['zero_rate']) > 0 and min(hits['disturbed']) > 0, hits
    assert sum(hits['renewed']) > 0, hits
    assert 0 < sum(g > 0 for g in hits['gate']) < len(sets), hits  # the gate is masked


@pytest.mark.parametrize('integrator, block', [('exact', 'skew'), ('suh3', 'skew'),
                                               ('exact', 'zero')])
def test_predict_per_set_branches_match_single_filter(integrator, block):
    """One predict from the same state, with per-set biases across every small-angle limit."""
    rng = np.random.default_rng(7)
    dt = 0.01
    y = np.array([0.3, -0.2, 0.5])
    # |y - b_g| dt from 1e-7 to 0.05: the exact step's series (half angle < 1e-4) and F's
    # series (|w| dt < 0.01) in some sets, the closed forms in the others.
    rates = np.array([1e-5, 0.005, 0.019, 0.021, 0.5, 0.99, 1.01, 3.0, 5.0])
    axes = rng.normal(size=(len(rates), 3))
    w = rates[:, None] * axes / np.linalg.norm(axes, axis=1, keepdims=True)
    a = rng.normal(size=(9, 9))
    p0 = a @ a.T * 1e-3 + np.eye(9) * 1e-4
    s = FilterSettings(integrator=integrator, a_matrix_block=block)
    sets = [s.replaced(gyro_noise=1e-3 * (1 + k)) for k in range(len(rates))]
    ekf = batched.BatchedEKF(sets)
    ekf.initialize([0.1, 0.2, 9.8])
    ekf.predict(y + 0.01, dt)  # a previous sample (the mean rate, suh3's w_prev)
    ekf._b[0:3] = (y - w).T
    ekf._P[...] = p0[:, :, None]
    ekf.predict(y, dt)
    for k, sk in enumerate(sets):
        single = AttitudeEKF(sk)
        single.initialize([0.1, 0.2, 9.8])
        single.predict(y + 0.01, dt)
        single._bg = y - w[k]
        single._P = p0.copy()
        single.predict(y, dt)
        assert np.abs(ekf.q[k] - single.q).max() < 1e-15, rates[k]
        assert np.abs(ekf.P[k] - single.P).max() < 1e-15 * np.abs(p0).max(), rates[k]


def test_shared_settings_must_agree():
    with pytest.raises(ValueError, match='use_mag'):
        batched.BatchedEKF([FilterSettings(), FilterSettings(use_mag=False)])
    with pytest.raises(ValueError, match='empty'):
        batched.BatchedEKF([])
