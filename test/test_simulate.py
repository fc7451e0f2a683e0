"""Tests of estimator.simulate: reproducibility, truth quality, sensor models, bags, CLI."""

import json
import math

import numpy as np
import pytest

from estimator import bag, metrics, simulate as sim
from estimator import quaternion as qm
from estimator.cli import main as cli_main


@pytest.fixture(scope='module')
def seed_sc():
    return sim.seed_scenario(seed=0)


@pytest.fixture(scope='module')
def auv_sc():
    return sim.auv_scenario(seed=0)


def test_seed_shape_and_constants(seed_sc):
    s = seed_sc
    assert len(s.stamps_ns) == 10_000 and s.stamps_ns.dtype == np.int64
    assert np.all(np.diff(s.stamps_ns) == 20_000_000)
    np.testing.assert_array_equal(s.mag_stamps_ns, s.stamps_ns)
    np.testing.assert_array_equal(s.q_true[0], qm.IDENTITY)
    np.testing.assert_array_equal(s.g, [0.0, 0.0, 9.805185])
    np.testing.assert_allclose(s.m, [23.482e-6, 0.0, -40.850e-6])
    assert s.world_frame == 'nwu' and s.truth_mode == 'substeps'
    np.testing.assert_allclose(np.linalg.norm(s.q_true, axis=1), 1.0, atol=1e-12)


def test_seed_rate_profile():
    t = np.arange(10_000) * 0.02
    w = sim.seed_rate(t)
    mag = np.linalg.norm(w, axis=1)
    still = (t < 50) | ((t >= 70) & (t < 80)) | ((t >= 100) & (t < 110)) | \
        ((t >= 130) & (t < 140)) | (t >= 170)
    assert np.all(mag[still] < 1e-9)
    assert w[t < 75][:, 0].max() == pytest.approx(2.0, abs=1e-3)
    assert np.all(np.abs(w[(t > 50) & (t < 70)][:, 1:]) == 0.0)
    assert w[(t > 80) & (t < 100)][:, 1].max() == pytest.approx(1.0, abs=1e-3)
    assert w[(t > 110) & (t < 130)][:, 2].max() == pytest.approx(1.0, abs=1e-3)
    plateau = (t >= 142) & (t <= 168)
    assert 11.0 < mag[plateau].min() and mag[plateau].max() < 17.0
    # Smooth: no jump larger than what 20 rad/s^2 gives in one step.
    assert np.abs(np.diff(w, axis=0)).max() < 20.0 * 0.02


def test_reproducible_and_seed_dependent():
    a = sim.seed_scenario(seed=5, duration=20.0)
    b = sim.seed_scenario(seed=5, duration=20.0)
    c = sim.seed_scenario(seed=6, duration=20.0)
    for name in ('gyro', 'accel', 'mag', 'q_true', 'stamps_ns'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.gyro, c.gyro)
    np.testing.assert_array_equal(a.q_true, c.q_true)
    x = sim.auv_scenario(seed=2, duration=10.0)
    y = sim.auv_scenario(seed=2, duration=10.0)
    for name in ('gyro', 'accel', 'mag', 'q_true', 'mag_stamps_ns', 'position'):
        np.testing.assert_array_equal(getattr(x, name), getattr(y, name))


def test_substep_truth_close_to_much_finer_integration(seed_sc):
    t = np.arange(10_000) * 0.02
    win = slice(int(139 / 0.02), int(171 / 0.02))  # the fast segment, 11-17 rad/s
    fine = sim.integrate_substeps(sim.seed_rate, t[win], q0=seed_sc.q_true[win][0],
                                  substeps=400)
    err = metrics.angle_errors(seed_sc.q_true[win], fine).total
    assert err.max() < 5e-6  # measured 6.7e-7 rad
    # The default is also a real improvement over few substeps.
    coarse = sim.integrate_substeps(sim.seed_rate, t[win], q0=seed_sc.q_true[win][0],
                                    substeps=1)
    assert metrics.angle_errors(coarse, fine).total.max() > 100 * err.max()


def test_substep_integrator_exact_for_constant_rate():
    w = np.array([0.3, -1.2, 2.0])
    t = np.linspace(0.0, 3.0, 31)
    q = sim.integrate_substeps(lambda tt: np.broadcast_to(w, (len(tt), 3)), t, substeps=3)
    expect = qm.from_axis_angle(w, np.linalg.norm(w) * t)
    np.testing.assert_allclose(metrics.angle_errors(q, expect).total, 0.0, atol=1e-12)


