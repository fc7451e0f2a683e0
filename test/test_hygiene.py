"""Bad input and time hygiene (README "Robustness"): the core, the replay and the node.

Every case is provoked in ``EstimatorCore`` (the filter's one adapter), in a replay of a bag
written with the bad content and in the running node; each must be counted under its reason,
and the filter must never be poisoned: the next good samples give finite, unit-norm estimates
(for a plain rejection: exactly the estimates of the run without the bad message).
"""

import contextlib
import errno
import hashlib
import io
import json
import math
import os
from pathlib import Path
import resource
import signal
import subprocess
import sys

from conftest import BROAD_DIR
import numpy as np
import pytest
from reference_steps import ReferenceSteps

from estimator import bag as bagio
from estimator import quaternion as quat
from estimator.cli import main as cli_main
from estimator.core import ERROR, EstimatorCore, message_covariance, OK, REASON_LEVELS, WARN
from estimator.replay import replay_bag
from estimator.settings import FilterSettings, NodeSettings
# The node fixtures (colcon install, loopback domain, own namespace, lock-step harness).
from test_node import context, harness, install, start_node, wait_matched  # noqa: F401

G = 9.80665
DT_NS = 10_000_000  # 100 Hz
T0 = 1_700_000_000_000_000_000
MAG_WORLD = np.array([0.0, 2.0e-5, -4.0e-5])  # ENU, T
IMU, MAG = 0, 1


def scenario(n=400, seed=3, t0=T0, mag_every=4):
    """Return ``[(kind, msg)]``: a tumbling body at 100 Hz, magnetometer every 4th sample."""
    rng = np.random.default_rng(seed)
    q = quat.from_euler(0.1, -0.2, 0.5)
    out = []
    for i in range(n):
        t = t0 + i * DT_NS
        w = np.array([0.3 * math.sin(0.01 * i), -0.2, 0.4 * math.cos(0.013 * i)])
        c = quat.rotation_matrix(q)
        if i % mag_every == 0:
            out.append((MAG, bagio.mag_msg(t, 'imu', c @ MAG_WORLD + rng.normal(0, 2e-7, 3))))
        out.append((IMU, bagio.imu_msg(t, 'imu', w + rng.normal(0, 1e-3, 3) + [0.01, 0, 0],
                                       c @ [0.0, 0.0, G] + rng.normal(0, 0.02, 3))))
        half = 0.5 * np.linalg.norm(w) * DT_NS * 1e-9
        step = np.r_[np.sin(half) * w / np.linalg.norm(w), np.cos(half)]
        q = quat.normalize(quat.multiply(q, step))
    return out


def run(core, events):
    """Feed ``events``; return ``[(stamp, q)]`` of the estimates."""
    out = []
    for kind, msg in events:
        if kind == IMU:
            est = core.on_imu(msg)
            if est is not None:
                out.append((est.stamp_ns, est.orientation))
        else:
            core.on_mag(msg)
    return out


def assert_healthy(estimates):
    assert estimates
    for t, q in estimates:
        assert np.all(np.isfinite(q)), t
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12, t


def imu(t, gyro=(0.0, 0.0, 0.1), accel=(0.0, 0.0, G), **kw):
    return bagio.imu_msg(t, 'imu', list(gyro), list(accel), **kw)


def mag(t, m=MAG_WORLD, **kw):
    return bagio.mag_msg(t, 'imu', list(m), **kw)


# --- rejections: counted, and the run goes on exactly as without the message ---------------

K = 120  # the bad message goes in after this many events; t_last = stamp of the IMU before


def _last_imu_stamp(events):
    return [stamp(m) for k, m in events if k == IMU][-1]


def stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


