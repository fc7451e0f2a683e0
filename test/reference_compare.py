"""The comparison of the numpy reference with the compiled kernel, event by event.

Each case of ``CASES`` (settings and a recording of ``reference_cases``) runs once per test
session through the reference one event at a time; after every event the reference's state is
compared with the kernel's (run in lockstep on its own copy of the state): every field, the
event's outcome and the estimate. ``test_reference_kernel`` asserts the comparison and that the
cases reached every reason code and both sides of every threshold (``reference.BRANCHES``).
"""

import functools
import math

from conftest import BAGS_DIR, BROAD_DIR, CONFIG_DIR
import numpy as np
from reference_cases import bag_messages, Case, events, first_unusable, messy, motion, Msg

from estimator.filter import layout, reference as ref
from estimator.params import load_settings
from estimator.settings import FilterSettings, NodeSettings

try:
    from estimator.filter import _kernel as KERNEL
except ImportError:  # not built: the kernel comparison is skipped
    KERNEL = None

TOL = 1e-12
# The NIS z^T S^-1 z carries the condition number of S (along gravity S is little more than
# R): relative to max(1, NIS).
NIS_TOL = 1e-10
TESLA_FIELDS = ('mag_strength', 'mag_ref', 'pending_mag')
# Reasons no event can produce: the core checks every value's finiteness before the filter
# sees it (accel_non_finite, mag_non_finite), and 'reset' is counted by a facade's reset().
UNREACHABLE = ('accel_non_finite', 'mag_non_finite', 'reset')
BROAD_TRIAL = BROAD_DIR / '07_undisturbed_fast_rotation_B'
BROAD_CASES = ('broad_rest', 'broad_fast')


def _settings(path, **changes):
    fs, ns = load_settings([str(path)])
    # Without accel_external_gain, which the oracle (estimator.ekf) has not: test_accel_model
    # checks the kernel against the reference on it.
    return fs.replaced(**{'accel_external_gain': 0.0, **changes}), ns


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


def _gaps():
    """Return a recording with IMU gaps: bridged (at rest), inconsistent, too long.

    With ``max_dt`` 0.1 s and ``max_gap`` 2 s: 0.16 s dropped at rest (bridged), the 0.5-s
    spin dropped (the prior is off by ~2.7 rad: its accelerometer NIS re-initialises), and
    the last 50 samples 3 s later (re-initialised: longer than ``max_gap``).
    """
    msgs = motion(400, seed=6)
    imu = [k for k, m in enumerate(msgs) if m.kind == layout.IMU]
    drop = set(range(imu[100], imu[116])) | set(range(imu[150], imu[200]))
    out = [m for k, m in enumerate(msgs) if k not in drop]
    k = [j for j, m in enumerate(out) if m.kind == layout.IMU][-50]
    return out[:k] + [Msg(m.kind, m.t + 3_000_000_000, m.v) for m in out[k:]]


