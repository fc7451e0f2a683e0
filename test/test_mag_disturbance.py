"""The magnetometer on a hull: new-field renewal, rejection, heading variance, safe defaults.

On the simulator's hull scenarios (``estimator.simulate``: a body that keeps turning, a magnet
attached to it, a permanent change of the ambient field, a 20x spike), run through the kernel
(``KernelFilter``, the path of the node and the replay); the new rules' every branch is
compared between the numpy reference and the kernel.
"""

import math

import numpy as np
import pytest
from reference_compare import arrays, check_states, KERNEL, NIS_TOL

from estimator import metrics, simulate as sim
from estimator.filter import layout, reference as ref
from estimator.filter.kernel import KernelFilter
from estimator.settings import FilterSettings, NodeSettings

pytestmark = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')
ENU = FilterSettings(world_frame='enu')
# BROAD's tight gate (config/broad.yaml): 5 % of the strength, 0.1 rad of dip.
TIGHT = ENU.replaced(mag_norm_tolerance=0.05, mag_dip_tolerance=0.1)


@pytest.fixture(scope='module')
def turntable():
    """Return 60 s of a body turning at 40 deg/s (the base of the hull scenarios)."""
    return sim.turntable_scenario(seed=3, duration=60.0)


scenario_events = sim.scenario_events  # by stamp, the IMU message first (as the core)


def run(sc, settings):
    """Run the kernel on ``sc``; return the filter, the reasons and the (N, M, NREC) record."""
    kf = KernelFilter(settings)
    ev = scenario_events(sc)
    out = kf.run(ev, reasons=True, record='imu')
    return kf, ev, out


def heading_error_deg(sc, record):
    """Return |heading error| (deg) of a set's (N, NREC) record against the truth."""
    q = record[:, layout.RECORD.slice('q')]
    return np.degrees(np.abs(metrics.angle_errors(q, sc.q_true).heading))


def mag_reasons_after(ev, reasons, stamp_ns, k=0):
    """Return the outcome codes of the magnetometer events from ``stamp_ns`` on."""
    return reasons[(ev.kinds == layout.MAG) & (ev.stamps >= stamp_ns), k]


def test_an_attached_magnet_is_never_adopted_and_the_former_reference_returns(turntable):
    sc = sim.hull_disturbance(turntable, 'attached_magnet')  # 18-36 s of 60
    norm = np.linalg.norm(sc.mag, axis=1)
    on = sim._mag_rows(sc, 18.0, 36.0)
    assert np.ptp(norm[on]) > 0.5 * np.linalg.norm(sc.m)  # it does change with orientation
    settings = [ENU, TIGHT, ENU.replaced(mag_disturbance_timeout=5.0)]
    kf, ev, out = run(sc, settings)
    st = kf.state
    for k in (0, 1):
        assert st.mag_new_field_renewals[k] == 0 and st.mag_reference_renewals[k] == 0
        assert st.mag_strength[k] == pytest.approx(np.linalg.norm(sc.m), rel=0.02)
        err = heading_error_deg(sc, out.record[:, k])
        assert err.max() < 2.0
        # after the magnet is gone (1 s of margin) every sample is used again
        after = mag_reasons_after(ev, out.reasons, sc.stamps_ns[0] + 37 * 10 ** 9, k)
        assert np.all(after == layout.REASON['ok'])
    # The deprecated timeout adopts the magnet (what issue 13 measured on BROAD trial 32).
    assert st.mag_reference_renewals[2] >= 1
    assert heading_error_deg(sc, out.record[:, 2]).max() > 10.0


def test_a_permanent_field_change_is_adopted_while_rotating_not_at_rest(turntable):
    sc = sim.hull_disturbance(turntable, 'field_change')  # 48 -> 30 uT, dip 60 -> 45 from 18 s
    kf, ev, out = run(sc, [ENU, TIGHT, ENU.replaced(mag_new_field_time=0.0)])
    st = kf.state
    new = 30e-6
    for k in (0, 1):
        assert st.mag_new_field_renewals[k] == 1
        assert st.mag_strength[k] == pytest.approx(new, rel=0.02)
        assert st.mag_dip[k] == pytest.approx(math.radians(45.0), abs=0.02)
        # adopted about mag_new_field_time (20 s) after the change: used again from 40 s
        after = mag_reasons_after(ev, out.reasons, sc.stamps_ns[0] + 40 * 10 ** 9, k)
        assert np.all(after == layout.REASON['ok'])
        assert heading_error_deg(sc, out.record[:, k]).max() < 2.0
    assert st.mag_new_field_renewals[2] == 0  # the rule off: rejected to the end
    assert np.all(mag_reasons_after(ev, out.reasons, sc.stamps_ns[-1] - 10 ** 9, 2) ==
                  layout.REASON['mag_disturbed'])
    # At rest the same change is never adopted: without rotation a field on the body could
    # not be told from one in the world.
    still = sim.field_change(sim.seed_scenario(seed=1, duration=45.0), 10.0, 0.6 * sim.SEED_M)
    kf2, _, _ = run(still, [FilterSettings(world_frame='nwu')])
    assert kf2.state.mag_new_field_renewals[0] == 0
    assert kf2.state.skipped_mag_disturbed[0] > 1500