REJECTIONS = {
    'gyro_nan': (lambda t: (IMU, imu(t + 3, gyro=(math.nan, 0, 0))), 'imu_nonfinite'),
    'accel_inf_one_component': (lambda t: (IMU, imu(t + 3, accel=(0, -math.inf, G))),
                                'imu_nonfinite'),
    'gyro_implausible': (lambda t: (IMU, imu(t + 3, gyro=(1e300, 0, 0))), 'imu_implausible'),
    'accel_implausible': (lambda t: (IMU, imu(t + 3, accel=(0, 0, -1e6))), 'imu_implausible'),
    'no_gyro': (lambda t: (IMU, imu(t + 3, gyro_cov=[-1.0] + [0.0] * 8)), 'imu_no_gyro'),
    'imu_zero_stamp': (lambda t: (IMU, imu(0)), 'imu_zero_stamp'),
    'imu_duplicate': (lambda t: (IMU, imu(t, gyro=(1.0, 2.0, 3.0))), 'imu_duplicate_stamp'),
    'imu_out_of_order': (lambda t: (IMU, imu(t - 5 * DT_NS)), 'imu_out_of_order'),
    'mag_nan': (lambda t: (MAG, mag(t + 3, (0, math.nan, 0))), 'mag_nonfinite'),
    'mag_implausible': (lambda t: (MAG, mag(t + 3, (0, 0, 5.0))), 'mag_implausible'),
    'mag_zero_stamp': (lambda t: (MAG, mag(0)), 'mag_zero_stamp'),
    'mag_stale': (lambda t: (MAG, mag(t - 20 * DT_NS, (1e-5, 0, 0))), 'mag_stale'),
}


@pytest.mark.parametrize('case', sorted(REJECTIONS))
def test_a_rejected_message_is_counted_and_changes_nothing(case):
    make, reason = REJECTIONS[case]
    good = scenario()
    clean = run(EstimatorCore(), good)
    bad = make(_last_imu_stamp(good[:K]))
    core = EstimatorCore()
    got = run(core, good[:K] + [bad] * 3 + good[K:])
    assert core.counters == {reason: 3}
    assert len(got) == len(clean)
    for (ta, qa), (tb, qb) in zip(got, clean):
        assert ta == tb
        np.testing.assert_array_equal(qa, qb)
    assert_healthy(got)
    assert REASON_LEVELS[reason] == WARN


def test_rejections_before_initialisation_do_not_initialise():
    core = EstimatorCore()
    for bad in (imu(T0, gyro=(math.nan, 0, 0)), imu(0), imu(T0, gyro=(1e9, 0, 0)),
                imu(T0, gyro_cov=[-1.0] + [0.0] * 8), imu(T0, accel_cov=[-1.0] + [0.0] * 8)):
        assert core.on_imu(bad) is None
    assert not core.filter.initialized
    assert core.counters == {'imu_nonfinite': 1, 'imu_zero_stamp': 1, 'imu_implausible': 1,
                             'imu_no_gyro': 1, 'imu_no_tilt': 1}
    assert core.on_imu(imu(T0)) is not None


# --- skipped accelerometer updates: the prediction continues --------------------------------

def _by_hand(fs, steps):
    """Run the reference's filter steps on ``[(gyro, accel, do_update)]`` at 100 Hz; return q."""
    ekf = ReferenceSteps(fs)
    for i, (g, a, upd) in enumerate(steps):
        if i == 0:
            ekf.initialize(np.array(a))
            continue
        ekf.predict(np.array(g), DT_NS * 1e-9)
        if upd:
            ekf.update_accel(np.array(a))
    return ekf.q


@pytest.mark.parametrize('case', ['free_fall', 'off_gravity', 'accel_saturated',
                                  'gyro_saturated', 'accel_not_provided'])
