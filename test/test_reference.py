"""The numpy reference (estimator.filter.reference) against AttitudeEKF + EstimatorCore.

After every event of every case: q, P and the biases to 1e-12, every other state field the
oracle has to 1e-12 (relative for fields in tesla), the event's outcome code, the counters and
the int fields exactly. Then: mixed sets in one call equal the sets one by one, a state copied
after k events continues as one run, and a coverage guard: every reason code and both sides of
every threshold were reached by the cases compared here.
"""

import functools
import math

from conftest import BAGS_DIR, BROAD_DIR, CONFIG_DIR
import numpy as np
import pytest
from reference_cases import Case, events, first_unusable, messy, motion, Msg, Oracle, \
    oracle_fields, counters as oracle_counters, bag_messages

from estimator.core import EstimatorCore
from estimator.ekf import AttitudeEKF
from estimator.filter import layout, reference as ref
from estimator.params import load_settings
from estimator.settings import FilterSettings, NodeSettings

TOL = 1e-12
# The NIS z^T S^-1 z carries the condition number of S (along gravity S is little more than
# R): relative to max(1, NIS).
NIS_TOL = 1e-10
TESLA_FIELDS = ('mag_strength', 'mag_ref', 'pending_mag')
# Reasons no event can produce: the core checks every value's finiteness before the filter
# sees it (accel_non_finite, mag_non_finite), and 'reset' is counted by a facade's reset().
UNREACHABLE = ('accel_non_finite', 'mag_non_finite', 'reset')
BROAD_TRIAL = BROAD_DIR / '07_undisturbed_fast_rotation_B'
# The oracle is today's Python filter: EstimatorCore's rules driving AttitudeEKF. Should the
# core come to drive another backend, the comparison with it is skipped (not run against
# that backend by mistake); test_reference_kernel compares the kernel with the reference.
PYTHON_ORACLE = isinstance(EstimatorCore().filter, AttitudeEKF)
needs_oracle = pytest.mark.skipif(not PYTHON_ORACLE, reason='EstimatorCore no longer drives '
                                  'the Python AttitudeEKF (the oracle)')


def _settings(path, **changes):
    fs, ns = load_settings([str(path)])
    return fs.replaced(**changes), ns


def _bag(path, start, stop):
    return bag_messages(path, start, stop)


def _no_tilt_then_degenerate():
    """Zero accelerometer first (no free-fall rule: initialize refuses it), then a zero field."""
    msgs = motion(200, seed=4)
    zero = msgs[0].v.copy()
    zero[3:6] = 0.0
    first_mag = next(k for k, m in enumerate(msgs) if m.kind == layout.MAG)
    msgs[first_mag] = Msg(layout.MAG, msgs[first_mag].t, np.zeros(6))
    return [Msg(layout.IMU, msgs[0].t - 1_000_000, zero)] + msgs