@pytest.mark.parametrize('axis', [0, 1, 2])
def test_a_20x_spike_with_the_defaults_moves_the_heading_by_less_than_1_deg(axis):
    base = sim.auv_scenario(seed=2, duration=60.0)
    spiked = sim.mag_spike(base, 30.0, duration_s=0.5, factor=20.0, axis=axis)
    assert np.sum(sim._mag_rows(base, 30.0, 30.5)) >= 12  # 25 Hz: 12-13 samples
    defaults = FilterSettings(world_frame='ned')
    gate_off = defaults.replaced(mag_norm_tolerance=0.0, mag_dip_tolerance=0.0)
    q = {}
    for name, sc in (('base', base), ('spiked', spiked)):
        _, _, out = run(sc, [defaults, gate_off])
        q[name] = out.record[:, :, layout.RECORD.slice('q')]
    moved = [np.degrees(np.abs(metrics.angle_errors(q['spiked'][:, k], q['base'][:, k])
                               .heading)).max() for k in (0, 1)]
    assert moved[0] < 1.0
    assert moved[1] > 5.0  # without the gate (the old defaults) the spike turns the heading


def test_heading_variance_grows_at_the_documented_rate_while_rejected(turntable):
    sc = sim.hull_disturbance(turntable, 'attached_magnet')
    noise = 0.01  # rad/sqrt(s)
    kf, ev, out = run(sc, [ENU.replaced(mag_rejected_heading_noise=0.0),
                           ENU.replaced(mag_rejected_heading_noise=noise)])
    cov = out.record[:, :, layout.RECORD.slice('orientation_covariance')].reshape(-1, 2, 3, 3)
    t = (sc.stamps_ns - sc.stamps_ns[0]) * 1e-9
    i0, i1 = np.searchsorted(t, 18.5), np.searchsorted(t, 35.5)
    grown = [cov[i1, k, 2, 2] - cov[i0, k, 2, 2] for k in (0, 1)]  # world z: ENU's vertical
    rejected = 17.0
    assert grown[1] - grown[0] == pytest.approx(noise ** 2 * rejected, rel=0.05)
    # Once the magnet is gone the magnetometer brings the variance down again.
    assert cov[-1, 1, 2, 2] < 0.1 * cov[i1, 1, 2, 2]


def test_the_rejection_budget_uses_a_long_disturbance_with_a_reduced_gain(turntable):
    sc = sim.hull_disturbance(turntable, 'attached_magnet')
    kf, ev, out = run(sc, [ENU.replaced(mag_max_rejection_time=5.0)])
    st = kf.state
    # 5 s rejected, then the rest of the 18 s used with R * 4 (100 Hz samples)
    assert st.skipped_mag_disturbed[0] == pytest.approx(500, abs=3)
    assert st.mag_reduced_gain_updates[0] == pytest.approx(1300, abs=3)


def _lockstep(sc, settings):
    """Run both backends on ``sc``; assert the outcomes, records and states agree."""
    sw, ru, pa, co, rst = arrays(settings, NodeSettings())
    kst = layout.State(len(settings))
    KERNEL.reset(sw, ru, pa, co, kst.f, kst.i)
    ev = scenario_events(sc)
    n = len(ev)
    rindex = np.where(ev.kinds == layout.IMU, np.cumsum(ev.kinds == layout.IMU) - 1, -1)
    n_imu = int(np.sum(ev.kinds == layout.IMU))
    out = []
    for backend, state in ((ref, rst), (KERNEL, kst)):
        reasons = np.zeros((n, len(settings)), dtype=np.int16)
        record = np.zeros((n_imu, len(settings), layout.RECORD.size))
        for a in range(0, n, 2000):  # in chunks: the state is handed on between calls
            b = min(n, a + 2000)
            backend.run_events(sw, ru, pa, co, state.f, state.i, ev.kinds[a:b],
                               ev.stamps[a:b], ev.values[a:b], ev.flags[a:b], None,
                               reasons[a:b], rindex[a:b], record, 0)
        out.append((reasons, record))
    assert np.array_equal(out[0][0], out[1][0])
    a, b = out[0][1], out[1][1]
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.nanmax(np.abs(a - b) / np.maximum(1.0, np.abs(a))) <= NIS_TOL
    check_states(rst.f, rst.i, kst.f, kst.i, sc.description)
    return rst