def test_accelerometer_update_skipped_prediction_continues(case):
    # The NIS gate off: after 5 steps of 8 rad/s the level accelerometer disagrees (the gate's
    # case, test_accel_model); here the input rules are counted.
    fs = FilterSettings(use_mag=False, accel_nis_gate=0.0)
    ns = NodeSettings(max_accel=40.0, max_gyro_rate=8.0, accel_rejection_threshold=4.0)
    gyro, accel, kw = [0.5, -0.2, 0.3], [0.0, 0.0, G], {}
    if case == 'free_fall':
        accel, reason = [0.1, 0.2, -0.3], 'accel_free_fall'
    elif case == 'off_gravity':
        accel, reason = [0.0, 8.0, G + 2.0], 'accel_off_gravity'
    elif case == 'accel_saturated':
        accel, reason = [40.0, 0.0, G], 'accel_saturated'
    elif case == 'gyro_saturated':
        gyro, reason = [8.0, 0.0, 0.0], 'gyro_saturated'
    else:
        kw, reason = {'accel_cov': [-1.0] + [0.0] * 8}, 'accel_not_provided'
    core = EstimatorCore(fs, ns)
    steps = [([0.0, 0.0, 0.1], [0.3, 0.0, G], True)] * 20 + [(gyro, accel, False)] * 5 + \
        [([0.0, 0.0, 0.1], [0.3, 0.0, G], True)] * 20
    ests = []
    for i, (g, a, upd) in enumerate(steps):
        extra = kw if not upd else {}
        ests.append(core.on_imu(imu(T0 + i * DT_NS, g, a, **extra)))
    assert all(e is not None for e in ests)
    assert core.counters == {reason: 5}
    np.testing.assert_allclose(ests[-1].orientation, _by_hand(fs, steps), atol=1e-12)
    # The skipped samples were integrated: about 5 steps of `gyro` (mean-rate steps).
    turned = quat.angle_between(ests[24].orientation, ests[19].orientation)
    assert turned == pytest.approx(5 * 0.01 * np.linalg.norm(gyro), rel=0.15)
    assert_healthy([(e.stamp_ns, e.orientation) for e in ests])


def test_defaults_skip_only_free_fall():
    # The input rules (the filter's NIS gate off here): only free fall is skipped.
    core = EstimatorCore(FilterSettings(use_mag=False, accel_nis_gate=0.0))
    core.on_imu(imu(T0))
    core.on_imu(imu(T0 + DT_NS, accel=(0.0, 30.0, 20.0)))  # 3.6 g, not saturated by default
    core.on_imu(imu(T0 + 2 * DT_NS, gyro=(30.0, 0.0, 0.0)))
    assert core.counters == {}
    core.on_imu(imu(T0 + 3 * DT_NS, accel=(0.0, 0.0, 0.3)))
    assert core.counters == {'accel_free_fall': 1}
    assert REASON_LEVELS['accel_free_fall'] == OK
    # With the defaults the 3.6 g sample is the NIS gate's (a knock, issue 15).
    core = EstimatorCore(FilterSettings(use_mag=False))
    core.on_imu(imu(T0))
    core.on_imu(imu(T0 + DT_NS, accel=(0.0, 30.0, 20.0)))
    assert core.counters == {'accel_nis_gate': 1}


# --- stamps ---------------------------------------------------------------------------------

@pytest.mark.parametrize('case', ['jump_back', 'gap'])
def test_jump_back_and_gap_reinitialise_from_the_message(case):
    good = scenario(300)
    # the re-initialisation from one sample in motion may tilt the first estimates enough
    # for the default dip gate (issue 13) to skip a magnetometer sample: off here
    core = EstimatorCore(FilterSettings(mag_norm_tolerance=0.0, mag_dip_tolerance=0.0))
    first = run(core, good)
    if case == 'jump_back':
        # The bag loops: the same messages again (time back by 3 s > time_jump_threshold).
        again, reason = scenario(300), 'time_jump_back'
    else:
        # A 2-s gap after which the vehicle is back at the scenario's start: the accelerometer
        # disagrees with the bridged prior (gap_nis_threshold), so the filter re-initialises.
        again, reason = scenario(300, t0=T0 + 300 * DT_NS + 2_000_000_000), \
            'imu_gap_inconsistent'
    second = run(core, again)
    # The loop's first magnetometer sample comes before its first IMU sample: 3 s older than
    # the filter time, it is dropped as stale.
    # (gap: the gap's check, not the NIS gate, judges the update that ends it: counted once)
    assert core.counters == ({reason: 1, 'mag_stale': 1} if case == 'jump_back'
                             else {reason: 1})
    # From the jump on, the core is a fresh core started at that message (no pending mag).
    drop = 1 if again[0][0] == MAG else 0
    fresh = run(EstimatorCore(), again[drop:])
    assert len(second) == len(fresh) == 300
    for (ta, qa), (tb, qb) in zip(second, fresh):
        assert ta == tb
        np.testing.assert_allclose(qa, qb, atol=1e-12)
    assert_healthy(first + second)
    lines = core.pop_log()
    assert [r for _, r, _ in lines if r == reason] == [reason]
    assert lines[-1][0] == WARN


