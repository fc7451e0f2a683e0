"""The kernel's lane groups: sets stepped side by side on vectors give each set's own bits.

``run_events`` runs groups of ``LANES`` (8) sets together: the sets of a group that take the
common branch of an event (predict + accelerometer update, heading update) run on vectors of
lanes ('w2': SSE2 pairs, 'w4': AVX2 quads where the processor has them), the others the scalar
routines on their own state; sets whose settings never allow lanes (the online gyro scale)
run alone. Here 19 sets (three alone, the third with the online gyro scale, then two groups)
with per-set gates, noises, gravity, magnetometer rules, low-pass, delays, gyro scale factors
and rate noise, under the plain filter's switches and under broad.yaml's (rest detector with
zero-rate updates, latest rate, learned reference), on messy input (NaN, duplicate and
backward stamps, a gap, a time jump, saturation, a magnetometer spike) and on random motion
with rest, a shock and a magnet: with every lane path, every set's outcomes, records and
final state equal the set run alone, bit for bit; ``_kernel.lane_steps()`` shows that the
lane path ran and that some of the groups' steps fell back to the scalar routines (so the
equality is not vacuous). The lanes' Joseph update writes P_ji = P_ij, so they take a set
only while its P is symmetric bit for bit (every update keeps it so); a state from elsewhere
with P_ji != P_ij (a signed zero too) and gated updates equals the set run alone as well.
"""

import numpy as np
import pytest
from test_backends import steps
from test_kernel import messy_events

from estimator.filter import _kernel, layout
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings, NodeSettings

LANES = 8


def _paths():
    """Return the lane paths this processor runs ('none' and 'w2' always)."""
    old = _kernel.lanes()
    try:
        _kernel.lanes('w4')
        return ('none', 'w2', 'w4')
    except ValueError:
        return ('none', 'w2')
    finally:
        _kernel.lanes(old)


# The switches shared by a run: the plain filter, and broad.yaml's (rest detector, latest
# rate, learned magnetic reference).
BASES = {
    'plain': FilterSettings(accel_nis_gate=9.0, accel_gate_timeout=0.3, mag_norm_tolerance=0.1,
                            mag_dip_tolerance=0.1, mag_max_rejection_time=0.3,
                            mag_rejection_factor=3.0),
    'rest': FilterSettings(rest_detection=True, rest_min_duration=0.3, gyro_step_rate='latest',
                           learn_magnetic_reference=True, mag_reference_time_constant=5.0,
                           mag_norm_tolerance=0.1, mag_dip_tolerance=0.1, accel_nis_gate=0.0),
}


def _sets(kind):
    """Return 19 sets with per-set branches; set 2 has the online gyro scale (no lanes)."""
    rng = np.random.default_rng(12)
    sets = []
    for k in range(19):
        s = BASES[kind].replaced(gyro_noise=float(10 ** rng.uniform(-4, -2)),
                                 accel_noise=float(10 ** rng.uniform(-1.5, 0.5)))
        if k % 4 == 1:
            s = s.replaced(accel_nis_gate=2.0)            # gated often, the gate opens
        if k % 5 == 2:
            s = s.replaced(gravity=9.3)                   # off gravity with the rule on
        if k % 6 == 3:
            s = s.replaced(mag_rejected_heading_noise=0.01)
        if k % 7 == 4:
            s = s.replaced(accel_nis_gate=0.0, mag_noise=1e-6, initial_attitude_sigma=0.05)
        if k % 3 == 0:                                    # the world-frame low-pass
            s = s.replaced(accel_lowpass_time_constant=0.5, accel_external_gain=0.5,
                           accel_delay=0.004)
        if k % 4 == 2:
            s = s.replaced(gyro_delay=0.004, gyro_scale_x=1.001, gyro_scale_z=0.999)
        if k % 2 == 1:
            s = s.replaced(gyro_rate_noise=0.003, accel_rest_noise=0.05)
        if k == 2:
            s = s.replaced(gyro_scale_sigma=0.01)         # never in a lane group
        sets.append(s)
    return sets


EVENTS = {'messy': messy_events, 'motion': lambda: steps(7, 'enu', 700)}


@pytest.mark.parametrize('kind', sorted(BASES))
@pytest.mark.parametrize('name', sorted(EVENTS))
def test_lane_groups_equal_each_set_alone(name, kind):
    events = EVENTS[name]()
    sets = _sets(kind)
    ns = NodeSettings(accel_rejection_threshold=2.0, max_accel=150.0, max_gyro_rate=35.0)
    alone = []
    for s in sets:                                       # M = 1: the scalar routines
        one = KernelFilter([s], ns)
        alone.append((one, one.run(events, reasons=True, record='imu')))
    old = _kernel.lanes()
    try:
        for path in _paths():
            _kernel.lanes(path)
            kf = KernelFilter(sets, ns)
            before = _kernel.lane_steps()
            res = kf.run(events, reasons=True, record='imu')
            taken = _kernel.lane_steps() - before
            grouped = 2 * LANES * len(events)           # the two groups' set-events
            if path == 'none':
                assert taken == 0
            else:
                assert 0.5 * grouped < taken < grouped, (path, taken, grouped)
            assert len(set(map(tuple, res.reasons.T.tolist()))) > 3   # branches differ
            if kind == 'rest' and name == 'motion':
                assert kf.state.zero_rate_updates[3:].min() > 0
            for k, (one, r1) in enumerate(alone):
                where = (path, k)
                assert np.array_equal(r1.reasons[:, 0], res.reasons[:, k]), where
                assert np.array_equal(r1.record[:, 0], res.record[:, k], equal_nan=True), where
                assert np.array_equal(one.state.f[0], kf.state.f[k], equal_nan=True), where
                assert np.array_equal(one.state.i[0], kf.state.i[k]), where
    finally:
        _kernel.lanes(old)


