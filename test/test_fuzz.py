"""Fuzz: 10^4 random messages mixing valid and invalid fields and stamps.

Fed to ``EstimatorCore`` (the filter's adapter, as the node and the replay use it) and to the
running node: nothing raises, every published estimate is finite and unit-norm, and every IMU
message is either an estimate or counted under a reason.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from estimator import bag as bagio
from estimator import quaternion as quat
from estimator.core import EstimatorCore
from estimator.settings import FilterSettings, NodeSettings
# The node fixtures (colcon install, loopback domain, own namespace, lock-step harness).
from test_node import context, harness, install, start_node, wait_matched  # noqa: F401

N_MESSAGES = 10_000
SEED = 20240611
G = 9.80665
IMU, MAG = 0, 1
T0 = 1_700_000_000_000_000_000
BATCH = 20  # IMU estimates the node test publishes before it waits for them
# Reasons under which an IMU message gives no estimate.
IMU_REJECTIONS = ('imu_nonfinite', 'imu_implausible', 'imu_no_gyro', 'imu_zero_stamp',
                  'imu_duplicate_stamp', 'imu_out_of_order', 'imu_no_tilt', 'filter_nonfinite')
BAD_VALUES = (math.nan, math.inf, -math.inf, 1e300, -1e12, 0.0, 1e-300)


def _cov(rng):
    """Return 9 covariance values: unknown, not provided, valid, or broken."""
    r = rng.random()
    if r < 0.4:
        return [0.0] * 9
    if r < 0.5:
        return [-1.0] + [0.0] * 8
    if r < 0.8:
        a = rng.normal(size=(3, 3)) * rng.choice([1e-3, 1e-1, 1.0])
        return list((a @ a.T + 1e-6 * np.eye(3)).ravel())
    return list(rng.choice([math.nan, -1.0, 1e308, 2.0, -3.0], 9))


def _vec(rng, good, p_bad):
    v = list(good)
    if rng.random() < p_bad:
        v[int(rng.integers(3))] = BAD_VALUES[int(rng.integers(len(BAD_VALUES)))]
        if rng.random() < 0.2:
            v[int(rng.integers(3))] = BAD_VALUES[int(rng.integers(len(BAD_VALUES)))]
    return v


class _Msg(SimpleNamespace):
    """A duck-typed message (the field names of sensor_msgs; the core and to_rclpy take it)."""


def _header(stamp):
    sec, nanosec = divmod(int(stamp), 1_000_000_000)
    return _Msg(stamp=_Msg(sec=sec, nanosec=nanosec), frame_id='imu')


def _v3(v):
    return _Msg(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _dcm(q):
    """Return C(q) (world to body) of x, y, z, w floats as nested lists (eq. 6.15)."""
    x, y, z, w = q
    return [[w * w + x * x - y * y - z * z, 2 * (x * y + w * z), 2 * (x * z - w * y)],
            [2 * (x * y - w * z), w * w - x * x + y * y - z * z, 2 * (y * z + w * x)],
            [2 * (x * z + w * y), 2 * (y * z - w * x), w * w - x * x - y * y + z * z]]


def _step(q, w, dt):
    """Return ``q (x) [sin(|w|dt/2) w/|w|, cos(|w|dt/2)]``, normalised."""
    x, y, z, s = q
    rate = math.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    k = math.sin(0.5 * rate * dt) / rate
    a, b, c, d = w[0] * k, w[1] * k, w[2] * k, math.cos(0.5 * rate * dt)
    out = (s * a + d * x + y * c - z * b, s * b + d * y + z * a - x * c,
           s * c + d * z + x * b - y * a, s * d - x * a - y * b - z * c)
    n = math.sqrt(sum(v * v for v in out))
    return tuple(v / n for v in out)


def fuzz_messages(n=N_MESSAGES, seed=SEED):
    """Return ``[(kind, message)]``: a tumbling sensor with random corruption."""
    rng = np.random.default_rng(seed)
    q = tuple(quat.from_euler(0.3, -0.2, 1.0))
    m_world = (0.0, 2.2e-5, -4.1e-5)
    u = rng.random((n, 5)).tolist()
    rates = rng.normal(0.0, 1.0, (n, 3)).tolist()
    noise = rng.normal(0.0, 1.0, (n, 3)).tolist()
    t = T0
    last = t
    out = []
    for i in range(n):
        w = rates[i]
        c = _dcm(q)
        r = u[i][0]
        if r < 0.75:
            stamp = t
        elif r < 0.80:
            stamp = last  # duplicate
        elif r < 0.85:
            stamp = last - int(rng.integers(1, 500_000_000))  # older
        elif r < 0.88:
            stamp = 0
        elif r < 0.885:
            stamp = last - int(rng.integers(2, 100)) * 1_000_000_000  # jump back (bag loop)
            t = stamp
        elif r < 0.89:
            stamp = last + int(rng.integers(2, 100)) * 1_000_000_000  # long gap
            t = stamp
        else:
            stamp = t + int(rng.integers(-20_000_000, 20_000_000))
        stamp = max(0, stamp)
        if u[i][1] < 0.75:
            sd = 0.05 if u[i][2] < 0.5 else 3.0
            accel_good = [c[j][2] * G + sd * noise[i][j] for j in range(3)]
            if u[i][3] < 0.03:
                accel_good = [0.2 * v for v in noise[i]]  # free fall
            out.append((IMU, _Msg(
                header=_header(stamp), orientation=_Msg(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=[-1.0] + [0.0] * 8,
                angular_velocity=_v3(_vec(rng, w, 0.1)), angular_velocity_covariance=_cov(rng),
                linear_acceleration=_v3(_vec(rng, accel_good, 0.1)),
                linear_acceleration_covariance=_cov(rng))))
        else:
            field = [sum(c[j][k] * m_world[k] for k in range(3)) + 2e-7 * noise[i][j]
                     for j in range(3)]
            if u[i][3] < 0.05:
                scale = (0.0, 3.0, 1e4)[int(u[i][4] * 3)]  # a magnet, or nothing
                field = [scale * v for v in field]
            out.append((MAG, _Msg(header=_header(stamp), magnetic_field=_v3(
                _vec(rng, field, 0.1)), magnetic_field_covariance=_cov(rng))))
        last = max(last, stamp) if stamp > 0 else last
        t += 10_000_000
        q = _step(q, w, 0.01)
    return out


def fuzz_settings():
    fs = FilterSettings(mag_norm_tolerance=0.3, mag_dip_tolerance=0.2,
                        mag_disturbance_timeout=2.0, accel_nis_gate=50.0,
                        rest_detection=True, adaptive_external_accel=True)
    ns = NodeSettings(use_message_covariance=True, max_accel=150.0, max_gyro_rate=30.0,
                      accel_rejection_threshold=6.0, trace_warn_threshold=10.0)
    return fs, ns


def assert_estimate_ok(q, cov=None):
    x, y, z, w = (float(v) for v in q)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    assert abs(norm - 1.0) <= 1e-12, q  # also False for NaN
    if cov is not None:
        c = np.asarray(cov, dtype=float).reshape(3, 3)
        assert np.isfinite(c).all() and float(np.abs(c - c.T).max()) <= \
            1e-12 * max(1.0, float(np.abs(c).max())), c


def run_core(events, fs, ns, gave=None):
    """Feed the core; return (core, [(stamp, q)]).

    :param gave: a list to append the indices of the events that gave an estimate to.
    """
    core = EstimatorCore(fs, ns)
    out = []
    for i, (kind, msg) in enumerate(events):
        if kind == IMU:
            est = core.on_imu(msg)
            if est is not None:
                assert_estimate_ok(est.orientation, est.orientation_covariance)
                out.append((est.stamp_ns, est.orientation))
                if gave is not None:
                    gave.append(i)
        else:
            assert core.on_mag(msg) is None
        if i % 97 == 0:
            r = core.diagnostic_status(T0 + i * 10_000_000)
            assert r.level in (0, 1, 2)
            core.pop_log()
    return core, out


def test_core_survives_ten_thousand_random_messages():
    events = fuzz_messages()
    fs, ns = fuzz_settings()
    core, ests = run_core(events, fs, ns)
    n_imu = sum(1 for k, _ in events if k == IMU)
    rejected = sum(core.counters.get(r, 0) for r in IMU_REJECTIONS)
    assert len(ests) + rejected == n_imu, core.counters
    # The mix really exercised the hygiene: every kind of stamp and field problem occurred.
    for reason in ('imu_nonfinite', 'imu_implausible', 'imu_no_gyro', 'imu_zero_stamp',
                   'imu_duplicate_stamp', 'imu_out_of_order', 'time_jump_back', 'imu_gap',
                   'mag_nonfinite', 'mag_stale', 'accel_not_provided', 'accel_cov_invalid',
                   'mag_cov_invalid', 'accel_free_fall', 'accel_off_gravity'):
        assert core.counters.get(reason, 0) > 0, (reason, core.counters)
    assert len(ests) > n_imu // 2
    # Estimate stamps never go back except at a counted jump back.
    back = sum(1 for (a, _), (b, _) in zip(ests, ests[1:]) if b <= a)
    assert back <= core.counters['time_jump_back']
    assert_sound(core, ests)


def assert_sound(core, ests):
    """Feed 3 s of a level, still sensor: estimates finite and unit-norm, P SPD."""
    t = max(s for s, _ in ests) + 10_000_000
    for i in range(300):
        est = core.on_imu(bagio.imu_msg(t + i * 10_000_000, 'imu', [0.0, 0.0, 0.0],
                                        [0.0, 0.0, G]))
        assert est is not None
        assert_estimate_ok(est.orientation, est.orientation_covariance)
    p = core.filter.P
    assert np.isfinite(p).all() and float(np.abs(p - p.T).max()) <= 1e-12 * np.abs(p).max()
    assert np.linalg.eigvalsh(p)[0] > 0.0


def test_core_fuzz_with_default_settings_too():
    """Defaults and other integrators: the same, and the filter stays sound afterwards.

    Not asserted: that the tilt converges back. Accelerometer samples with 60-sigma noise
    (the fuzz's "3 m/s^2" samples against accel_noise 0.05) drive the accelerometer bias
    far from its prior (measured: 2.4 m/s^2 against a prior sigma of 0.02), and at rest the
    bias and the tilt cannot be told apart.
    """
    events = fuzz_messages(3000, seed=SEED + 1)
    assert_sound(*run_core(events, FilterSettings(), NodeSettings()))
    fs = FilterSettings(use_mag=False, integrator='suh3', sign_flip=True)
    assert_sound(*run_core(events, fs, NodeSettings(time_jump_threshold=0.0, max_dt=0.015)))


# --- the node -------------------------------------------------------------------------------

@pytest.mark.ros
def test_node_survives_ten_thousand_random_messages(start_node, harness,  # noqa: F811
                                                    tmp_path):
    from estimator.player import to_rclpy
    from test_node import _params_file  # noqa: I100

    events = fuzz_messages()
    fs, ns = fuzz_settings()
    # The offline core tells which IMU messages give an estimate: lock step on those. (Which
    # IMU messages give one does not depend on the magnetometer samples, whose order against
    # the IMU's the node does not guarantee: its magnetometer counters may differ.)
    gave = []
    core, expected = run_core(events, fs, ns, gave)
    gave = set(gave)
    expected_stamps = [t for t, _ in expected]
    extra = {k: v for k, v in fs.as_dict().items()
             if k in ('mag_norm_tolerance', 'mag_dip_tolerance', 'mag_disturbance_timeout',
                      'accel_nis_gate', 'rest_detection', 'adaptive_external_accel')}
    extra.update({k: v for k, v in ns.as_dict().items()
                  if k in ('use_message_covariance', 'max_accel', 'max_gyro_rate',
                           'accel_rejection_threshold', 'trace_warn_threshold')})
    extra['diagnostics_period'] = 0.5
    node = start_node(_params_file(tmp_path / 'p.yaml', 'enu', **extra))
    wait_matched(harness)
    msgs = [(k, to_rclpy(bagio.IMU if k == IMU else bagio.MAG, m)) for k, m in events]
    # Batches of BATCH IMU messages (fewer than the node's queue depth of 50), each waited
    # for until the node has published the estimates the offline core gave for them.
    want = 0
    for i, (kind, msg) in enumerate(msgs):
        if kind == MAG:
            harness.mag_pub.publish(msg)
            continue
        harness.imu_pub.publish(msg)
        want += i in gave
        if want - len(harness.poses) >= BATCH or i == len(msgs) - 1:
            if not harness.spin_until(lambda: len(harness.poses) >= want, 10.0):
                harness.spin_for(1.0)
                values = dict((kv.key, kv.value) for kv in harness.diags[-1][1].values)
                pytest.fail(f'{len(harness.poses)} estimates, {want} expected, by event {i}; '
                            f'node diagnostics: {values}')
    harness.spin_for(1.2)
    assert node.proc.poll() is None, 'the node died'
    poses = harness.poses
    for _, q in poses:
        assert_estimate_ok(q)
    assert len(poses) == len(expected_stamps)
    assert [t for t, _ in poses] == expected_stamps
    for out in harness.imu_out:
        assert np.all(np.isfinite(out.orientation_covariance))
    values = dict((kv.key, kv.value) for kv in harness.diags[-1][1].values)
    for reason in IMU_REJECTIONS:
        assert int(values.get(f'rejected_{reason}', 0)) == core.counters.get(reason, 0), reason
    rc, err = node.stop()
    assert rc == 0 and 'Traceback' not in err, err
    # Rate-limited log lines: at most one per reason per log_throttle_period (5 s).
    assert 'imu_nonfinite:' in err or 'imu_nonfinite:' in node.log_path.read_text()
