"""A messy recording with the package defaults: every fault counted, the issue's goals met.

``estimator.simulate.messy_copy`` puts the faults of a real recording into the seed
scenario (fixed seeds): NaN/Inf fields, zero accelerometer, zero, repeated and backward
stamps, a magnetometer spike, and a 2-s dropout of both sensors during motion (at 118 s, in
the turn about z at 0.4-0.6 rad/s). The core is fed in arrival order, as the node would be
(a replay sorts by stamp), with the package defaults but for the scenario's world frame.

The dropout is measured with the gap policy of the defaults (bridged: the prior kept and
propagated across the gap, the covariance grown) and side by side with the policy before it
(``max_gap`` 0: every gap re-initialises the filter from the first sample after it). The
reliability issue's goals: after the dropout the error never exceeds 10 deg and is back under
2 deg within 5 s; the messy RMSE after the first 20 s within 25 % of the clean one.
"""

import math

import numpy as np
import pytest

from estimator import metrics, simulate
from estimator.core import EstimatorCore
from estimator.settings import FilterSettings, NodeSettings

DROPOUT_AT_S = 118.0
SKIP_S = 20.0


def _run(events, world_frame, node_settings=None):
    """Feed ``events`` to a core with the defaults; return ({stamp: q}, core)."""
    core = EstimatorCore(FilterSettings(world_frame=world_frame),
                         node_settings if node_settings is not None else NodeSettings())
    out = {}
    for _, kind, msg in events:
        if kind == 1:
            core.on_mag(msg)
        else:
            est = core.on_imu(msg)
            if est is not None:
                assert est.stamp_ns not in out  # one estimate per stamp
                out[est.stamp_ns] = est.orientation.copy()
    return out, core


def _errors(out, scenario):
    """Return (time after the start s, error deg) of the estimates at the scenario's stamps."""
    index = {int(t): i for i, t in enumerate(scenario.stamps_ns)}
    stamps = np.array(sorted(t for t in out if t in index), dtype=np.int64)
    q = np.array([out[t] for t in stamps])
    q_true = scenario.q_true[[index[t] for t in stamps]]
    err = np.degrees(metrics.angle_errors(q, q_true).total)
    return (stamps - scenario.stamps_ns[0]) * 1e-9, err


@pytest.fixture(scope='module')
def runs():
    clean = simulate.seed_scenario(seed=0)
    messy = simulate.messy_copy(clean, seed=0, dropout_start_s=DROPOUT_AT_S)
    c_out, c_core = _run(simulate.arrival_events(clean), clean.world_frame)
    m_out, m_core = _run(messy.events(), clean.world_frame)
    o_out, o_core = _run(messy.events(), clean.world_frame, NodeSettings(max_gap=0.0))
    return {'clean': clean, 'messy': messy, 'c_out': c_out, 'm_out': m_out,
            'c_core': c_core, 'm_core': m_core, 'c_err': _errors(c_out, clean),
            'm_err': _errors(m_out, clean), 'o_core': o_core, 'o_err': _errors(o_out, clean)}


def _rmse_after(t, err, skip_s=SKIP_S):
    return math.sqrt(float(np.mean(np.square(err[t >= skip_s]))))


def _after_dropout(runs, which='m_err'):
    """Return (max error in the 5 s after the dropout, deg; s until it stays under 2 deg)."""
    t, err = runs[which]
    d1 = runs['messy'].faults['dropout'][1]
    post = t >= d1
    over = np.flatnonzero(post & (err >= 2.0))
    settle_s = float(t[over[-1]] - d1) if len(over) else 0.0
    return float(np.max(err[post & (t < d1 + 5.0)])), settle_s