def test_gap_shorter_than_max_dt_is_integrated():
    core = EstimatorCore(FilterSettings(use_mag=False), NodeSettings(max_dt=0.5))
    core.on_imu(imu(T0, gyro=(0, 0, 0.2)))
    q0 = core.filter.q
    core.on_imu(imu(T0 + 400_000_000, gyro=(0, 0, 0.2)))
    assert core.counters == {}
    assert quat.angle_between(core.filter.q, q0) == pytest.approx(0.08, rel=0.02)
    core.on_imu(imu(T0 + 1_000_000_000, gyro=(0, 0, 0.2)))  # longer: bridged (max_gap)
    assert core.counters == {'imu_gap_bridged': 1}
    assert quat.angle_between(core.filter.q, q0) == pytest.approx(0.2, rel=0.02)


def test_small_jump_back_is_out_of_order_and_threshold_is_a_setting():
    core = EstimatorCore(FilterSettings(use_mag=False), NodeSettings(time_jump_threshold=0.2))
    core.on_imu(imu(T0))
    core.on_imu(imu(T0 + DT_NS))
    assert core.on_imu(imu(T0 + DT_NS - 150_000_000)) is None
    assert core.counters == {'imu_out_of_order': 1}
    est = core.on_imu(imu(T0 + DT_NS - 250_000_000))
    assert est is not None and core.counters['time_jump_back'] == 1


def test_mag_within_max_lag_is_used_older_is_dropped():
    core = EstimatorCore(FilterSettings(), NodeSettings(mag_max_lag=0.05))
    core.on_mag(mag(T0))
    core.on_imu(imu(T0 + 100 * DT_NS))
    core.on_mag(mag(T0 + 96 * DT_NS))  # 40 ms older: used
    assert core.counters == {} and core.mag_count == 2
    core.on_mag(mag(T0 + 94 * DT_NS))  # 60 ms older: dropped
    assert core.counters == {'mag_stale': 1} and core.mag_count == 2


# --- input covariances ----------------------------------------------------------------------

def test_message_covariance_parsing():
    assert message_covariance(None) is None
    assert message_covariance([0.0] * 9) is None
    assert message_covariance([-1.0] + [0.0] * 8) is None
    np.testing.assert_array_equal(message_covariance(np.eye(3).ravel() * 4.0), 4.0 * np.eye(3))
    for bad in ([math.nan] + [0.0] * 8, [1.0, 0.5, 0, 0, 1.0, 0, 0, 0, 1.0],
                -2.0 * np.eye(3).ravel(), [1.0, 2.0, 0, 2.0, 1.0, 0, 0, 0, 1.0]):
        assert message_covariance(bad) is False


@pytest.mark.parametrize('use', [False, True])
def test_message_covariance_is_r_when_enabled(use):
    fs = FilterSettings()
    core = EstimatorCore(fs, NodeSettings(use_message_covariance=use))
    ekf = ReferenceSteps(fs)
    ra, rm = np.diag([0.04, 0.09, 0.01]), np.eye(3) * 1e-12
    core.on_mag(mag(T0))
    core.on_imu(imu(T0))
    ekf.initialize(np.array([0.0, 0.0, G]), MAG_WORLD.copy())
    for i in range(1, 30):
        t = T0 + i * DT_NS
        a = np.array([0.0, 0.1 * math.sin(i), G])
        core.on_mag(mag(t, mag_cov=rm.ravel()))
        core.on_imu(imu(t, accel=a, accel_cov=ra.ravel()))
        ekf.update_mag(MAG_WORLD.copy(), rm if use else None)
        ekf.predict(np.array([0.0, 0.0, 0.1]), 0.01)
        ekf.update_accel(a, ra if use else None)
    np.testing.assert_allclose(core.filter.q, ekf.q, atol=1e-14)
    np.testing.assert_allclose(core.filter.P, ekf.P, atol=1e-18)
    assert core.counters == {}


def test_invalid_or_unknown_message_covariance_keeps_the_configured_noise():
    fs = FilterSettings(use_mag=False)
    plain = EstimatorCore(fs)
    core = EstimatorCore(fs, NodeSettings(use_message_covariance=True))
    for i in range(20):
        cov = [math.nan] + [0.0] * 8 if i % 2 else [0.0] * 9
        for c, kw in ((plain, {}), (core, {'accel_cov': cov})):
            c.on_imu(imu(T0 + i * DT_NS, accel=(0.0, 0.2, G), **kw))
    np.testing.assert_array_equal(core.filter.q, plain.filter.q)
    assert core.counters == {'accel_cov_invalid': 10}


