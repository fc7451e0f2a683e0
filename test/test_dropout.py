"""The dropout policy: an IMU gap longer than ``max_dt`` is bridged, re-initialised when needed.

A vehicle turning at a constant rate about z (100 Hz IMU, no magnetometer) loses its IMU for
a while. Bridged (at most ``max_gap``): the prior is kept and propagated across the gap with
the rate interpolated between its end samples, the attitude covariance grows by
``(gap_rate_uncertainty dt / 2)^2`` per axis (at most ``GAP_MAX_SIGMA``), and it is counted
``imu_gap_bridged``; the accelerometer disagreeing with that prior (NIS above
``gap_nis_threshold``) re-initialises the filter (``imu_gap_inconsistent``), and so does a gap
longer than ``max_gap`` (``imu_gap``). The kernel's equality with the reference on gaps is
held by the ``gaps`` and ``messy`` cases of ``test_reference_kernel``.
"""

import math

import numpy as np
import pytest

from estimator import bag as bagio
from estimator import metrics, quaternion as quat
from estimator.core import EstimatorCore, WARN
from estimator.filter import layout
from estimator.settings import FilterSettings, NodeSettings

T0 = 1_700_000_000_000_000_000
DT_NS = 10_000_000
RATE = np.array([0.0, 0.0, 0.5])  # rad/s, body (= world z: level)
G = 9.80665
NO_ACCEL = [-1.0] + [0.0] * 8


def _level_accel():
    return np.array([0.0, 0.0, G])


def _true_q(t_s):
    return quat.from_euler(0.0, 0.0, float(RATE[2]) * t_s)


def _msg(k, accel=None, accel_cov=None):
    return bagio.imu_msg(T0 + k * DT_NS, 'imu_link', RATE,
                         _level_accel() if accel is None else accel, accel_cov=accel_cov)


def _core(**node):
    return EstimatorCore(FilterSettings(use_mag=False), NodeSettings(**node))


def _feed(core, ks, **kw):
    est = None
    for k in ks:
        est = core.on_imu(_msg(k, **kw))
    return est


def _p_qq(core):
    return np.asarray(core.filter.P, dtype=float)[0:3, 0:3]


def _err_deg(est, k):
    q_true = _true_q(k * DT_NS * 1e-9)
    return math.degrees(float(metrics.angle_errors(est.orientation[None],
                                                   q_true[None]).total[0]))


def test_a_gap_is_bridged_the_prior_kept_and_propagated():
    core = _core()
    _feed(core, range(200))
    est = core.on_imu(_msg(400))  # 2 s gap, turning at 0.5 rad/s: 1 rad unseen
    assert core.counters == {'imu_gap_bridged': 1}
    assert _err_deg(est, 400) < 0.5  # the rate across the gap is the samples' (constant)
    est = _feed(core, range(401, 600))
    assert _err_deg(est, 599) < 0.5
    assert core.counters == {'imu_gap_bridged': 1}


def test_the_policy_before_reinitialises_with_zero_heading():
    core = _core(max_gap=0.0)
    _feed(core, range(200))
    est = core.on_imu(_msg(400))
    assert core.counters == {'imu_gap': 1}
    assert _err_deg(est, 400) > 50.0  # heading 0 instead of 0.5 rad/s * 4 s = 115 deg


@pytest.mark.parametrize('rate_unc, gap_s', [(0.1, 2.0), (0.3, 1.5), (10.0, 2.0)])
def test_the_attitude_covariance_grows_by_the_documented_amount(rate_unc, gap_s):
    # The message after the gap gives no accelerometer (not provided): P is the prediction.
    k_end = 200 + int(round(gap_s * 100))
    grown = []
    for unc in (0.0, rate_unc):
        core = _core(gap_rate_uncertainty=unc)
        _feed(core, range(201))
        core.on_imu(_msg(k_end, accel_cov=NO_ACCEL))
        assert core.counters == {'imu_gap_bridged': 1, 'accel_not_provided': 1}
        grown.append(_p_qq(core))
    sigma = min(rate_unc * gap_s, layout.GAP_MAX_SIGMA)
    assert np.allclose(grown[1] - grown[0], 0.25 * sigma * sigma * np.eye(3), atol=1e-12)
    # Bounded: 10 rad/s over 2 s would be 20 rad; the std added is at most GAP_MAX_SIGMA.
    assert sigma <= layout.GAP_MAX_SIGMA


