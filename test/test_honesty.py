"""Covariance honesty: the NEES of the attitude error against the published covariance.

``metrics.nees_sums`` / ``nees_summary`` on errors drawn from known covariances; the package
defaults on simulated data whose noise and biases are those the defaults model (a Monte-Carlo
ensemble through the kernel); ``estimator replay`` and ``estimator evaluate`` report it.
"""

import contextlib
import io
import json
import math

import numpy as np
import pytest

from estimator import metrics
from estimator import quaternion as qm
from estimator import replay
from estimator import simulate
from estimator.cli import main
from estimator.filter import layout
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings


def _cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _random_covariances(rng, n, scale=1e-4):
    a = rng.normal(size=(n, 3, 3)) * math.sqrt(scale)
    return a @ a.transpose(0, 2, 1) + scale * 0.1 * np.eye(3)


def test_nees_of_errors_drawn_from_the_covariance_is_consistent():
    rng = np.random.default_rng(4)
    n = 20000
    cov = _random_covariances(rng, n)
    err = np.einsum('nij,nj->ni', np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
    s = metrics.nees_summary(metrics.nees_sums(err, cov))
    for name, dof in (('attitude', 3), ('inclination', 2), ('heading', 1)):
        assert s[name]['samples'] == n and s[name]['dof'] == dof
        assert s[name]['mean_nees'] == pytest.approx(dof, rel=0.03)
        assert s[name]['inside_band'] == pytest.approx(0.95, abs=0.01)
        assert s[name]['trace_ratio'] == pytest.approx(1.0, rel=0.05)
    # A covariance 4x too large: NEES and trace ratio a quarter, 17 % below the band.
    big = metrics.nees_summary(metrics.nees_sums(err, 4.0 * cov))['attitude']
    assert big['mean_nees'] == pytest.approx(0.75, rel=0.03)
    assert big['trace_ratio'] == pytest.approx(0.25, rel=0.05)
    assert big['inside_band'] == pytest.approx(0.834, abs=0.01)  # P(chi2(3) >= 0.863)


def test_nees_counts_singular_and_non_finite_covariances_as_outside():
    err = np.array([[1e-3, 0.0, 0.0], [1e-3, 1e-3, 0.0], [0.0, 0.0, 1e-3]])
    cov = np.array([np.eye(3) * 1e-6, np.zeros((3, 3)), np.full((3, 3), np.nan)])
    s = metrics.nees_sums(err, cov)
    assert s['attitude']['bad'] == 2 and s['attitude']['n'] == 3
    assert s['attitude']['nees'] == pytest.approx(1.0)
    summ = metrics.nees_summary(s)
    assert summ['attitude']['mean_nees'] == pytest.approx(1.0)
    assert summ['attitude']['inside_band'] == pytest.approx(1.0 / 3.0)
    empty = metrics.nees_summary({})
    assert empty['heading'] == {'dof': 1, 'samples': 0, 'mean_nees': None, 'inside_band': None,
                                'trace_ratio': None}
    with pytest.raises(ValueError, match='equally long'):
        metrics.nees_sums(err, cov[:2])


def test_rotation_error_is_the_world_frame_rotation_vector_and_sign_invariant():
    q_true = qm.from_euler(np.array([0.3]), np.array([-0.2]), np.array([1.0]))
    turn = np.array([[0.0, 0.0, math.sin(0.01), math.cos(0.01)]])  # 0.02 rad about world z
    q_est = qm.multiply(turn, q_true)
    err = metrics.rotation_error_world(q_est, q_true)
    np.testing.assert_allclose(err, [[0.0, 0.0, 0.02]], atol=1e-12)
    np.testing.assert_allclose(metrics.rotation_error_world(-q_est, q_true), err, atol=1e-12)


# The Monte-Carlo check: the seed scenario's rotations (no external acceleration), each run
# with sensors as the package defaults model them: gyro and accelerometer biases drawn from
# the initial sigmas plus their random walks, white noise of the configured densities/stds.
MC_RUNS = 60
MC_DURATION_S = 100.0


def _model_draw(sc, fs, rng):
    """Return gyro, accel, mag (N, 3) of ``sc``'s truth with the noise ``fs`` models."""
    n, dt = len(sc.stamps_ns), sc.dt
    c = qm.rotation_matrix(sc.q_true)
    bg = rng.normal(0.0, fs.initial_gyro_bias_sigma, 3) + np.cumsum(
        rng.normal(0.0, fs.gyro_bias_noise * math.sqrt(dt), (n, 3)), axis=0)
    ba = rng.normal(0.0, fs.initial_accel_bias_sigma, 3) + np.cumsum(
        rng.normal(0.0, fs.accel_bias_noise * math.sqrt(dt), (n, 3)), axis=0)
    gyro = sc.omega_true + bg + rng.normal(0.0, fs.gyro_noise / math.sqrt(dt), (n, 3))
    accel = c @ (sc.g * fs.gravity / np.linalg.norm(sc.g)) + ba + \
        rng.normal(0.0, fs.accel_noise, (n, 3))
    mag = c @ sc.m + rng.normal(0.0, fs.mag_noise, (n, 3))
    return gyro, accel, mag


def test_defaults_are_consistent_on_data_with_the_noise_they_model():
    """Mean NEES within 10 % of 3 and >= 93 % in the 95 % band after the warm-up (defaults).

    One recording cannot show it: a constant bias is one draw per run (the seed scenario's
    zero accelerometer bias makes the covariance look 2x too large, its tilt part 3x), so
    the check pools an ensemble whose biases are drawn from the defaults' priors.
    """
    sc = simulate.seed_scenario(seed=0, duration=MC_DURATION_S)
    fs = FilterSettings(world_frame='nwu')
    n = len(sc.stamps_ns)
    kinds = np.tile(np.array([layout.IMU, layout.MAG], dtype=np.int8), n)
    stamps = np.repeat(sc.stamps_ns, 2)
    warm = (sc.stamps_ns - sc.stamps_ns[0]) * 1e-9 >= replay.NEES_WARMUP_S
    rng = np.random.default_rng(17)
    total = {}
    for _ in range(MC_RUNS):
        gyro, accel, mag = _model_draw(sc, fs, rng)
        values = np.zeros((2 * n, 6))
        values[0::2, 0:3], values[0::2, 3:6], values[1::2, 0:3] = gyro, accel, mag
        rec = KernelFilter(fs).run(Events.from_arrays(kinds, stamps, values),
                                   record='imu').record[:, 0]
        q = rec[warm, layout.RECORD.slice('q')]
        cov = rec[warm, layout.RECORD.slice('orientation_covariance')].reshape(-1, 3, 3)
        metrics.add_nees_sums(total, metrics.nees_sums(
            metrics.rotation_error_world(q, sc.q_true[warm]), cov))
    s = metrics.nees_summary(total)
    att = s['attitude']
    assert att['mean_nees'] == pytest.approx(3.0, rel=0.1), s
    assert att['inside_band'] >= 0.93, s
    assert 0.8 <= att['trace_ratio'] <= 1.25, s
    for name in ('inclination', 'heading'):
        assert s[name]['mean_nees'] == pytest.approx(s[name]['dof'], rel=0.15), s
        assert s[name]['inside_band'] >= 0.92, s


@pytest.fixture(scope='module')
def seed_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('honesty') / 'seed'
    simulate.write_scenario_bag(simulate.seed_scenario(seed=3, duration=45.0), path)
    return path


def test_replay_reports_the_nees_in_text_and_json(seed_bag):
    code, out, err = _cli(['replay', seed_bag, '--json'])
    assert code == 0, err
    assert 'covariance honesty after 30 s' in out
    for part in ('attitude', 'inclination', 'heading'):
        assert f'  {part}: mean NEES ' in out
    nees = json.loads(out.strip().splitlines()[-1])['metrics']['nees']
    assert nees['attitude']['samples'] == 750  # 45 s at 50 Hz after 30 s
    assert 0.0 < nees['attitude']['mean_nees'] < 100.0
    assert 0.0 < nees['heading']['trace_ratio'] < 100.0


def test_evaluate_reports_the_nees_columns(seed_bag):
    code, out, err = _cli(['evaluate', seed_bag])
    assert code == 0, err
    header = out.splitlines()[0].split()
    for col in ('B-incl', 'NEES', 'in95', 'trace'):
        assert col in header
    code, out, err = _cli(['evaluate', seed_bag, '--json'])
    row = json.loads(out)['bags'][0]
    assert row['nees_inside'] == row['nees']['attitude']['inside_band']
    assert row['nees_mean'] == pytest.approx(row['nees']['attitude']['mean_nees'])