def _cases():
    """Return ``{name: (case factory)}``; factories make the recordings on demand."""
    d = FilterSettings()
    rules = NodeSettings(max_accel=50.0, max_gyro_rate=30.0, accel_rejection_threshold=3.0,
                         use_message_covariance=True)
    gate = dict(mag_norm_tolerance=0.05, mag_dip_tolerance=0.1, mag_reference_time_constant=2.0,
                mag_disturbance_timeout=0.3)
    broad = CONFIG_DIR / 'broad.yaml'
    c = {
        'defaults': lambda: Case('defaults', motion()),
        'ned': lambda: Case('ned', motion(frame='ned'), d.replaced(world_frame='ned')),
        'nwu': lambda: Case('nwu', motion(frame='nwu', dip=-0.6),
                            d.replaced(world_frame='nwu', magnetic_declination=0.4)),
        'suh3': lambda: Case('suh3', motion(), d.replaced(integrator='suh3')),
        'latest': lambda: Case('latest', motion(), d.replaced(gyro_step_rate='latest')),
        'zero_block': lambda: Case('zero_block', motion(), d.replaced(a_matrix_block='zero')),
        'per_step': lambda: Case('per_step', motion(), d.replaced(process_noise='per_step')),
        'sign_flip': lambda: Case('sign_flip', motion(), d.replaced(sign_flip=True)),
        'rest': lambda: Case('rest', motion(), d.replaced(
            rest_detection=True, initial_heading_sigma=0.05)),
        'lowpass': lambda: Case('lowpass', motion(), d.replaced(accel_lowpass_time_constant=0.5)),
        'adaptive': lambda: Case('adaptive', motion(), d.replaced(adaptive_external_accel=True)),
        'nis_gate': lambda: Case('nis_gate', motion(), d.replaced(accel_nis_gate=16.3)),
        'mag_gate': lambda: Case('mag_gate', motion(), d.replaced(**gate)),
        'fixed_reference': lambda: Case('fixed_reference', motion(), d.replaced(
            learn_magnetic_reference=False, magnetic_dip=1.0, magnetic_field_strength=5e-5,
            mag_norm_tolerance=0.1, mag_dip_tolerance=0.05)),
        'no_mag': lambda: Case('no_mag', first_unusable(motion()), d.replaced(
            use_mag=False, initial_heading_sigma=0.02)),
        'start_with_mag': lambda: Case('start_with_mag', first_unusable(motion()),
                                       d.replaced(initial_heading_sigma=0.05)),
        'no_tilt_degenerate': lambda: Case('no_tilt_degenerate', _no_tilt_then_degenerate(),
                                           ns=NodeSettings(free_fall_threshold=0.0)),
        'messy': lambda: Case('messy', messy(motion()), ns=NodeSettings()),
        'messy_rules': lambda: Case('messy_rules', messy(motion()), d.replaced(
            rest_detection=True, accel_nis_gate=30.0, adaptive_external_accel=True, **gate),
            rules),
        'nonfinite': lambda: Case('nonfinite', motion(), d.replaced(**gate)),
        'broad_yaml': lambda: Case('broad_yaml', motion(), *_settings(broad)),
        'auv_waves': lambda: Case('auv_waves', list(_bag(BAGS_DIR / 'auv_waves', 0, 1000)),
                                  *_settings(CONFIG_DIR / 'auv_waves.yaml')),
        'seed_reference': lambda: Case(
            'seed_reference', list(_bag(BAGS_DIR / 'seed_reference', 6000, 7200)),
            *_settings(CONFIG_DIR / 'seed_reference.yaml')),
        'seed_reference_flip': lambda: Case(
            'seed_reference_flip', list(_bag(BAGS_DIR / 'seed_reference', 13000, 14000)),
            *_settings(CONFIG_DIR / 'seed_reference.yaml', sign_flip=True,
                       a_matrix_block='zero')),
        'broad_rest': lambda: Case('broad_rest', list(_bag(BROAD_TRIAL, 0, 1200)),
                                   *_settings(broad)),
        'broad_fast': lambda: Case('broad_fast', list(_bag(BROAD_TRIAL, 20000, 21500)),
                                   *_settings(broad)),
    }
    return c


CASES = _cases()
BROAD_CASES = ('broad_rest', 'broad_fast')


def _nonfinite_events(case):
    """Return the indices of the first IMU event from 250 and the first MAG event from 330."""
    kinds = [m.kind for m in case.msgs]
    return (next(k for k in range(250, len(kinds)) if kinds[k] == layout.IMU),
            next(k for k in range(330, len(kinds)) if kinds[k] == layout.MAG))


# Injections of a non-finite covariance (the filter's "should not happen" path): before these
# events P[0, 0] = NaN in both the oracle and the reference.
INJECT = {'nonfinite': _nonfinite_events}


class Compared:
    """The outcome of comparing one case event by event (kept for the coverage guard)."""

    def __init__(self):
        self.reasons = set()
        self.branches = {}
        self.worst = {}
        self.error = None


_SF = {f.name: layout.STATE_F.slice(f.name) for f in layout.STATE_F.fields}
_SI = {f.name: layout.STATE_I.slice(f.name) for f in layout.STATE_I.fields}


def _field_at(block, j):
    return next(f.name for f in block.fields if block.slice(f.name).start <= j <
                block.slice(f.name).stop)