def test_reference_equals_kernel_on_every_new_branch():
    base = sim.turntable_scenario(seed=5, duration=20.0)
    sc = sim.attached_magnet(sim.field_change(base, 7.5, 0.6 * base.m), 14.0, 19.0)
    settings = [ENU.replaced(mag_new_field_time=4.0, mag_max_rejection_time=2.0,
                             mag_rejected_heading_noise=0.01),
                TIGHT.replaced(mag_new_field_time=4.0, mag_new_field_min_rate=0.5,
                               mag_rejection_factor=3.0, mag_new_field_time_constant=5.0)]
    branches = {}
    ref.trace_mag_branches(branches)
    try:
        st = _lockstep(sc, settings)
    finally:
        ref.trace_mag_branches(None)
    assert st.mag_new_field_renewals.tolist() == [1, 1]
    assert st.mag_reduced_gain_updates[0] > 0
    # before the body turns (0-5 s) the candidate time does not grow
    slow = sim.field_change(sim.turntable_scenario(seed=6, duration=10.0), 1.0, 0.6 * base.m)
    ref.trace_mag_branches(branches)
    try:
        _lockstep(slow, [ENU.replaced(mag_new_field_time=3.0)])
    finally:
        ref.trace_mag_branches(None)
    missing = [b for b in ref.MAG_BRANCHES if b not in branches]
    assert not missing, f'branches never reached: {missing}'


# --- the simulator's hull scenarios ---------------------------------------------------------


def test_hull_scenarios_are_what_they_say(turntable):
    sc = turntable
    norm = np.linalg.norm(sc.mag, axis=1)
    strength = np.linalg.norm(sc.m)
    magnet = sim.hull_disturbance(sc, 'attached_magnet')
    on = sim._mag_rows(sc, 18.0, 36.0)
    assert np.array_equal(magnet.mag[~on], sc.mag[~on])
    assert np.ptp(np.linalg.norm(magnet.mag[on], axis=1)) > 0.5 * strength
    # thruster: a body-fixed offset proportional to the thrust (1, 1/4, 0 by the speed)
    thr = sim.hull_disturbance(sc, 'thruster')
    offset = thr.mag - sc.mag
    gain = np.array([8e-6, 15e-6, -25e-6])
    thrust = offset @ gain / (gain @ gain)
    np.testing.assert_allclose(offset, thrust[:, None] * gain, atol=1e-18)
    t = (sc.mag_stamps_ns - sc.stamps_ns[0]) * 1e-9
    assert thrust[t < 5.0].max() < 1e-9 and thrust[(t > 10) & (t < 29)].min() > 0.99
    assert abs(thrust[(t > 35) & (t < 47)] - 0.25).max() < 0.01 and thrust[t > 52].max() < 1e-3
    # a magnet fixed beside the track: strongest when passed (40 % of the run), then gone
    passing = sim.hull_disturbance(sc, 'passing_magnet')
    extra = np.linalg.norm(passing.mag - sc.mag, axis=1)
    assert 8e-6 < extra.max() < 12e-6  # mu0/4pi 20 A m^2 / (0.6 m)^3: 9.3 uT
    assert abs(t[np.argmax(extra)] - 24.0) < 1.0
    assert extra[t > 50.0].max() < 0.5e-6
    changed = sim.hull_disturbance(sc, 'field_change')
    assert np.abs(np.linalg.norm(changed.mag[t > 18.0], axis=1) - 30e-6).max() < 1.5e-6
    assert np.array_equal(changed.mag[t < 18.0], sc.mag[t < 18.0])
    spike = sim.hull_disturbance(sc, 'spike')
    rows = sim._mag_rows(sc, 30.0, 30.5)
    assert rows.sum() == 50 and np.all(spike.mag[rows, 0] == 20.0 * strength)
    assert norm[~rows].max() < 1.1 * strength  # the base scenario is clean
    assert magnet.params['hull'][0]['kind'] == 'attached_magnet'


def test_hull_disturbance_bad_arguments_are_clear_errors(turntable):
    with pytest.raises(ValueError, match='must be one of'):
        sim.hull_disturbance(turntable, 'kraken')
    with pytest.raises(ValueError, match='end after it starts'):
        sim.attached_magnet(turntable, 30.0, 20.0)
    with pytest.raises(ValueError, match='thrust must have shape'):
        sim.thruster_currents(turntable, thrust=np.ones(3))
    with pytest.raises(ValueError, match='>= 10 s'):
        sim.turntable_scenario(duration=5.0)


def test_cli_writes_a_hull_scenario(tmp_path):
    from estimator import bag as bagio
    from estimator.cli import main as cli_main
    out = tmp_path / 'hull'
    assert cli_main(['simulate', 'turntable', '--output', str(out), '--duration', '12',
                     '--disturbance', 'attached_magnet', '--disturbance', 'spike']) == 0
    arrays = bagio.read_topic_arrays(out, ['/imu/mag'])['/imu/mag']
    want = sim.hull_disturbance(sim.hull_disturbance(sim.turntable_scenario(duration=12.0),
                                                     'attached_magnet'), 'spike')
    np.testing.assert_array_equal(arrays['mag'], want.mag)
    with pytest.raises(SystemExit) as exc:  # argparse: an unknown choice
        cli_main(['simulate', 'seed', '--output', str(tmp_path / 'x'), '--disturbance', 'kraken'])
    assert exc.value.code == 2