def test_input_orientation_covariance_minus_one_is_honoured_output_is_filled():
    core = EstimatorCore(FilterSettings(use_mag=False))
    msg = imu(T0)  # no orientation: orientation_covariance[0] = -1 (the ROS marker)
    assert msg.orientation_covariance[0] == -1.0
    est = core.on_imu(msg)
    cov = est.orientation_covariance.reshape(3, 3)
    assert cov[0, 0] > 0.0 and np.all(np.linalg.eigvalsh(cov) > 0.0)


# --- diagnostics, log lines, and the last-resort reset ---------------------------------------

def test_diagnostics_name_the_reasons_since_the_last_report_then_clear():
    ns = NodeSettings(trace_warn_threshold=10.0)
    core = EstimatorCore(FilterSettings(use_mag=False), ns)
    for i in range(50):
        core.on_imu(imu(T0 + i * DT_NS))
    assert core.diagnostic_status(T0 + 50 * DT_NS).level == OK
    core.on_imu(imu(T0 + 10 * DT_NS))
    core.on_imu(imu(T0 + 10 * DT_NS))
    core.on_imu(imu(T0 + 50 * DT_NS, accel=(0, 0, 0.1)))
    r = core.diagnostic_status(T0 + 51 * DT_NS)
    assert r.level == WARN
    assert 'since the last report: imu_out_of_order 2' in r.message
    assert 'accel_free_fall' not in r.message  # an OK-level reason: counted only
    v = dict(r.values)
    assert v['rejected_imu_out_of_order'] == '2' and v['rejected_accel_free_fall'] == '1'
    core.on_imu(imu(T0 + 51 * DT_NS))
    r = core.diagnostic_status(T0 + 52 * DT_NS)
    assert r.level == OK and dict(r.values)['rejected_imu_out_of_order'] == '2'


def test_log_lines_are_rate_limited_per_reason_and_count_what_they_stand_for():
    core = EstimatorCore(FilterSettings(use_mag=False), NodeSettings(log_throttle_period=1.0))
    core.on_imu(imu(T0))
    for i in range(1, 301):  # 3 s of NaN gyro and zero stamps at 100 Hz
        core.on_imu(imu(T0 + i * DT_NS, gyro=(math.nan, 0, 0)))
        core.on_imu(imu(0), now_ns=T0 + i * DT_NS)
    lines = core.pop_log()
    nan_lines = [text for _, r, text in lines if r == 'imu_nonfinite']
    zero_lines = [text for _, r, text in lines if r == 'imu_zero_stamp']
    assert len(nan_lines) == 3 and len(zero_lines) == 3
    assert '99 more since the last such line' in nan_lines[1]
    assert core.pop_log() == []
    assert core.counters == {'imu_nonfinite': 300, 'imu_zero_stamp': 300}


def test_a_filter_that_fails_is_reset_and_recovers():
    core = EstimatorCore(FilterSettings(use_mag=False))
    good = [m for k, m in scenario(200) if k == IMU]
    for m in good[:50]:
        core.on_imu(m)
    core.filter.state.accel_bias = np.full(3, np.nan)  # a step that failed: poisoned
    assert core.on_imu(good[50]) is None
    assert core.counters == {'filter_nonfinite': 1} and not core.filter.initialized
    core.filter.state.q = np.full(4, np.nan)  # poisoned while uninitialised
    core.on_imu(good[51])  # initialises again: the poisoned q is gone
    ests = [core.on_imu(m) for m in good[52:]]
    assert core.counters == {'filter_nonfinite': 1}
    assert_healthy([(e.stamp_ns, e.orientation) for e in ests])
    r = core.diagnostic_status(stamp(good[-1]))
    assert r.level == ERROR and 'filter_nonfinite 1' in r.message


# --- magnetometer disturbance (the filter's gate; counted and reported by the core) ----------