def check_state(f_row, i_row, theirs, where):
    """Assert the state rows equal the oracle's fields ``theirs`` (``oracle_fields``).

    Floats to ``TOL`` (fields in tesla: relative to the field's largest element; NIS
    ``NIS_TOL`` relative), NaN where the oracle has None; ints exactly.

    :returns: (NF,) the absolute differences (0 where the oracle has no value).
    """
    want = np.full(layout.STATE_F.size, np.nan)
    limit = np.full(layout.STATE_F.size, np.inf)
    for name, v in theirs.items():
        if name in _SI:
            mine = i_row[_SI[name]].tolist()
            assert mine == np.ravel(v).tolist(), f'{where}: {name} {mine} != {v}'
            continue
        sl = _SF[name]
        v = np.ravel(np.asarray(v, dtype=float))
        want[sl] = v
        if name in TESLA_FIELDS:
            limit[sl] = TOL * max(float(np.max(np.abs(np.nan_to_num(v)))), 1e-300)
        elif name.startswith('last_nis'):
            limit[sl] = NIS_TOL * np.maximum(1.0, np.abs(np.nan_to_num(v)))
        else:
            limit[sl] = TOL
    known = np.isfinite(limit)
    nan_mine, nan_want = np.isnan(f_row), np.isnan(want)
    bad = known & (nan_mine != nan_want)
    err = np.where(known & ~nan_want, np.abs(f_row - np.nan_to_num(want)), 0.0)
    bad |= err > limit
    if np.any(bad):
        j = int(np.flatnonzero(bad)[0])
        name = _field_at(layout.STATE_F, j)
        raise AssertionError(f'{where}: {name} reference {f_row[_SF[name]]} != oracle '
                             f'{want[_SF[name]]} (limit {limit[j]:.3g})')
    return err


def compare_to_oracle(case, inject=()):
    """Run ``case`` event by event in the reference and the oracle; assert equality."""
    out = Compared()
    fs, ns = case.fs, case.ns
    sw = layout.encode_switches([fs], ns)
    ru = layout.encode_rules(ns)
    pa = layout.encode_params([fs])
    co = layout.coefficients(pa, sw)
    st = layout.State(1)
    ref.reset(sw, ru, pa, co, st.f, st.i)
    ev = events(case.msgs)
    oracle = Oracle(fs, ns)
    reasons = np.zeros((1, 1), dtype=np.int16)
    rindex = np.zeros(1, dtype=np.int64)
    record = np.zeros((1, 1, layout.RECORD.size))
    rec = record[0, 0]
    rq, rc = layout.RECORD.slice('q'), layout.RECORD.slice('orientation_covariance')
    worst = np.zeros(layout.STATE_F.size)
    counters = st.i[0, _SI['counters']]
    ref.trace_branches(out.branches)
    try:
        for e, msg in enumerate(case.msgs):
            where = f'{case.name} event {e}'
            if e in inject:
                oracle.core.filter._P[0, 0] = math.nan
                st.P[0, 0, 0] = math.nan
            ref.run_events(sw, ru, pa, co, st.f, st.i, *(a[e:e + 1] for a in ev), reasons,
                           rindex, record, 0)
            code, est = oracle.step(msg)
            assert reasons[0, 0] == code, \
                f'{where}: outcome {layout.REASONS[reasons[0, 0]]} != {layout.REASONS[code]}'
            out.reasons.add(int(code))
            assert counters.tolist() == oracle_counters(oracle.core).tolist(), \
                f'{where}: counters {st.counter_dict()} != {oracle.core.counters}'
            err = check_state(st.f[0], st.i[0], oracle_fields(oracle.core), where)
            np.maximum(worst, err, out=worst)
            if msg.kind == layout.IMU:
                assert (est is None) == bool(np.isnan(rec[0])), f'{where}: estimate'
                if est is not None:
                    assert np.max(np.abs(rec[rq] - est.orientation)) <= TOL, where
                    assert np.max(np.abs(rec[rc] - est.orientation_covariance)) <= TOL, where
    finally:
        ref.trace_branches(None)
    out.reasons |= set(np.flatnonzero(counters).tolist())
    out.worst = {f.name: float(np.max(worst[_SF[f.name]])) for f in layout.STATE_F.fields}
    return out