def _cases():
    """Return ``{name: (case factory)}``; factories make the recordings on demand."""
    d = FilterSettings()
    # max_gap 0: its 2-s gap re-initialises (as before the gap policy; 'messy' bridges it):
    # bridged, Suh's R_external reaches ~60 (m/s^2)^2 and its eigen-decomposition's rounding
    # passes the absolute 1e-12 of the oracle comparison.
    rules = NodeSettings(max_accel=50.0, max_gyro_rate=30.0, accel_rejection_threshold=3.0,
                         use_message_covariance=True, max_gap=0.0)
    gate = dict(mag_norm_tolerance=0.05, mag_dip_tolerance=0.1, mag_reference_time_constant=2.0,
                mag_disturbance_timeout=0.3)
    broad = CONFIG_DIR / 'broad.yaml'
    c = {
        'defaults': lambda: Case('defaults', motion(), d),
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
        'gaps': lambda: Case('gaps', _gaps(), ns=NodeSettings(max_dt=0.1, max_gap=2.0)),
        'gaps_suh3': lambda: Case('gaps_suh3', _gaps(), d.replaced(integrator='suh3'),
                                  NodeSettings(max_dt=0.1, max_gap=2.0)),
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


def _nonfinite_events(case):
    """Return the indices of the first IMU event from 250 and the first MAG event from 330."""
    kinds = [m.kind for m in case.msgs]
    return (next(k for k in range(250, len(kinds)) if kinds[k] == layout.IMU),
            next(k for k in range(330, len(kinds)) if kinds[k] == layout.MAG))


# Injections of a non-finite covariance (the filter's "should not happen" path): before these
# events P[0, 0] = NaN in both the reference and the kernel.
INJECT = {'nonfinite': _nonfinite_events}


def arrays(settings_list, ns):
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


_SF = {f.name: layout.STATE_F.slice(f.name) for f in layout.STATE_F.fields}
_SI = {f.name: layout.STATE_I.slice(f.name) for f in layout.STATE_I.fields}


def _field_at(block, j):
    return next(f.name for f in block.fields if block.slice(f.name).start <= j <
                block.slice(f.name).stop)


_LIMIT_ABS = np.full(layout.STATE_F.size, TOL)
_NIS = np.zeros(layout.STATE_F.size, dtype=bool)
for _name in ('last_nis_accel', 'last_nis_mag'):
    _NIS[layout.STATE_F.slice(_name)] = True
# Fields that may grow far beyond 1 (the adaptive external-acceleration covariance reaches
# ~100 (m/s^2)^2 in a strong burst): TOL relative to max(1, |value|).
_RELATIVE = np.zeros(layout.STATE_F.size, dtype=bool)
_RELATIVE[layout.STATE_F.slice('R_external')] = True


def check_states(f_ref, i_ref, f_k, i_k, where):
    """Assert two (M, NF) / (M, NI) states agree (see the module docstring)."""
    if not np.array_equal(i_ref, i_k):
        k, j = np.argwhere(i_ref != i_k)[0]
        name = _field_at(layout.STATE_I, j)
        raise AssertionError(f'{where} set {k}: {name} reference {i_ref[k, j]} != kernel '
                             f'{i_k[k, j]}')
    nan_r, nan_k = np.isnan(f_ref), np.isnan(f_k)
    err = np.where(nan_r | nan_k, 0.0, np.abs(f_ref - f_k))
    scale = np.abs(np.where(nan_r, 0.0, f_ref))
    limit = np.where(_NIS, NIS_TOL * np.maximum(1.0, scale),
                     np.where(_RELATIVE, TOL * np.maximum(1.0, scale), _LIMIT_ABS))
    # Fields in tesla: relative to the field's scale (|m| ~ 5e-5 T), not per element.
    for name in TESLA_FIELDS:
        sl = layout.STATE_F.slice(name)
        limit[:, sl] = TOL * np.max(scale[:, sl], axis=1, keepdims=True)
    bad = (nan_r != nan_k) | (err > limit)
    if np.any(bad):
        k, j = np.argwhere(bad)[0]
        name = _field_at(layout.STATE_F, j)
        sl = layout.STATE_F.slice(name)
        raise AssertionError(f'{where} set {k}: {name} reference {f_ref[k, sl]} != kernel '
                             f'{f_k[k, sl]}')
    return err


class Side:
    """The comparison of a case with the kernel.

    :param ran: False when the kernel is not built.
    :param error: the first difference found (an ``AssertionError`` text), or None.
    :param reasons: the outcome and counted reason codes reached while it was compared.
    :param worst: (NF,) the largest absolute difference of each state float.
    """

    def __init__(self, ran):
        self.ran = ran
        self.error = None
        self.reasons = set()
        self.worst = np.zeros(layout.STATE_F.size)
        self.events = 0


class Run:
    """The reference's run of one case, its comparison ``kernel`` and the branches reached."""

    def __init__(self):
        self.kernel = Side(KERNEL is not None)
        self.branches = {}


def _compare_kernel(side, st, kst, reasons, k_reasons, rec, k_rec, is_imu, where):
    assert reasons[0, 0] == k_reasons[0, 0], (
        f'{where}: outcome {layout.REASONS[reasons[0, 0]]} != kernel '
        f'{layout.REASONS[k_reasons[0, 0]]}')
    side.reasons.add(int(reasons[0, 0]))
    np.maximum(side.worst, check_states(st.f, st.i, kst.f, kst.i, where)[0], out=side.worst)
    if is_imu:
        a, b = rec, k_rec
        assert np.array_equal(np.isnan(a), np.isnan(b)), f'{where}: record'
        ok = ~np.isnan(a)
        assert np.all(np.abs(a[ok] - b[ok]) <= NIS_TOL * np.maximum(1.0, np.abs(a[ok]))), \
            f'{where}: record {a} != kernel {b}'
    side.events += 1


@functools.lru_cache(maxsize=None)
def run_case(name):
    """Run case ``name`` once: the reference event by event, compared with the kernel.

    The first difference is kept in ``kernel.error`` and ends the comparison (the reference
    carries on: its branches are still traced).
    """
    case = CASES[name]()
    inject = INJECT[name](case) if name in INJECT else ()
    out = Run()
    sw, ru, pa, co, st = arrays([case.fs], case.ns)
    kst = layout.State(1)
    if out.kernel.ran:
        KERNEL.reset(sw, ru, pa, co, kst.f, kst.i)
        check_states(st.f, st.i, kst.f, kst.i, f'{name}: after reset')
    ev = events(case.msgs)
    reasons, k_reasons = np.zeros((1, 1), dtype=np.int16), np.zeros((1, 1), dtype=np.int16)
    rindex = np.zeros(1, dtype=np.int64)
    record, k_record = np.zeros((1, 1, layout.RECORD.size)), np.zeros((1, 1, layout.RECORD.size))
    kernel_on = out.kernel.ran
    ref.trace_branches(out.branches)
    try:
        for e, msg in enumerate(case.msgs):
            where = f'{name} event {e}'
            one = tuple(a[e:e + 1] for a in ev)
            if e in inject:
                st.P[0, 0, 0] = kst.P[0, 0, 0] = math.nan
            ref.run_events(sw, ru, pa, co, st.f, st.i, *one, reasons, rindex, record, 0)
            if kernel_on:
                KERNEL.run_events(sw, ru, pa, co, kst.f, kst.i, *one, k_reasons, rindex,
                                  k_record, 0)
                try:
                    _compare_kernel(out.kernel, st, kst, reasons, k_reasons, record[0, 0],
                                    k_record[0, 0], msg.kind == layout.IMU, where)
                except AssertionError as err:
                    out.kernel.error, kernel_on = str(err), False
    finally:
        ref.trace_branches(None)
    if out.kernel.ran and out.kernel.error is None:
        out.kernel.reasons |= set(np.flatnonzero(st.counters[0]).tolist())
    return out


def check_side(side, name):
    """Assert a case's comparison ``side`` found no difference and compared every event."""
    assert side.error is None, side.error
    assert side.events == len(CASES[name]().msgs)
    q, p = layout.STATE_F.slice('q'), layout.STATE_F.slice('P')
    assert side.worst[q].max() <= TOL and side.worst[p].max() <= TOL
    assert len(side.reasons) >= 2


def check_coverage(names):
    """Assert the comparisons reached every reason code and both sides of every threshold.

    :param names: the cases to gather over.
    """
    sides = 'kernel'
    reached, branches = set(), set()
    for name in names:
        run = run_case(name)
        side = run.kernel
        assert side.error is None, side.error
        reached |= side.reasons
        branches |= set(run.branches)
    missing = [r for r in layout.REASONS if layout.REASON[r] not in reached and
               r not in UNREACHABLE]
    assert not missing, f'reason codes never reached in the {sides} comparison: {missing}'
    missing = [b for b in ref.BRANCHES if b not in branches]
    assert not missing, f'branches never reached in the {sides} comparison: {missing}'
    assert not branches - set(ref.BRANCHES)
