"""The online hard-iron estimate (``mag_online_hard_iron_time_constant``): a sphere fit.

On the simulator's turntable (a body turning at 40 deg/s about z and wobbling about x and y)
with a constant hard iron turning with the body (``simulate.static_iron``): the offset is
learned within 2 % of the field; without rotation it is not observable and not applied; a
20x spike is not learned; the numpy reference and the kernel agree on every branch.
"""

import numpy as np
import pytest
from reference_compare import arrays, check_states, KERNEL
from test_mag_disturbance import heading_error_deg, run, scenario_events

from estimator import simulate as sim
from estimator.filter import reference as ref
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings, NodeSettings

pytestmark = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')
HARD_IRON_T = np.array([30e-6, -20e-6, 15e-6])  # 75 % of the 48-uT field
ONLINE = FilterSettings(world_frame='enu', mag_online_hard_iron_time_constant=30.0)


@pytest.fixture(scope='module')
def iron():
    """Return 40 s of the turntable (still for 5 s, then turning) with the hard iron."""
    return sim.static_iron(sim.turntable_scenario(seed=5, duration=40.0), HARD_IRON_T)


def test_a_constant_hard_iron_is_learned_within_two_percent_of_the_field(iron):
    field = np.linalg.norm(iron.m)
    kf, ev, out = run(iron, [FilterSettings(world_frame='enu'), ONLINE])
    st = kf.state
    assert st.mag_iron_samples[0] == 0 and np.all(st.mag_iron_offset[0] == 0.0)  # off
    assert st.mag_iron_observed[1] == 3
    assert np.linalg.norm(st.mag_iron_offset[1] - HARD_IRON_T) < 0.02 * field
    assert st.mag_iron_realignments[1] >= 1
    # The heading over the last 10 s: the offset subtracted, against the offset rejected.
    last = iron.stamps_ns >= iron.stamps_ns[-1] - 10 * 10 ** 9
    on, off = (heading_error_deg(iron, out.record[:, k])[last] for k in (1, 0))
    assert on.max() < 1.0 and off.max() > 10.0


def test_without_rotation_the_offset_is_not_observable_and_not_applied(iron):
    ev = scenario_events(iron)
    still = ev.stamps < iron.stamps_ns[0] + 4 * 10 ** 9  # the turntable is still for 5 s
    ev = Events.from_arrays(ev.kinds[still], ev.stamps[still], ev.values[still])
    kf = KernelFilter([ONLINE])
    kf.run(ev)
    st = kf.state
    assert st.mag_iron_samples[0] > 300
    assert st.mag_iron_observed[0] == 0 and np.all(st.mag_iron_offset[0] == 0.0)
    assert st.mag_iron_realignments[0] == 0


def test_a_spike_is_not_learned_and_does_not_move_the_offset(iron):
    spiked = sim.mag_spike(iron, 30.0)  # 0.5 s of 20x the field on x, after the learning
    field = np.linalg.norm(iron.m)
    kf, ev, out = run(spiked, [ONLINE])
    st = kf.state
    spike_rows = int(np.count_nonzero(sim._mag_rows(spiked, 30.0, 30.5)))
    assert st.mag_iron_outliers[0] >= spike_rows
    assert np.linalg.norm(st.mag_iron_offset[0] - HARD_IRON_T) < 0.02 * field
    last = spiked.stamps_ns >= spiked.stamps_ns[-1] - 5 * 10 ** 9
    assert heading_error_deg(spiked, out.record[:, 0])[last].max() < 1.0


def test_the_kernel_equals_the_reference_with_the_online_estimate(iron):
    """Compare event by event over 22-27 s of the turntable, with a spike at 24 s.

    There the third direction is observed, the offset applied and the heading realigned; the
    state at 22 s is the kernel's, given to both.
    """
    sc = sim.mag_spike(iron, 24.0, duration_s=0.1)
    ev = scenario_events(sc)
    t0 = sc.stamps_ns[0]
    settings = [ONLINE, ONLINE.replaced(mag_online_hard_iron_min_spread=0.1,
                                        mag_norm_tolerance=0.05, mag_dip_tolerance=0.1,
                                        mag_online_hard_iron_time_constant=2.0)]
    ns = NodeSettings(mag_hard_iron=(1e-6, -2e-6, 0.5e-6))
    sw, ru, pa, co, st_k = arrays(settings, ns)
    KERNEL.reset(sw, ru, pa, co, st_k.f, st_k.i)
    n = len(ev.kinds)
    flags = np.zeros(n, dtype=np.int32)
    first = int(np.searchsorted(ev.stamps, t0 + 22 * 10 ** 9))
    last = int(np.searchsorted(ev.stamps, t0 + 27 * 10 ** 9))
    KERNEL.run_events(sw, ru, pa, co, st_k.f, st_k.i, ev.kinds[:first], ev.stamps[:first],
                      ev.values[:first], flags[:first], None, None, None, None, 0)
    assert np.all(st_k.mag_iron_updates == 0)  # nothing applied yet
    st_r = st_k.copy()
    for start in range(first, last, 50):
        sl = slice(start, min(last, start + 50))
        for backend, st in ((ref, st_r), (KERNEL, st_k)):
            backend.run_events(sw, ru, pa, co, st.f, st.i, ev.kinds[sl], ev.stamps[sl],
                               ev.values[sl], flags[sl], None, None, None, None, 0)
        check_states(st_r.f, st_r.i, st_k.f, st_k.i, f'events {sl.start}-{sl.stop}')
    assert np.all(st_k.mag_iron_observed == 3) and np.all(st_k.mag_iron_updates > 0)
    assert np.all(st_k.mag_iron_realignments > 0) and np.all(st_k.mag_iron_outliers > 0)
