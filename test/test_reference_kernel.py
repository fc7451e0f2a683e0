"""The compiled kernel against the numpy reference (the specification), after every event.

On the cases of ``test_reference``: every field of the state (floats to 1e-12, fields in
tesla relative, the NIS relative 1e-10, NaN where the other has NaN; ints exactly), the event's
outcome and the record after every event. Then: the reference for k events, the kernel from
that state, the reference again equals one run; mixed sets in one call of each backend agree.
"""

import numpy as np
import pytest
from reference_cases import events, messy, motion
from reference_compare import arrays, CASES, check_coverage, check_side, check_states, \
    KERNEL, MIXED, run_case
from test_reference import available_cases, skip_without_broad

from estimator.filter import layout, reference as ref
from estimator.settings import FilterSettings, NodeSettings

pytestmark = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')
STIFF_TOL = 1e-10


class Lockstep:
    """Both backends' states on the same settings, equal after their reset."""

    def __init__(self, settings_list, ns):
        self.arrays = arrays(settings_list, ns)
        sw, ru, pa, co, st = self.arrays
        self.ref_state = st
        self.k_state = layout.State(st.M)
        KERNEL.reset(sw, ru, pa, co, self.k_state.f, self.k_state.i)
        check_states(st.f, st.i, self.k_state.f, self.k_state.i, 'after reset')

    def run(self, backend, state, ev, start, stop, reasons, rindex, record):
        """Run events ``start:stop`` of ``ev`` with ``backend`` on ``state``, in place."""
        sw, ru, pa, co, _ = self.arrays
        backend.run_events(sw, ru, pa, co, state.f, state.i, *(a[start:stop] for a in ev),
                           reasons, rindex, record, 0)


@pytest.mark.parametrize('name', sorted(CASES))
def test_kernel_equals_the_reference_after_every_event(name):
    skip_without_broad(name)
    check_side(run_case(name).kernel, name)


def test_kernel_comparison_reaches_every_reason_and_both_sides_of_every_threshold():
    check_coverage(available_cases())


def test_reference_then_kernel_then_reference_equals_one_run():
    ns = NodeSettings(use_message_covariance=True)
    settings = [FilterSettings(rest_detection=True, adaptive_external_accel=True,
                               mag_norm_tolerance=0.05, mag_reference_time_constant=2.0,
                               mag_disturbance_timeout=0.3)]
    msgs = messy(motion(300, seed=5))
    ev = events(msgs)
    n = len(msgs)
    for backend in (ref, KERNEL):
        ls = Lockstep(settings, ns)
        whole = ls.ref_state if backend is ref else ls.k_state
        r_whole = np.zeros((n, 1), dtype=np.int16)
        ls.run(backend, whole, ev, 0, n, r_whole, None, None)
        for k1, k2 in ((50, 400), (1, n - 3)):
            state = Lockstep(settings, ns).ref_state
            r = np.zeros((n, 1), dtype=np.int16)
            ls.run(ref, state, ev, 0, k1, r[:k1], None, None)
            handed = state.copy()
            ls.run(KERNEL, handed, ev, k1, k2, r[k1:k2], None, None)
            back = handed.copy()
            ls.run(ref, back, ev, k2, n, r[k2:], None, None)
            assert np.array_equal(r, r_whole)
            check_states(back.f, back.i, whole.f, whole.i, f'handed over at {k1}, {k2}')


def test_mixed_sets_agree_between_the_backends():
    ns = NodeSettings(accel_rejection_threshold=0.5, use_message_covariance=True)
    msgs = messy(motion(300, seed=7))
    ev = events(msgs)
    n = len(msgs)
    ls = Lockstep(MIXED, ns)
    rindex = np.where(ev[0] == layout.IMU, np.cumsum(ev[0] == layout.IMU) - 1, -1)
    n_imu = int(np.sum(ev[0] == layout.IMU))
    out = {}
    for backend, state in ((ref, ls.ref_state), (KERNEL, ls.k_state)):
        reasons = np.zeros((n, len(MIXED)), dtype=np.int16)
        record = np.zeros((n_imu, len(MIXED), layout.RECORD.size))
        ls.run(backend, state, ev, 0, n, reasons, rindex, record)
        out[backend] = reasons, record
    assert np.any(out[ref][0] != out[ref][0][:, :1])  # the sets took different branches
    assert np.array_equal(out[ref][0], out[KERNEL][0])
    check_states(ls.ref_state.f, ls.ref_state.i, ls.k_state.f, ls.k_state.i, 'mixed sets')
    a, b = out[ref][1], out[KERNEL][1]
    assert np.array_equal(np.isnan(a), np.isnan(b))
    # MIXED[2] is stiff (accel_noise 0.01: the first updates shrink P_qq ~4000 times, cond(S)
    # ~ 1e5): the matrix form and the kernel's unrolled one then differ by up to ~7e-12 in q
    # and ~2e-10 in the NIS (relative) on the records; the final states agree to TOL above.
    err = np.nan_to_num(np.abs(a - b) / np.maximum(1.0, np.abs(a)))
    nis = layout.RECORD.offset['nis_accel']
    assert np.max(np.delete(err, nis, axis=2)) <= STIFF_TOL
    assert np.max(err[:, :, nis]) <= 10.0 * STIFF_TOL