def test_magnetic_disturbance_is_skipped_reported_and_recovers():
    fs = FilterSettings(mag_norm_tolerance=0.2, mag_disturbance_timeout=3.0)
    core = EstimatorCore(fs, NodeSettings(trace_warn_threshold=10.0))
    n = 1200  # 12 s: clean 4 s, a magnet for 1 s, clean 3 s, a magnet for 4 s (> timeout)
    magnet = np.array([3e-5, 0.0, 1e-5])
    events = []
    for kind, msg in scenario(n, mag_every=2):
        t = stamp(msg)
        s = (t - T0) * 1e-9
        if kind == MAG and (4.0 <= s < 5.0 or 8.0 <= s < 12.0):
            f = msg.magnetic_field
            msg = mag(t, np.array([f.x, f.y, f.z]) + magnet)
        events.append((kind, msg))
    reports = {}
    got = []
    for kind, msg in events:
        t = stamp(msg)
        if kind == IMU:
            est = core.on_imu(msg)
            got.append((est.stamp_ns, est.orientation))
        else:
            core.on_mag(msg)
        for s in (4.5, 5.5, 6.5, 9.0):
            if t == T0 + int(s * 1e9) and kind == IMU:
                reports[s] = core.diagnostic_status(t)
    skipped = core.counters.get('mag_disturbed', 0)
    assert 100 <= skipped <= 50 + 150 + 5, core.counters  # 1 s + the 3 s timeout, at 50 Hz
    assert reports[4.5].level == WARN and 'magnetic disturbance' in reports[4.5].message
    assert reports[6.5].level == OK, reports[6.5].message
    assert reports[9.0].level == WARN
    assert core.filter.mag_reference_renewals == 1  # the long one became the reference
    assert not core.filter.mag_disturbed
    assert_healthy(got)


# --- replay ---------------------------------------------------------------------------------

def _write_bag(path, events, log_times=None):
    with bagio.BagWriter(path) as w:
        w.add_topic('/imu/data_raw', bagio.IMU)
        w.add_topic('/imu/mag', bagio.MAG)
        for i, (kind, msg) in enumerate(events):
            t = stamp(msg) if log_times is None else log_times[i]
            w.write('/imu/data_raw' if kind == IMU else '/imu/mag', max(t, 1), msg)
    return path


def _cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli_main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _tree_digest(path):
    h = hashlib.sha256()
    for p in sorted(Path(path).rglob('*')):
        h.update(str(p.relative_to(path)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def test_replay_counts_bad_content_and_every_estimate_is_healthy(tmp_path):
    good = scenario(600)
    t_mid = stamp(good[300][1])
    bad = [(IMU, imu(t_mid + 1, gyro=(math.nan, 0, 0))),
           (IMU, imu(t_mid + 2, accel=(0, math.inf, G))),
           (IMU, imu(0)), (MAG, mag(0)),
           (MAG, mag(t_mid + 3, (math.nan, 0, 0))),
           (IMU, imu(t_mid + 4, accel=(0.0, 0.0, 0.1)))]
    dup = [(IMU, m) for k, m in good[400:420] if k == IMU]  # the same stamps again
    # A 5-s gap, after which the vehicle is back at the start: re-initialised (the
    # accelerometer disagrees with the bridged prior).
    late = scenario(300, t0=stamp(good[-1][1]) + 5_000_000_000)
    events = good[:300] + bad + good[300:] + dup + late
    bag = _write_bag(tmp_path / 'bad', events)
    before = _tree_digest(bag)
    # the default dip gate (issue 13) may skip a sample after the re-initialisation: off here
    result = replay_bag(bag, None, FilterSettings(mag_norm_tolerance=0.0,
                                                  mag_dip_tolerance=0.0))
    n_dup = len(dup)
    assert result.counters == {'imu_nonfinite': 2, 'imu_zero_stamp': 1, 'mag_zero_stamp': 1,
                               'mag_nonfinite': 1, 'accel_free_fall': 1,
                               'imu_duplicate_stamp': n_dup,
                               'imu_gap_inconsistent': 1}  # the gap's end: re-initialised
    assert len(result.stamps_ns) == 900 + 1  # every good IMU message and the free-fall one
    assert np.all(np.isfinite(result.q))
    np.testing.assert_allclose(np.linalg.norm(result.q, axis=1), 1.0, atol=1e-12)
    assert np.all(np.diff(result.stamps_ns) > 0)
    levels = [r.level for _, r in result.diagnostics]
    assert WARN in levels and levels[-1] == OK
    code, stdout, stderr = _cli(['replay', bag, '--json', '--output', tmp_path / 'out',
                                 '-p', 'mag_norm_tolerance:=0.0', '-p', 'mag_dip_tolerance:=0.0'])
    assert code == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])['rejected'] == result.counters
    assert _tree_digest(bag) == before