def test_lane_path_names():
    old = _kernel.lanes()
    assert old in _paths() and old != 'none'             # the widest path at import
    try:
        assert _kernel.lanes('none') == old
        assert _kernel.lanes() == 'none'
        with pytest.raises(ValueError, match='lane path'):
            _kernel.lanes('w8')
        with pytest.raises(TypeError):
            _kernel.lanes('w2', 'w4')
        assert _kernel.lanes() == 'none'
    finally:
        _kernel.lanes(old)


def _part(events, sl):
    return Events.from_arrays(events.kinds[sl], events.stamps[sl], events.values[sl],
                              events.flags[sl])


@pytest.mark.parametrize('path', ('w2', 'w4'))
def test_a_covariance_not_symmetric_takes_the_scalar_routines(path):
    """A state with P_ji != P_ij (bit for bit: a signed zero too) gives the set's own bits.

    The lane path needs a symmetric P; the scalar routines keep P_ji.
    """
    if path not in _paths():
        pytest.skip('no AVX2')
    events = steps(8, 'enu', 300)
    first, second = _part(events, slice(0, 200)), _part(events, slice(200, None))
    sets = _sets('plain')
    old = _kernel.lanes(path)
    try:
        kf = KernelFilter(sets)
        kf.run(first)
        p = kf.state.f[:, layout.STATE_F.slice('P')].reshape(len(sets), 9, 9)
        p[4, 1, 0] = np.nextafter(p[4, 0, 1], np.inf)       # attitude block, lower triangle
        p[9, 3, 8], p[9, 8, 3] = 0.0, -0.0                  # a signed zero (biases)
        p[12, 7, 5] = p[12, 5, 7] * (1.0 + 1e-9)            # the biases' block
        # Their accelerometer updates gated (not applied): the scalar routines leave P_ji as
        # it is, a lane's Joseph mirror would not.
        kf.params[[4, 9, 12], layout.PARAMS.offset['accel_nis_gate']] = 1e-12
        kf.params[[4, 9, 12], layout.PARAMS.offset['accel_gate_timeout']] = 0.0
        start_f, start_i = kf.state.f.copy(), kf.state.i.copy()
        res = kf.run(second, reasons=True, record='imu')
        for k, s in enumerate(sets):
            one = KernelFilter([s])
            one.params[0] = kf.params[k]
            one.state.f[0], one.state.i[0] = start_f[k], start_i[k]
            r1 = one.run(second, reasons=True, record='imu')
            assert np.array_equal(r1.reasons[:, 0], res.reasons[:, k]), k
            assert np.array_equal(r1.record[:, 0], res.record[:, k], equal_nan=True), k
            assert np.array_equal(one.state.f[0], kf.state.f[k], equal_nan=True), k
            assert np.array_equal(one.state.i[0], kf.state.i[k]), k
        p = kf.state.f[:, layout.STATE_F.slice('P')].reshape(len(sets), 9, 9)
        # (the prediction rewrites the attitude block symmetric; the biases' block stays)
        assert p[12, 7, 5] != p[12, 5, 7] and np.signbit(p[9, 8, 3]) != np.signbit(p[9, 3, 8])
    finally:
        _kernel.lanes(old)


def test_published_consider_terms_keep_a_group_out_of_the_lanes():
    """Sets with ``published_gyro_scale_sigma`` equal each set alone (V is tracked).

    The consider term propagates the sensitivity V to the gyro scale, which the lanes do not
    carry: a group with such a set runs set by set. ``published_accel_bias_sigma`` (added when
    a record is written) may take the lanes.
    """
    events = steps(9, 'enu', 400)
    plain = _sets('plain')[3:19]
    sets = [s.replaced(published_gyro_scale_sigma=0.003) if k == 2 else
            s.replaced(published_accel_bias_sigma=0.04) if k == 11 else s
            for k, s in enumerate(plain)]
    old = _kernel.lanes()
    try:
        for path in _paths():
            _kernel.lanes(path)
            kf = KernelFilter(sets)
            before = _kernel.lane_steps()
            res = kf.run(events, reasons=True, record='imu')
            taken = _kernel.lane_steps() - before
            if path != 'none':
                assert 0 < taken <= LANES * len(events), (path, taken)   # the second group
            for k, s in enumerate(sets):
                one = KernelFilter([s])
                r1 = one.run(events, reasons=True, record='imu')
                where = (path, k)
                assert np.array_equal(r1.record[:, 0], res.record[:, k], equal_nan=True), where
                assert np.array_equal(one.state.f[0], kf.state.f[k], equal_nan=True), where
                assert np.array_equal(one.state.i[0], kf.state.i[k]), where
    finally:
        _kernel.lanes(old)
