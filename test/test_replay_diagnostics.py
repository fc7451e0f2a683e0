"""Diagnostics of a batch run at stops: the same reports as a batch split at every report.

A streamed replay runs each batch of events in one ``EstimatorCore.run_events`` call with
the diagnostics times as ``stops`` (the report written in the callback), where it used to
call ``run_events`` once per piece between two reports. Checked on a messy recording
(``estimator.simulate.messy_copy``: NaN/Inf fields, zero, repeated and backward stamps, a
magnetometer spike and a 2-s dropout of both sensors) fed in arrival order: the reports, the
counters, the input rates, the record and the filter state are equal; and a replay of the
messy recording as a bag gives the diagnostics of the message-by-message (sorted) replay.
"""

import numpy as np
import pytest

from estimator import replay, simulate
from estimator.core import EstimatorCore, WARN
from estimator.filter import layout
from estimator.filter import _kernel
from estimator.filter.kernel import Events
from estimator.quaternion import rotation_matrix
from estimator.settings import FilterSettings, NodeSettings

PERIOD_NS = 250_000_000


@pytest.fixture(scope='module')
def messy():
    """Return the messy copy of a 40-s seed scenario (dropout at 20 s)."""
    return simulate.messy_copy(simulate.seed_scenario(seed=1, duration=40.0), seed=2,
                               dropout_start_s=20.0)


def _arrival_events(messy):
    """Return the recording's ``Events`` in arrival order and each event's arrival time."""
    s = messy.scenario
    n, m = len(s.stamps_ns), len(s.mag_stamps_ns)
    arrival = np.concatenate([messy.arrival_ns, s.mag_stamps_ns])
    kinds = np.concatenate([np.full(n, layout.IMU), np.full(m, layout.MAG)])
    stamps = np.concatenate([s.stamps_ns, s.mag_stamps_ns])
    values = np.zeros((n + m, 6))
    values[:n, 0:3], values[:n, 3:6], values[n:, 0:3] = s.gyro, s.accel, s.mag
    order = np.lexsort((np.arange(n + m), kinds, arrival))
    return Events.from_arrays(kinds[order], stamps[order], values[order]), arrival[order]


def _schedule(arrival):
    """Return ``[(event index, report time)]``: a report every PERIOD_NS of arrival time.

    The report at time t comes before the first event arriving at or after t (two or more
    at one index across the dropout).
    """
    out = []
    t = int(arrival[0])
    while t <= int(arrival[-1]):
        out.append((int(np.searchsorted(arrival, t, side='left')), t))
        t += PERIOD_NS
    return out


def _report(core, t):
    r = core.diagnostic_status(t)
    return t, r.level, r.message, r.values


def _settings(messy):
    return (FilterSettings(world_frame=messy.clean.world_frame),
            NodeSettings(diagnostics_period=PERIOD_NS * 1e-9, mag_timeout=1.0))


def test_reports_at_stops_equal_the_batch_split_at_every_report(messy):
    events, arrival = _arrival_events(messy)
    schedule = _schedule(arrival)
    # the old way: run_events on each piece between two reports, then the reports
    old = EstimatorCore(*_settings(messy))
    old_reports, old_res, a = [], [], 0
    for j, t in schedule + [(len(events), None)]:
        if j > a:
            old_res.append(old.run_events(events.slice(a, j)))
            a = j
        if t is not None:
            old_reports.append(_report(old, t))
    # the new way: one call, the reports at its stops
    new = EstimatorCore(*_settings(messy))
    new_reports = []
    res, estimated = new.run_events(
        events, stops=[j for j, _ in schedule],
        on_stop=lambda k: new_reports.append(_report(new, schedule[k][1])))
    assert new_reports == old_reports
    assert new.counters == old.counters and list(new.counters) == list(old.counters)
    assert list(new._imu_rx) == list(old._imu_rx) and list(new._mag_rx) == list(old._mag_rx)
    assert new._last_imu_rx_ns == old._last_imu_rx_ns
    np.testing.assert_array_equal(res.reasons, np.concatenate([r.reasons for r, _ in old_res]))
    np.testing.assert_array_equal(res.record, np.concatenate([r.record for r, _ in old_res]))
    np.testing.assert_array_equal(estimated, np.concatenate([e for _, e in old_res]))
    np.testing.assert_array_equal(new.filter.state.f, old.filter.state.f)
    np.testing.assert_array_equal(new.filter.state.i, old.filter.state.i)
    # not vacuous: the faults were counted and reported, across the dropout as well
    for reason in ('imu_nonfinite', 'imu_duplicate_stamp', 'imu_out_of_order',
                   'imu_zero_stamp', 'mag_nonfinite', 'imu_gap_bridged'):
        assert new.counters.get(reason, 0) > 0, reason
    assert sum('since the last report' in m for _, _, m, _ in new_reports) >= 5
    assert any('no magnetometer message' in m for _, _, m, _ in new_reports)
    assert any(lvl >= WARN for _, lvl, _, _ in new_reports)
    js = [j for j, _ in schedule]
    assert len(js) > len(set(js))  # several reports at one stop (the dropout)
    assert len(schedule) > 100