def test_replay_orders_by_header_stamp_so_a_recorded_loop_is_replayed_once(tmp_path):
    """A bag recorded while another bag looped: stamps jump back, log times go on.

    The replay feeds messages in header-stamp order (as documented in estimator.replay), so
    the second pass arrives as duplicates of the first and is dropped as such.
    """
    good = scenario(300)
    events = good + good
    log_times = [T0 + i * 5_000_000 for i in range(len(events))]
    result = replay_bag(_write_bag(tmp_path / 'loop', events, log_times))
    n_imu = sum(1 for k, _ in good if k == IMU)
    assert len(result.stamps_ns) == n_imu
    assert result.counters == {'imu_duplicate_stamp': n_imu}
    assert np.all(np.isfinite(result.q))


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


@pytest.fixture(scope='module')
def small_bag(tmp_path_factory):
    return _write_bag(tmp_path_factory.mktemp('hyg') / 'small', scenario(300))


@pytest.mark.parametrize('case', ['unreadable_mcap', 'garbage_metadata', 'dangling'])
def test_replay_of_an_unreadable_bag_exits_2(small_bag, tmp_path, case):
    src = _copy(small_bag, tmp_path / 'src')
    mcap_file = next(src.glob('*.mcap'))
    if case == 'unreadable_mcap':  # root reads any file: make the data file a directory
        mcap_file.unlink()
        mcap_file.mkdir()
    elif case == 'garbage_metadata':
        (src / 'metadata.yaml').write_bytes(b'\x00\xff: [unclosed\n')
    else:
        mcap_file.unlink()
        mcap_file.symlink_to(tmp_path / 'nowhere.mcap')
    before = _tree_digest(src)
    out = tmp_path / 'out'
    code, stdout, stderr = _cli(['replay', src, '--output', out])
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('estimator replay: error: '), stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if '.out' in p.name]
    assert _tree_digest(src) == before


def test_replay_onto_a_full_disk_exits_2_and_leaves_no_output(small_bag, tmp_path,
                                                              monkeypatch):
    from rosbags.rosbag2 import storage_mcap  # every MCAP record goes through write_record

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, 'No space left on device')

    monkeypatch.setattr(storage_mcap, 'write_record', full)
    before = _tree_digest(small_bag)
    out = tmp_path / 'out'
    code, stdout, stderr = _cli(['replay', small_bag, '--output', out])
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and 'No space left on device' in lines[0], stderr
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == []
    assert _tree_digest(small_bag) == before


def _limit_file_size():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='RLIMIT_FSIZE is Linux')
def test_replay_subprocess_with_a_real_write_failure_exits_2(small_bag, tmp_path):
    """The output cannot grow past 64 KiB (RLIMIT_FSIZE): a real failing write(2)."""
    big = _write_bag(tmp_path / 'big', scenario(3000))
    before = _tree_digest(big)
    out = tmp_path / 'out'
    proc = subprocess.run([sys.executable, '-m', 'estimator.cli', 'replay', str(big),
                           '--output', str(out)], capture_output=True, text=True,
                          preexec_fn=_limit_file_size, timeout=120, env=dict(os.environ))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('estimator replay: error: '), proc.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ['big']
    assert _tree_digest(big) == before


@pytest.mark.slow
def test_broad_stationary_magnet_trial_is_gated_and_reported():
    bag = BROAD_DIR / '30_disturbed_stationary_magnet_C'
    if not (bag / 'metadata.yaml').exists():
        pytest.skip(f'BROAD trial 30 not found under {BROAD_DIR}')
    fs = FilterSettings(mag_norm_tolerance=0.15, mag_dip_tolerance=0.1,
                        mag_disturbance_timeout=30.0)
    result = replay_bag(bag, filter_settings=fs, sidecar=None)
    skipped = result.counters.get('mag_disturbed', 0)
    assert skipped > 1000, result.counters
    assert any('magnetic disturbance' in r.message for _, r in result.diagnostics)
    assert result.diagnostics[-1][1].level in (OK, WARN)
    assert np.all(np.isfinite(result.q))
    np.testing.assert_allclose(np.linalg.norm(result.q, axis=1), 1.0, atol=1e-12)