def test_messy_copy_is_reproducible_and_has_its_faults():
    clean = simulate.seed_scenario(seed=0, duration=60.0)
    a = simulate.messy_copy(clean, seed=3, dropout_start_s=30.0)
    b = simulate.messy_copy(clean, seed=3, dropout_start_s=30.0)
    assert a.faults == b.faults
    assert np.array_equal(a.scenario.gyro, b.scenario.gyro, equal_nan=True)
    s = a.scenario
    n = simulate.MESSY_COUNT
    assert np.count_nonzero(np.isnan(s.gyro).any(axis=1)) == n
    assert np.count_nonzero(np.isinf(s.accel).any(axis=1)) == n
    assert np.count_nonzero(~s.accel.any(axis=1)) == n
    assert np.count_nonzero(s.stamps_ns == 0) == n
    assert np.count_nonzero(np.isnan(s.mag).any(axis=1)) == n
    assert len(s.stamps_ns) == len(clean.stamps_ns) - 100 + 2 * n  # 2 s at 50 Hz out
    d0, d1 = a.faults['dropout']
    t = (s.stamps_ns[s.stamps_ns > 0] - clean.stamps_ns[0]) * 1e-9
    assert (d0, d1) == (30.0, 32.0) and not np.any((t >= d0) & (t < d1))
    assert not a.gt_valid[s.stamps_ns == 0].any() and np.count_nonzero(~a.gt_valid) == 3 * n
    norms = np.linalg.norm(s.mag, axis=1)
    assert np.nanmax(norms) == pytest.approx(
        simulate.MESSY_SPIKE_FACTOR * np.linalg.norm(clean.m), rel=0.05)
    with pytest.raises(ValueError, match='inside'):
        simulate.messy_copy(clean, dropout_start_s=59.0)


def test_messy_recording_every_fault_counted_every_estimate_sane(runs):
    counters = runs['m_core'].counters
    n = simulate.MESSY_COUNT
    common = {'imu_nonfinite': 2 * n, 'imu_zero_stamp': n, 'imu_duplicate_stamp': n,
              'imu_out_of_order': n, 'accel_free_fall': n, 'mag_nonfinite': n,
              'mag_disturbed': 1}  # the 5x spike: the default gate
    assert counters == dict(common, imu_gap_bridged=1), counters
    assert runs['o_core'].counters == dict(common, imu_gap=1), runs['o_core'].counters
    assert runs['c_core'].counters == {}
    for q in runs['m_out'].values():
        assert np.all(np.isfinite(q)) and abs(float(np.linalg.norm(q)) - 1.0) < 1e-9
    # Before the dropout the messy run stays with the clean one (the faults are rejected
    # or skipped; the spike is skipped by the default norm gate, issue 13).
    t, err = runs['m_err']
    tc, errc = runs['c_err']
    before = (t >= SKIP_S) & (t < DROPOUT_AT_S)
    clean_before = tc < DROPOUT_AT_S
    assert _rmse_after(t[before], err[before]) < \
        1.5 * _rmse_after(tc[clean_before], errc[clean_before])


def test_dropout_old_and_new_policy_side_by_side(runs):
    # The policy before (max_gap 0): re-initialised from one sample taken in motion (no
    # magnetometer sample yet), the error jumps (measured: 61.5 deg; the issue's own messy
    # copy gave 111 deg) and is back under 2 deg within 0.32 s, when the magnetometer's first
    # samples correct the heading. Bridged (the defaults): measured 3.0 deg at most, under
    # 2 deg after 0.12 s.
    old_worst, old_settle = _after_dropout(runs, 'o_err')
    worst, settle_s = _after_dropout(runs)
    assert 30.0 < old_worst < 90.0 and old_settle < 1.0, (old_worst, old_settle)
    assert worst <= 10.0 and settle_s <= 5.0, (worst, settle_s)
    assert worst < old_worst / 5.0
    rm, rc = _rmse_after(*runs['m_err']), _rmse_after(*runs['c_err'])
    ro = _rmse_after(*runs['o_err'])
    print(f'clean RMSE after {SKIP_S:g} s {rc:.3f} deg, messy {rm:.3f} deg ({rm / rc:.2f}x; '
          f'policy before: {ro:.3f} deg, {ro / rc:.2f}x); after the dropout: max {worst:.1f} '
          f'deg (before: {old_worst:.1f}), under 2 deg after {settle_s:.2f} s '
          f'(before: {old_settle:.2f} s)')


def test_goal_no_jump_after_a_dropout_during_motion(runs):
    worst, settle_s = _after_dropout(runs)
    assert worst <= 10.0 and settle_s <= 5.0, (worst, settle_s)


def test_goal_messy_rmse_within_25_percent_of_clean(runs):
    # Measured: 0.337 deg vs clean 0.326 deg (1.03x; 0.744 deg, 2.28x, before the gap policy).
    rm, rc = _rmse_after(*runs['m_err']), _rmse_after(*runs['c_err'])
    assert rm <= 1.25 * rc, (rm, rc)