@functools.lru_cache(maxsize=None)
def compared(name):
    """Return the ``Compared`` of case ``name`` (run once per session)."""
    case = CASES[name]()
    return compare_to_oracle(case, INJECT[name](case) if name in INJECT else ())


def _skip_without_broad(name):
    if name in BROAD_CASES and not BROAD_TRIAL.exists():
        pytest.skip('BROAD data not present (../shared/data/broad)')


@needs_oracle
@pytest.mark.parametrize('name', sorted(CASES))
def test_reference_equals_the_oracle_after_every_event(name):
    _skip_without_broad(name)
    res = compared(name)
    assert res.worst['q'] <= TOL and res.worst['P'] <= TOL
    assert len(res.reasons) >= 2


@needs_oracle
def test_coverage_guard_every_reason_and_both_sides_of_every_threshold():
    reasons, branches = set(), set()
    for name in CASES:
        if name in BROAD_CASES and not BROAD_TRIAL.exists():
            continue
        res = compared(name)
        reasons |= res.reasons
        branches |= set(res.branches)
    missing = [r for r in layout.REASONS if layout.REASON[r] not in reasons and
               r not in UNREACHABLE]
    assert not missing, f'reason codes never reached by the compared cases: {missing}'
    missing = [b for b in ref.BRANCHES if b not in branches]
    assert not missing, f'branches never reached by the compared cases: {missing}'
    assert not set(branches) - set(ref.BRANCHES)


# ----------------------------------------------------------------------------- batching


def _arrays(settings_list, ns):
    sw = layout.encode_switches(settings_list, ns)
    ru = layout.encode_rules(ns)
    pa = layout.encode_params(settings_list)
    co = layout.coefficients(pa, sw)
    st = layout.State(len(settings_list))
    ref.reset(sw, ru, pa, co, st.f, st.i)
    return sw, ru, pa, co, st


MIXED = [
    FilterSettings(rest_detection=True, accel_nis_gate=12.0, mag_norm_tolerance=0.05,
                   mag_disturbance_timeout=0.3),
    FilterSettings(rest_detection=True, rest_min_duration=0.2, accel_nis_gate=1e4,
                   mag_norm_tolerance=0.5, gravity=9.0),
    FilterSettings(rest_detection=True, rest_gyro_threshold=1e-4, accel_noise=0.01,
                   mag_dip_tolerance=0.02, initial_heading_sigma=0.05),
    FilterSettings(rest_detection=True, accel_nis_gate=3.0, gyro_noise=1e-2),
]


def test_mixed_sets_in_one_call_equal_the_sets_one_by_one():
    ns = NodeSettings(accel_rejection_threshold=0.5, use_message_covariance=True)
    msgs = messy(motion(500, seed=7))
    ev = events(msgs)
    n = len(msgs)
    sw, ru, pa, co, st = _arrays(MIXED, ns)
    reasons = np.zeros((n, len(MIXED)), dtype=np.int16)
    rindex = np.where(ev[0] == layout.IMU, np.cumsum(ev[0] == layout.IMU) - 1, -1)
    record = np.zeros((int(np.sum(ev[0] == layout.IMU)), len(MIXED), layout.RECORD.size))
    ref.run_events(sw, ru, pa, co, st.f, st.i, *ev, reasons, rindex, record, 0)
    # The sets take different branches in the same step (else this would prove nothing).
    differ = np.any(reasons != reasons[:, :1], axis=1)
    assert differ.sum() > 20
    assert len({tuple(r) for r in reasons[differ]}) > 3
    for k, fs in enumerate(MIXED):
        sw1, ru1, pa1, co1, st1 = _arrays([fs], ns)
        r1 = np.zeros((n, 1), dtype=np.int16)
        rec1 = np.zeros((record.shape[0], 1, layout.RECORD.size))
        ref.run_events(sw1, ru1, pa1, co1, st1.f, st1.i, *ev, r1, rindex, rec1, 0)
        assert np.array_equal(r1[:, 0], reasons[:, k])
        assert np.array_equal(st1.f[0], st.f[k], equal_nan=True)
        assert np.array_equal(st1.i[0], st.i[k])
        assert np.array_equal(rec1[:, 0], record[:, k], equal_nan=True)