def test_stops_must_be_ordered_indices_with_a_callback(messy):
    events, _ = _arrival_events(messy)
    core = EstimatorCore()
    for stops in ([3, 2], [-1], [len(events) + 1]):
        with pytest.raises(ValueError, match='stops'):
            core.run_events(events, stops=stops, on_stop=lambda k: None)
    with pytest.raises(ValueError, match='stops'):
        core.filter.run(events, stops=[1])
    assert core.imu_count == 0  # nothing ran


def _no_sorted_replay(*args, **kwargs):
    raise AssertionError('the streamed replay fell back to the full sort')


def test_streamed_replay_diagnostics_equal_the_message_by_message_replay(
        messy, tmp_path, monkeypatch):
    path = tmp_path / 'messy'
    simulate.write_scenario_bag(messy.scenario, path, gt_valid=messy.gt_valid)
    fs, ns = _settings(messy)
    with monkeypatch.context() as m:
        m.setattr(replay, 'load_inputs', _no_sorted_replay)
        streamed = replay.replay_bag(path, None, fs, ns, stream=True)
    by_message = replay.replay_bag(path, None, fs, ns, stream=False)
    got, want = streamed.diagnostic_log.items(), by_message.diagnostic_log.items()
    assert len(got) == len(want) > 100
    for (t, a), (u, b) in zip(got, want):
        assert (t, a.level, a.message, a.values) == (u, b.level, b.message, b.values)
    assert streamed.counters == by_message.counters
    assert any('since the last report' in r.message for _, r in got)


@pytest.mark.parametrize('factors', [(1.0, 1.0), (0.13, 1.0), (2.0, 0.09)])
def test_the_reports_covariance_is_the_kernels_and_the_formulas(factors):
    """``heading_sigma_deg``'s covariance: the kernel's function = ``C^T (4 P_qe) C`` in numpy."""
    t, h = factors
    fs = FilterSettings(published_tilt_variance_scale=t, published_heading_variance_scale=h)
    rec = simulate.seed_scenario(seed=3, duration=6.0)
    d = np.sqrt(np.array((t, t, h)))
    for backend in ('kernel', 'reference'):
        core = EstimatorCore(fs, NodeSettings(), backend=backend)
        checked = 0
        for i, (stamp, gyro, accel) in enumerate(zip(rec.stamps_ns, rec.gyro, rec.accel)):
            core.step_imu(int(stamp), gyro.tolist(), accel.tolist(), None, None)
            if i % 25 == 24:
                f = core.filter
                p = f.state.f[0][f._sl['P']].reshape(9, 9)[:3, :3]
                c = rotation_matrix(f.state.f[0][f._sl['q']])
                want = (c.T @ (4.0 * p) @ c) * np.outer(d, d)
                got = f.orientation_covariance_world()
                assert got.shape == (3, 3)
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)
                checked += 1
        assert checked >= 10
    with pytest.raises(TypeError, match='1 argument'):
        _kernel.covariance()
    with pytest.raises(ValueError):
        _kernel.covariance(object())