def test_suh3_truth_option_differs(seed_sc):
    s3 = sim.seed_scenario(seed=0, truth='suh3')
    assert s3.truth_mode == 'suh3'
    err = metrics.angle_errors(s3.q_true, seed_sc.q_true).total
    # Same data except truth; during motion the suh3 truth runs about one sample ahead.
    np.testing.assert_array_equal(s3.gyro - s3.omega_true, seed_sc.gyro - seed_sc.omega_true)
    assert err[:2500].max() < 1e-12
    assert err.max() > 0.1
    ahead = metrics.angle_errors(s3.q_true[:-1], seed_sc.q_true[1:]).total
    assert ahead.max() < 0.02
    # Its definition: the filter's integrator step by step on the true rates.
    k = 7000
    np.testing.assert_allclose(
        s3.q_true[k], qm.suh_third_order_step(s3.q_true[k - 1], s3.omega_true[k],
                                              s3.omega_true[k - 1], 0.02), atol=1e-15)


def _world_accel_at_rest(sc):
    """Return the accelerometer rotated into the world, minus linear acceleration and bias."""
    r_bw = np.swapaxes(qm.rotation_matrix(sc.q_true), 1, 2)
    a_world = sim.auv_motion((sc.stamps_ns - sc.stamps_ns[0]) * 1e-9)['a_world'] \
        if sc.name == 'auv' else np.zeros_like(sc.accel)
    return np.einsum('nij,nj->ni', r_bw, sc.accel - sc.accel_bias) - a_world


def test_seed_accelerometer_reads_plus_g_up_at_rest(seed_sc):
    rest = seed_sc.accel[:2500]  # still and level for 50 s, NWU: z is up
    np.testing.assert_allclose(rest.mean(axis=0), [0.0, 0.0, 9.805185], atol=0.005)
    np.testing.assert_allclose(_world_accel_at_rest(seed_sc).mean(axis=0),
                               [0.0, 0.0, 9.805185], atol=0.003)


def test_auv_accelerometer_reads_plus_g_up(auv_sc):
    # NED: up is -z. After removing the motion, every sample reads +9.81 upwards.
    f = _world_accel_at_rest(auv_sc)
    np.testing.assert_allclose(f.mean(axis=0), [0.0, 0.0, -9.81], atol=0.002)
    assert np.std(f - [0.0, 0.0, -9.81], axis=0).max() < 1.1 * sim.AUV_ACCEL_STD
    # The body itself: z down, about level, so body z reads about -9.8 on average.
    assert auv_sc.accel[:, 2].mean() == pytest.approx(-9.81 + sim.AUV_ACCEL_BIAS[2], abs=0.05)


def test_auv_motion_matches_design(auv_sc):
    euler = np.degrees(qm.to_euler(auv_sc.q_true))
    assert 3.0 < np.abs(euler[:, 0]).max() < 10.0  # roll of a few degrees
    assert 1.5 < np.abs(euler[:, 1]).max() < 6.0  # pitch
    yaw = np.unwrap(np.radians(euler[:, 2]))
    assert np.degrees(yaw.max() - yaw.min()) > 60.0  # turns of tens of degrees
    # Body rates agree with the orientation (finite differences at mid-points).
    q = auv_sc.q_true
    d = qm.multiply(qm.inverse(q[:-1]), q[1:])
    w_fd = 2.0 * d[:, :3] / d[:, 3:] / auv_sc.dt
    t_mid = (np.arange(len(q) - 1) + 0.5) * auv_sc.dt
    np.testing.assert_allclose(w_fd, sim.auv_motion(t_mid)['omega'], atol=2e-6)
    # Surge accelerations of 0.2-0.5 m/s^2.
    a_body = np.einsum('nij,nj->ni', qm.rotation_matrix(q),
                       sim.auv_motion(np.arange(len(q)) * auv_sc.dt)['a_world'])
    assert 0.3 < np.abs(a_body[:, 0]).max() < 0.6
    # Magnetometer at 25 Hz on its own stamps.
    assert np.all(np.diff(auv_sc.mag_stamps_ns) == 40_000_000)
    assert (auv_sc.mag_stamps_ns[0] - auv_sc.stamps_ns[0]) == 7_000_000
    assert len(auv_sc.mag_stamps_ns) == 3000