def test_state_transfer_k_events_then_a_copy_continues_as_one_run():
    ns = NodeSettings(use_message_covariance=True)
    settings = [FilterSettings(rest_detection=True, adaptive_external_accel=True,
                               mag_norm_tolerance=0.05, mag_reference_time_constant=2.0)]
    msgs = messy(motion(500, seed=9))
    ev = events(msgs)
    n = len(msgs)
    sw, ru, pa, co, whole = _arrays(settings, ns)
    r_whole = np.zeros((n, 1), dtype=np.int16)
    ref.run_events(sw, ru, pa, co, whole.f, whole.i, *ev, r_whole, None, None, 0)
    for k in (1, 37, 300, n - 5):
        _, _, _, _, first = _arrays(settings, ns)
        r = np.zeros((n, 1), dtype=np.int16)
        ref.run_events(sw, ru, pa, co, first.f, first.i, *(a[:k] for a in ev), r[:k], None,
                       None, 0)
        resumed = first.copy()
        first.f[:] = np.nan  # the copy must not share memory with the original
        ref.run_events(sw, ru, pa, co, resumed.f, resumed.i, *(a[k:] for a in ev), r[k:],
                       None, None, 0)
        assert np.array_equal(resumed.f, whole.f, equal_nan=True)
        assert np.array_equal(resumed.i, whole.i)
        assert np.array_equal(r, r_whole)


def test_record_q_mode_and_nan_rows_for_events_without_an_estimate():
    ns = NodeSettings()
    msgs = messy(motion(200, seed=2))
    ev = events(msgs)
    imu = np.flatnonzero(ev[0] == layout.IMU)
    rindex = np.full(len(msgs), -1, dtype=np.int64)
    rindex[imu] = np.arange(len(imu))
    out = {}
    for mode, block in ((0, layout.RECORD), (1, layout.RECORD_Q)):
        sw, ru, pa, co, st = _arrays([FilterSettings()], ns)
        reasons = np.zeros((len(msgs), 1), dtype=np.int16)
        rec = np.zeros((len(imu), 1, block.size))
        ref.run_events(sw, ru, pa, co, st.f, st.i, *ev, reasons, rindex, rec, mode)
        out[mode] = rec
    yielded = ~np.isnan(out[1][:, 0, 0])
    assert 0 < yielded.sum() < len(imu)
    assert np.array_equal(out[0][:, 0, 0:4], out[1][:, 0], equal_nan=True)
    assert np.all(np.isnan(out[0][~yielded]))


def test_bad_arguments_are_clear_errors():
    sw, ru, pa, co, st = _arrays([FilterSettings()], NodeSettings())
    ev = events(motion(4, mag_every=0))
    with pytest.raises(ValueError, match='state_f'):
        ref.run_events(sw, ru, pa, co, st.f[:, :5], st.i, *ev, None, None, None, 0)
    with pytest.raises(ValueError, match='params'):
        ref.reset(sw, ru, pa[:, :3], co, st.f, st.i)
    with pytest.raises(ValueError, match='values'):
        ref.run_events(sw, ru, pa, co, st.f, st.i, ev[0], ev[1], ev[2][:, :3], ev[3], ev[4],
                       None, None, None, 0)
    with pytest.raises(ValueError, match='record_index'):
        ref.run_events(sw, ru, pa, co, st.f, st.i, *ev, None, None, np.zeros((4, 1, 4)), 1)


def test_constants_equal_the_oracles():
    from estimator import core, ekf
    assert (ref.PLAUSIBLE_GYRO, ref.PLAUSIBLE_ACCEL, ref.PLAUSIBLE_MAG) == (
        core.PLAUSIBLE_GYRO, core.PLAUSIBLE_ACCEL, core.PLAUSIBLE_MAG)
    assert (ref.SMALL_ANGLE, ref.MIN_HORIZONTAL_FRACTION, ref.EXTERNAL_ACCEL_WINDOW) == (
        ekf._SMALL_ANGLE, ekf._MIN_HORIZONTAL_FRACTION, ekf._EXTERNAL_ACCEL_WINDOW)