# --- the node -------------------------------------------------------------------------------

@pytest.mark.ros
def test_node_counts_reports_and_logs_bad_input(start_node, harness, tmp_path):  # noqa: F811
    from estimator.player import to_rclpy
    from test_node import _params_file  # noqa: I100

    good = scenario(400)
    t_k = _last_imu_stamp(good[:K])
    bad = [make(t_k)[1] for make, _ in (REJECTIONS[c] for c in sorted(REJECTIONS))]
    kinds = [make(t_k)[0] for make, _ in (REJECTIONS[c] for c in sorted(REJECTIONS))]
    nan_burst = [(IMU, imu(t_k + 5 + i, gyro=(math.nan, 0, 0))) for i in range(100)]
    free_fall = [(IMU, imu(stamp(good[-1][1]) + DT_NS, accel=(0, 0, 0.1)))]
    loop = scenario(100)  # the bag loops: time back by 4 s
    events = good[:K] + list(zip(kinds, bad)) + good[K:K + 40] + nan_burst + good[K + 40:] \
        + free_fall + loop
    core = EstimatorCore(FilterSettings(), NodeSettings())
    gave = set()
    for i, (kind, msg) in enumerate(events):
        if kind == IMU:
            if core.on_imu(msg) is not None:
                gave.add(i)
        else:
            core.on_mag(msg)
    node = start_node(_params_file(tmp_path / 'p.yaml', 'enu', diagnostics_period=0.2,
                                   log_throttle_period=60.0))
    wait_matched(harness)
    # The node's queues hold 50 messages: wait for the estimates (or, in a run of rejected
    # messages, a while) every 25 IMU messages.
    want, since = 0, 0
    for i, (kind, msg) in enumerate(events):
        m = to_rclpy(bagio.IMU if kind == IMU else bagio.MAG, msg)
        if kind == MAG:
            harness.mag_pub.publish(m)
            harness.spin_for(0.002)  # the magnetometer sample before the next IMU sample
            continue
        harness.imu_pub.publish(m)
        want += i in gave
        since += 1
        if since >= 25 or i == len(events) - 1:
            assert harness.spin_until(lambda: len(harness.poses) >= want, 10.0), (i, want)
            harness.spin_for(0.05)
            since = 0
    n_diag = len(harness.diags)
    assert harness.spin_until(lambda: len(harness.diags) > n_diag + 1, 5.0)
    assert len(harness.poses) == len(gave)
    for _, q in harness.poses:
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    statuses = [s for _, s in harness.diags]
    values = {kv.key: kv.value for kv in statuses[-1].values}
    expected = dict(core.counters)
    for reason in ('imu_nonfinite', 'imu_implausible', 'imu_no_gyro', 'imu_zero_stamp',
                   'imu_duplicate_stamp', 'imu_out_of_order', 'mag_nonfinite',
                   'mag_implausible', 'mag_zero_stamp', 'accel_free_fall', 'time_jump_back'):
        assert int(values.get(f'rejected_{reason}', 0)) == expected[reason] > 0, reason
    # A magnetometer sample may reach the node after later IMU samples (two topics): it can
    # only be staler there than offline.
    assert int(values['rejected_mag_stale']) >= expected['mag_stale'] > 0
    assert any(s.level == bytes([WARN]) and 'since the last report' in s.message and
               'imu_nonfinite' in s.message for s in statuses)
    rc, err = node.stop()
    assert rc == 0, err
    log = err + node.log_path.read_text()
    # One line per reason (the throttle is 60 s): the 102 NaN messages give one line.
    assert log.count('imu_nonfinite:') == 1, log
    for reason in ('time_jump_back', 'imu_out_of_order', 'mag_stale', 'imu_zero_stamp'):
        assert log.count(f'{reason}:') == 1, (reason, log)
    assert 'WARN' in log
