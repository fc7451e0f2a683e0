"""The compiled kernel against the numpy reference (the specification), after every event.

On the cases of ``test_reference``: every field of the state (floats to 1e-12, fields in
tesla relative, the NIS relative 1e-10, NaN where the other has NaN; ints exactly), the event's
outcome and the record after every event. Then: the reference for k events, the kernel from
that state, the reference again equals one run; mixed sets in one call of each backend agree.
"""

import functools
import math

import numpy as np
import pytest
from reference_cases import events, messy, motion
from test_reference import _arrays, _skip_without_broad, BROAD_CASES, BROAD_TRIAL, CASES, \
    INJECT, MIXED, NIS_TOL, TESLA_FIELDS, TOL

from estimator.filter import layout, reference as ref
from estimator.settings import FilterSettings, NodeSettings

kernel = pytest.importorskip('estimator.filter._kernel', reason='the kernel is not built')

_LIMIT_ABS = np.full(layout.STATE_F.size, TOL)
_NIS = np.zeros(layout.STATE_F.size, dtype=bool)
for _name in ('last_nis_accel', 'last_nis_mag'):
    _NIS[layout.STATE_F.slice(_name)] = True


def _field_of(block, j):
    return next(f.name for f in block.fields if block.slice(f.name).start <= j <
                block.slice(f.name).stop)


def check_states(f_ref, i_ref, f_k, i_k, where):
    """Assert two (M, NF) / (M, NI) states agree (see the module docstring)."""
    if not np.array_equal(i_ref, i_k):
        k, j = np.argwhere(i_ref != i_k)[0]
        name = _field_of(layout.STATE_I, j)
        raise AssertionError(f'{where} set {k}: {name} reference {i_ref[k, j]} != kernel '
                             f'{i_k[k, j]}')
    nan_r, nan_k = np.isnan(f_ref), np.isnan(f_k)
    err = np.where(nan_r | nan_k, 0.0, np.abs(f_ref - f_k))
    scale = np.abs(np.where(nan_r, 0.0, f_ref))
    limit = np.where(_NIS, NIS_TOL * np.maximum(1.0, scale), _LIMIT_ABS)
    # Fields in tesla: relative to the field's scale (|m| ~ 5e-5 T), not per element.
    for name in TESLA_FIELDS:
        sl = layout.STATE_F.slice(name)
        limit[:, sl] = TOL * np.max(scale[:, sl], axis=1, keepdims=True)
    bad = (nan_r != nan_k) | (err > limit)
    if np.any(bad):
        k, j = np.argwhere(bad)[0]
        name = _field_of(layout.STATE_F, j)
        sl = layout.STATE_F.slice(name)
        raise AssertionError(f'{where} set {k}: {name} reference {f_ref[k, sl]} != kernel '
                             f'{f_k[k, sl]}')
    return err


class Lockstep:
    """The reference and the kernel on the same settings and events, event by event."""

    def __init__(self, settings_list, ns):
        self.arrays = _arrays(settings_list, ns)
        sw, ru, pa, co, st = self.arrays
        self.ref_state = st
        self.k_state = layout.State(st.M)
        kernel.reset(sw, ru, pa, co, self.k_state.f, self.k_state.i)
        check_states(st.f, st.i, self.k_state.f, self.k_state.i, 'after reset')

    def run(self, backend, state, ev, start, stop, reasons, rindex, record):
        sw, ru, pa, co, _ = self.arrays
        backend.run_events(sw, ru, pa, co, state.f, state.i, *(a[start:stop] for a in ev),
                           reasons, rindex, record, 0)


@functools.lru_cache(maxsize=None)
def lockstep_case(name):
    """Run case ``name`` in both backends event by event, asserting equality; return worst."""
    case = CASES[name]()
    inject = INJECT[name](case) if name in INJECT else ()
    ls = Lockstep([case.fs], case.ns)
    ev = events(case.msgs)
    worst = np.zeros(layout.STATE_F.size)
    out = {}
    for backend in (ref, kernel):
        out[backend] = (np.zeros((1, 1), dtype=np.int16), np.zeros((1, 1, layout.RECORD.size)))
    rindex = np.zeros(1, dtype=np.int64)
    reached = set()
    branches = {}
    ref.trace_branches(branches)
    try:
        _lockstep(name, case, inject, ls, ev, out, rindex, reached, worst)
    finally:
        ref.trace_branches(None)
    reached |= set(np.flatnonzero(ls.ref_state.counters[0]).tolist())
    return worst, reached, set(branches)


