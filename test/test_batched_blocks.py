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
equality is not vacuous).
"""

import numpy as np
import pytest
from test_backends import steps
from test_kernel import messy_events

from estimator.filter import _kernel
from estimator.filter.kernel import KernelFilter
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