@pytest.mark.parametrize('which', ['seed', 'auv'])
def test_gyro_is_rate_plus_bias_plus_noise(which, seed_sc, auv_sc):
    sc = seed_sc if which == 'seed' else auv_sc
    std = math.sqrt(3.6e-5) if which == 'seed' else sim.AUV_GYRO_STD
    n = sc.gyro - sc.omega_true - sc.gyro_bias
    assert np.abs(n.mean(axis=0)).max() < 4 * std / math.sqrt(len(n))
    np.testing.assert_allclose(n.std(axis=0), std, rtol=0.03)
    assert np.abs(np.corrcoef(n[1:, 0], n[:-1, 0])[0, 1]) < 0.05  # white
    if which == 'seed':
        np.testing.assert_array_equal(sc.gyro_bias[0], [-0.019, 0.013, -0.006])
        assert np.all(sc.gyro_bias == sc.gyro_bias[0])
        accel_n = sc.accel - np.einsum('nij,j->ni', qm.rotation_matrix(sc.q_true), sc.g)
        np.testing.assert_allclose(accel_n.std(axis=0), math.sqrt(2.304e-3), rtol=0.03)


@pytest.mark.parametrize('which', ['seed', 'auv'])
def test_magnetometer_norm_and_direction(which, seed_sc, auv_sc):
    sc = seed_sc if which == 'seed' else auv_sc
    norm = np.linalg.norm(sc.mag, axis=1)
    expect = 4.7117e-5 if which == 'seed' else 48e-6
    assert norm.mean() == pytest.approx(expect, rel=2e-3)
    mag_std = 2e-6 if which == 'seed' else 0.4e-6
    assert norm.std() == pytest.approx(mag_std, rel=0.1)
    if which == 'seed':
        # Rotated into the world with the truth, the field is m.
        r_bw = np.swapaxes(qm.rotation_matrix(sc.q_true), 1, 2)
        m_world = np.einsum('nij,nj->ni', r_bw, sc.mag).mean(axis=0)
        np.testing.assert_allclose(m_world, sc.m, atol=5e-8)
    else:
        # Dip 60 deg: the field's angle below the horizon (NED z down).
        q_mag = sim.auv_motion((sc.mag_stamps_ns - sc.stamps_ns[0]) * 1e-9)['q']
        r_bw = np.swapaxes(qm.rotation_matrix(q_mag), 1, 2)
        m_world = np.einsum('nij,nj->ni', r_bw, sc.mag).mean(axis=0)
        dip = math.degrees(math.atan2(m_world[2], math.hypot(m_world[0], m_world[1])))
        assert dip == pytest.approx(60.0, abs=0.05)


def test_bag_contents_equal_arrays(tmp_path):
    sc = sim.auv_scenario(seed=1, duration=5.0)
    path = tmp_path / 'auv'
    sim.write_scenario_bag(sc, path)
    arr = bag.read_topic_arrays(path, [sim.IMU_TOPIC, sim.MAG_TOPIC, sim.GT_TOPIC])
    imu, mag, gt = arr[sim.IMU_TOPIC], arr[sim.MAG_TOPIC], arr[sim.GT_TOPIC]
    np.testing.assert_array_equal(imu['stamps_ns'], sc.stamps_ns)
    np.testing.assert_array_equal(imu['log_ns'], sc.stamps_ns)
    np.testing.assert_array_equal(imu['gyro'], sc.gyro)
    np.testing.assert_array_equal(imu['accel'], sc.accel)
    np.testing.assert_array_equal(mag['stamps_ns'], sc.mag_stamps_ns)
    np.testing.assert_array_equal(mag['mag'], sc.mag)
    np.testing.assert_array_equal(gt['stamps_ns'], sc.stamps_ns)
    np.testing.assert_array_equal(gt['q'], sc.q_true)
    np.testing.assert_array_equal(gt['position'], sc.position)
    assert imu['frame_id'] == 'imu_link' and gt['frame_id'] == 'world'
    custom = bag.bag_info(path)['custom_data']
    assert custom['scenario.name'] == 'auv' and json.loads(custom['scenario.seed']) == 1
    assert custom['scenario.world_frame'] == 'ned'
    np.testing.assert_allclose(json.loads(custom['scenario.m_world_t']), sc.m)
    msgs = list(bag.iter_messages(path, [sim.IMU_TOPIC]))
    assert msgs[0][2].orientation_covariance[0] == -1.0