def _lockstep(name, case, inject, ls, ev, out, rindex, reached, worst):
    for e in range(len(case.msgs)):
        where = f'{name} event {e}'
        if e in inject:
            ls.ref_state.P[0, 0, 0] = math.nan
            ls.k_state.P[0, 0, 0] = math.nan
        for backend, state in ((ref, ls.ref_state), (kernel, ls.k_state)):
            reasons, record = out[backend]
            ls.run(backend, state, ev, e, e + 1, reasons, rindex, record)
        (r_ref, rec_ref), (r_k, rec_k) = out[ref], out[kernel]
        assert r_ref[0, 0] == r_k[0, 0], \
            f'{where}: outcome {layout.REASONS[r_ref[0, 0]]} != {layout.REASONS[r_k[0, 0]]}'
        reached.add(int(r_ref[0, 0]))
        err = check_states(ls.ref_state.f, ls.ref_state.i, ls.k_state.f, ls.k_state.i, where)
        np.maximum(worst, err[0], out=worst)
        if ev[0][e] == layout.IMU:
            a, b = rec_ref[0, 0], rec_k[0, 0]
            assert np.array_equal(np.isnan(a), np.isnan(b)), f'{where}: record'
            ok = ~np.isnan(a)
            assert np.all(np.abs(a[ok] - b[ok]) <= NIS_TOL * np.maximum(1.0, np.abs(a[ok]))), \
                f'{where}: record {a} != {b}'


@pytest.mark.parametrize('name', sorted(CASES))
def test_kernel_equals_the_reference_after_every_event(name):
    _skip_without_broad(name)
    worst, reached, _ = lockstep_case(name)
    q, p = layout.STATE_F.slice('q'), layout.STATE_F.slice('P')
    assert worst[q].max() <= TOL and worst[p].max() <= TOL
    assert len(reached) >= 2


def test_kernel_comparison_reaches_every_reason_and_both_sides_of_every_threshold():
    from test_reference import UNREACHABLE
    reached, branches = set(), set()
    for name in CASES:
        if name in BROAD_CASES and not BROAD_TRIAL.exists():
            continue
        _, r, b = lockstep_case(name)
        reached |= r
        branches |= b
    missing = [r for r in layout.REASONS if layout.REASON[r] not in reached and
               r not in UNREACHABLE]
    assert not missing, f'reasons never reached in the kernel comparison: {missing}'
    missing = [b for b in ref.BRANCHES if b not in branches]
    assert not missing, f'branches never reached in the kernel comparison: {missing}'


def test_reference_then_kernel_then_reference_equals_one_run():
    ns = NodeSettings(use_message_covariance=True)
    settings = [FilterSettings(rest_detection=True, adaptive_external_accel=True,
                               mag_norm_tolerance=0.05, mag_reference_time_constant=2.0,
                               mag_disturbance_timeout=0.3)]
    msgs = messy(motion(seed=5))
    ev = events(msgs)
    n = len(msgs)
    for backend in (ref, kernel):
        ls = Lockstep(settings, ns)
        whole = ls.ref_state if backend is ref else ls.k_state
        r_whole = np.zeros((n, 1), dtype=np.int16)
        ls.run(backend, whole, ev, 0, n, r_whole, None, None)
        for k1, k2 in ((50, 400), (200, 201), (1, n - 3)):
            state = Lockstep(settings, ns).ref_state
            r = np.zeros((n, 1), dtype=np.int16)
            ls.run(ref, state, ev, 0, k1, r[:k1], None, None)
            handed = state.copy()
            ls.run(kernel, handed, ev, k1, k2, r[k1:k2], None, None)
            back = handed.copy()
            ls.run(ref, back, ev, k2, n, r[k2:], None, None)
            assert np.array_equal(r, r_whole)
            check_states(back.f, back.i, whole.f, whole.i, f'handed over at {k1}, {k2}')


def test_mixed_sets_agree_between_the_backends():
    ns = NodeSettings(accel_rejection_threshold=0.5, use_message_covariance=True)
    msgs = messy(motion(seed=7))
    ev = events(msgs)
    n = len(msgs)
    ls = Lockstep(MIXED, ns)
    rindex = np.where(ev[0] == layout.IMU, np.cumsum(ev[0] == layout.IMU) - 1, -1)
    n_imu = int(np.sum(ev[0] == layout.IMU))
    out = {}
    for backend, state in ((ref, ls.ref_state), (kernel, ls.k_state)):
        reasons = np.zeros((n, len(MIXED)), dtype=np.int16)
        record = np.zeros((n_imu, len(MIXED), layout.RECORD.size))
        ls.run(backend, state, ev, 0, n, reasons, rindex, record)
        out[backend] = reasons, record
    assert np.any(out[ref][0] != out[ref][0][:, :1])  # the sets took different branches
    assert np.array_equal(out[ref][0], out[kernel][0])
    check_states(ls.ref_state.f, ls.ref_state.i, ls.k_state.f, ls.k_state.i, 'mixed sets')
    a, b = out[ref][1], out[kernel][1]
    assert np.array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(a)
    assert np.max(np.abs(a[ok] - b[ok]) / np.maximum(1.0, np.abs(a[ok]))) <= NIS_TOL