def test_an_inconsistent_prior_is_reinitialised_from_the_message():
    core = _core()
    _feed(core, range(200))
    tilted = quat.rotation_matrix(quat.from_euler(0.9, 0.0, 0.0)) @ np.array([0, 0, G])
    est = core.on_imu(_msg(300, accel=tilted))  # tilted 52 deg while unseen
    # Counted once: the gap's check, not the default NIS gate (30), judges this update.
    assert core.counters == {'imu_gap_inconsistent': 1}
    assert core.last_nis_accel > NodeSettings().gap_nis_threshold
    roll = quat.to_euler(est.orientation)[0]
    assert abs(roll - 0.9) < 1e-6  # the tilt of this message, as an initialisation gives
    # With the check off the prior is kept (and corrected by the updates that follow, once
    # the default NIS gate, which skips this one, reopens after accel_gate_timeout).
    core = _core(gap_nis_threshold=0.0)
    _feed(core, range(200))
    core.on_imu(_msg(300, accel=tilted))
    assert core.counters == {'imu_gap_bridged': 1, 'accel_nis_gate': 1}


def test_a_gap_longer_than_max_gap_reinitialises():
    core = _core(max_gap=3.0)
    _feed(core, range(200))
    core.on_imu(_msg(499))  # 3 s gap: bridged (at most max_gap)
    core.on_imu(_msg(800))  # 3.01 s: re-initialised
    assert core.counters == {'imu_gap_bridged': 1, 'imu_gap': 1}


def test_diagnostics_show_both_outcomes_and_warn():
    core = _core()
    _feed(core, range(200))
    core.diagnostic_status(T0 + 199 * DT_NS)
    core.on_imu(_msg(400))
    tilted = quat.rotation_matrix(quat.from_euler(0.9, 0.0, 0.0)) @ np.array([0, 0, G])
    _feed(core, range(401, 500))
    core.on_imu(_msg(700, accel=tilted))
    report = core.diagnostic_status(T0 + 700 * DT_NS)
    values = dict(report.values)
    assert values['imu_gaps_bridged'] == '1' and values['imu_gaps_reinitialized'] == '1'
    assert values['rejected_imu_gap_bridged'] == '1'
    assert values['rejected_imu_gap_inconsistent'] == '1'
    assert report.level == WARN and 'imu_gap_bridged 1' in report.message
    lines = [text for _, reason, text in core.pop_log() if reason.startswith('imu_gap')]
    assert any('bridged' in t and '2.01 s > max_dt 1 s' in t for t in lines), lines
    assert any('NIS' in t and '> 16.27' in t for t in lines), lines


@pytest.mark.parametrize('name, value', [('max_gap', -1.0), ('gap_nis_threshold', -0.1),
                                         ('gap_rate_uncertainty', 101.0)])
def test_gap_parameters_are_range_checked(name, value):
    with pytest.raises(ValueError, match=name):
        NodeSettings(**{name: value})
    ok, reason = _core().set_parameters({name: value})
    assert not ok and name in reason


def test_gap_parameters_can_change_at_run_time():
    core = _core()
    _feed(core, range(200))
    ok, reason = core.set_parameters({'max_gap': 0.0})
    assert ok, reason
    core.on_imu(_msg(400))
    assert core.counters == {'imu_gap': 1}


@pytest.mark.parametrize('changes', [{}, {'gyro_step_rate': 'latest'}, {'integrator': 'suh3'}])
def test_the_gap_is_integrated_with_the_mean_rate_whatever_the_integrator(changes):
    # A turn speeding up from 0.4 to 0.6 rad/s during a 2-s gap turns by 1.0 rad; Suh's step
    # or the latest sample alone over the gap would give 1.4 and 1.2 rad.
    core = EstimatorCore(FilterSettings(use_mag=False, **changes), NodeSettings())
    for k in range(100):
        core.on_imu(bagio.imu_msg(T0 + k * DT_NS, 'imu_link', (0.0, 0.0, 0.4), _level_accel()))
    yaw0 = quat.to_euler(core.filter.q)[2]
    est = core.on_imu(bagio.imu_msg(T0 + 299 * DT_NS, 'imu_link', (0.0, 0.0, 0.6),
                                    _level_accel()))
    assert core.counters == {'imu_gap_bridged': 1}
    assert quat.to_euler(est.orientation)[2] - yaw0 == pytest.approx(1.0, abs=1e-6)