def test_cli_writes_the_same_bag(tmp_path):
    out = tmp_path / 'seed'
    assert cli_main(['simulate', 'seed', '--output', str(out), '--seed', '3',
                     '--truth', 'suh3', '--duration', '4']) == 0
    sc = sim.seed_scenario(seed=3, truth='suh3', duration=4.0)
    arr = bag.read_topic_arrays(out, [sim.IMU_TOPIC, sim.GT_TOPIC])
    np.testing.assert_array_equal(arr[sim.IMU_TOPIC]['gyro'], sc.gyro)
    np.testing.assert_array_equal(arr[sim.GT_TOPIC]['q'], sc.q_true)
    assert bag.bag_info(out)['custom_data']['scenario.truth_mode'] == 'suh3'
    # Refuses to overwrite; --truth is for the seed scenario only.
    assert cli_main(['simulate', 'seed', '--output', str(out), '--duration', '1']) == 2
    assert cli_main(['simulate', 'auv', '--output', str(tmp_path / 'a'), '--truth',
                     'suh3']) == 2
    assert not (tmp_path / 'a').exists()


def test_cli_substeps_storage_and_overwrite(tmp_path):
    """Check ``--substeps`` and ``--storage`` reach the bag, and ``--overwrite`` replaces it."""
    import yaml

    out = tmp_path / 'seed'
    # 55 s: the seed scenario is still for 50 s; the first rotation makes the truths differ.
    assert cli_main(['simulate', 'seed', '--output', str(out), '--duration', '55',
                     '--substeps', '2', '--storage', 'sqlite3']) == 0
    meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == 'sqlite3'
    assert [f.suffix for f in out.iterdir() if f.name != 'metadata.yaml'] == ['.db3']
    gt = bag.read_topic_arrays(out, [sim.GT_TOPIC])[sim.GT_TOPIC]['q']
    two = sim.seed_scenario(seed=0, substeps=2, duration=55.0).q_true
    default = sim.seed_scenario(seed=0, duration=55.0).q_true
    np.testing.assert_array_equal(gt, two)
    assert np.abs(gt - default).max() > 1e-7  # the option changed the truth
    params = json.loads(bag.bag_info(out)['custom_data']['scenario.params'])
    assert params['substeps'] == 2
    # --overwrite: another bag under the same name (mcap, seed 1, 2 s).
    assert cli_main(['simulate', 'seed', '--output', str(out), '--duration', '2',
                     '--seed', '1', '--overwrite']) == 0
    assert bag.bag_info(out)['topics'][sim.IMU_TOPIC][1] == 100
    assert [f.suffix for f in out.iterdir() if f.name != 'metadata.yaml'] == ['.mcap']
    gyro = bag.read_topic_arrays(out, [sim.IMU_TOPIC])[sim.IMU_TOPIC]['gyro']
    np.testing.assert_array_equal(gyro, sim.seed_scenario(seed=1, duration=2.0).gyro)
    assert not [p for p in tmp_path.iterdir() if p.name != 'seed']  # no partial folder left


def test_bad_arguments():
    with pytest.raises(ValueError, match='truth'):
        sim.seed_scenario(truth='rk4')
    with pytest.raises(ValueError, match='substeps'):
        sim.integrate_substeps(sim.seed_rate, [0.0, 1.0], substeps=0)
    with pytest.raises(ValueError, match='duration'):
        sim.auv_scenario(duration=0.1)


@pytest.mark.parametrize('name, make', [
    ('seed_reference', lambda: sim.seed_scenario(seed=0, truth='suh3')),
    ('seed_substeps', lambda: sim.seed_scenario(seed=0)),
    ('auv_waves', lambda: sim.auv_scenario(seed=0)),
])
def test_bundled_bags_are_what_bags_readme_says(name, make):
    from conftest import BAGS_DIR
    path = BAGS_DIR / name
    mcap_file = path / f'{name}.mcap'
    assert mcap_file.stat().st_size < 3_000_000
    sc = make()
    arr = bag.read_topic_arrays(path, [sim.IMU_TOPIC, sim.MAG_TOPIC, sim.GT_TOPIC])
    # Equal to round-off, not bit for bit: numpy's sin/cos/exp take CPU-specific SIMD paths,
    # so the same seed regenerates the bags with last-bit differences on another CPU.
    for got, want in ((arr[sim.IMU_TOPIC]['gyro'], sc.gyro),
                      (arr[sim.IMU_TOPIC]['accel'], sc.accel),
                      (arr[sim.MAG_TOPIC]['mag'], sc.mag), (arr[sim.GT_TOPIC]['q'], sc.q_true)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    custom = bag.bag_info(path)['custom_data']
    assert custom == sim.scenario_custom_data(sc)
