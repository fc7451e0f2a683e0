"""The compiled kernel equals AttitudeEKF driven by EstimatorCore, after every event.

The oracle is the filter as it was before the kernel: ``EstimatorCore``'s input rules in
Python (``python_core.PythonCore``) driving ``AttitudeEKF``, fed duck-typed messages made from
the same event arrays. After every event the kernel's q, P and
biases agree to 1e-12, every other state field (timers, low-passes, reference, flags) to
round-off, the counters exactly, and the event's outcome is the last reason the core counted.
"""

from functools import lru_cache
import math
from types import SimpleNamespace

from conftest import BAGS_DIR, BROAD_DIR, CONFIG_DIR
import numpy as np
import pytest

from estimator import batched
from estimator.filter import layout
from estimator.filter.kernel import covariance_flags, Events, KernelFilter
from estimator.params import load_settings
from estimator.settings import FilterSettings, NodeSettings
from python_core import PythonCore

TOL = 1e-12          # q, P, biases
STATE_TOL = 1e-10    # the other state fields (timers, low-passes, reference), relative


# --------------------------------------------------------------------- the oracle


def _stamp(t):
    return SimpleNamespace(sec=int(t) // 1_000_000_000, nanosec=int(t) % 1_000_000_000)


def _vec(v):
    return SimpleNamespace(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _message(events, e):
    """Return event ``e`` as a duck-typed Imu or MagneticField message."""
    t = int(events.stamps[e])
    v = events.values[e]
    fl = int(events.flags[e])
    cov = list(events.covs[e]) if events.covs is not None else [0.0] * 9
    header = SimpleNamespace(stamp=_stamp(t), frame_id='imu')
    if events.kinds[e] == layout.IMU:
        gyro_cov = [-1.0] + [0.0] * 8 if fl & layout.FLAG_NO_GYRO else [0.0] * 9
        accel_cov = [-1.0] + [0.0] * 8 if fl & layout.FLAG_NO_ACCEL else cov
        return SimpleNamespace(header=header, angular_velocity=_vec(v[0:3]),
                               linear_acceleration=_vec(v[3:6]),
                               angular_velocity_covariance=gyro_cov,
                               linear_acceleration_covariance=accel_cov)
    return SimpleNamespace(header=header, magnetic_field=_vec(v[0:3]),
                           magnetic_field_covariance=cov)


def _nan(x):
    return float('nan') if x is None else float(x)


def _arr3(v):
    return np.full(3, np.nan) if v is None else np.asarray(v, dtype=float)


def _oracle_fields(core):
    """Return the oracle's state as {layout field: value}, for the fields both have."""
    f = core.filter
    lp_gyro = f._lp_gyro
    mw = f._mw
    return {
        'q': f.q, 'gyro_bias': f.gyro_bias, 'accel_bias': f.accel_bias, 'P': f.P,
        'initialized': int(f.initialized), 'heading_aligned': int(f.heading_aligned),
        'time': f._time, 'rest_time': f._rest_time, 'at_rest': int(f._at_rest),
        'rest_gyro_ok': int(f._rest_gyro_ok), 'has_lp_gyro': int(lp_gyro is not None),
        'lp_gyro': np.full(3, np.nan) if lp_gyro is None else np.array(lp_gyro),
        'n_innovations': f._n_innovations, 'external_accel': int(f._external_accel),
        'R_external': f._R_external,
        'mag_strength': _nan(f._mag_strength), 'mag_dip': _nan(f._mag_dip),
        'mag_ref': np.full(3, np.nan) if mw is None else np.array(mw),
        'mag_disturbed': int(f._mag_disturbed),
        'mag_disturbed_since': _nan(f._mag_disturbed_since),
        'last_mag_time': _nan(f._last_mag_time),
        'mag_reference_samples': f._mag_reference_samples,
        'skipped_nis': f._skipped['accel_nis_gate'],
        'skipped_mag_disturbed': f._skipped['mag_disturbed'],
        'zero_rate_updates': f.zero_rate_updates,
        'external_accel_updates': f.external_accel_updates,
        'mag_reference_renewals': f.mag_reference_renewals,
        'last_dt': core.last_dt, 'last_nis_accel': core.last_nis_accel,
        'last_nis_mag': core.last_nis_mag, 'imu_count': core.imu_count,
        'mag_count': core.mag_count,
        'has_last_imu': int(core._last_imu_ns is not None),
        'lp_accel': _arr3(f._lp_accel), 'accel_world_lp': _arr3(f._accel_world_lp),
        'last_accel_time': _nan(f._last_accel_time), 'innovations': f._innovations,
        'has_gyro_prev': int(f._gyro_prev is not None), 'gyro_prev': _arr3(f._gyro_prev),
        'has_pending_mag': int(core._pending_mag is not None),
        'pending_mag': _arr3(core._pending_mag),
        'last_imu_ns': core._last_imu_ns if core._last_imu_ns is not None else None,
    }


_ORACLE_NAMES = ('q', 'gyro_bias', 'accel_bias', 'P', 'initialized', 'heading_aligned', 'time',
                 'rest_time', 'at_rest', 'rest_gyro_ok', 'has_lp_gyro', 'lp_gyro',
                 'n_innovations', 'external_accel', 'R_external', 'mag_strength', 'mag_dip',
                 'mag_ref', 'mag_disturbed', 'mag_disturbed_since', 'last_mag_time',
                 'mag_reference_samples', 'skipped_nis', 'skipped_mag_disturbed',
                 'zero_rate_updates', 'external_accel_updates', 'mag_reference_renewals',
                 'last_dt', 'last_nis_accel', 'last_nis_mag', 'imu_count', 'mag_count',
                 'has_last_imu', 'last_imu_ns', 'lp_accel', 'accel_world_lp',
                 'last_accel_time', 'innovations', 'has_gyro_prev', 'gyro_prev',
                 'has_pending_mag', 'pending_mag')
# Fields compared only while their flag is set (undefined otherwise).
_VALID_WHEN = {'lp_gyro': 'has_lp_gyro', 'lp_accel': 'initialized',
               'accel_world_lp': 'initialized', 'gyro_prev': 'has_gyro_prev',
               'pending_mag': 'has_pending_mag'}


@lru_cache(maxsize=None)
def _compare_plan(valid):
    """Return the compared fields as (name, block, flat indices, tolerance) rows.

    :param valid: the names of _VALID_WHEN whose flag is set.
    """
    rows = []
    for name in _ORACLE_NAMES:
        if name == 'last_imu_ns' or (name in _VALID_WHEN and name not in valid):
            continue
        block = layout.STATE_F if name in layout.STATE_F.by_name else layout.STATE_I
        sl = block.slice(name)
        tol = TOL if name in ('q', 'gyro_bias', 'accel_bias', 'P') else STATE_TOL
        rows.append((name, block is layout.STATE_F, np.arange(sl.start, sl.stop), tol))
    return rows


def _flatten(ref, state):
    """Return (oracle values, kernel values, tolerances, names) as flat arrays."""
    plan = _compare_plan(frozenset(k for k, flag in _VALID_WHEN.items() if ref[flag]))
    want = np.concatenate([np.asarray(ref[n], dtype=float).ravel() for n, _, _, _ in plan])
    got = np.concatenate([(state.f[0] if is_f else state.i[0].astype(float))[idx]
                          for _, is_f, idx, _ in plan])
    tol = np.concatenate([np.full(len(idx), t) for _, _, idx, t in plan])
    names = [n for n, _, idx, _ in plan for _ in idx]
    return want, got, tol, names


def _close_vec(a, b, tol):
    """Return elementwise: both NaN, or |a - b| <= tol max(1, |b|)."""
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    with np.errstate(invalid='ignore'):
        ok = np.abs(a - b) <= tol * np.maximum(1.0, np.abs(b))
    return np.where(nan_a | nan_b, nan_a & nan_b, ok)


def _close(a, b, tol):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    same_nan = np.isnan(a) == np.isnan(b)
    diff = np.where(np.isnan(a) | np.isnan(b), 0.0, np.abs(a - b))
    scale = np.maximum(1.0, np.abs(np.nan_to_num(b)))
    return bool(np.all(same_nan) and np.all(diff <= tol * scale))


class _Oracle:
    """An EstimatorCore that remembers the last reason counted per message."""

    def __init__(self, fs, ns):
        self.core = PythonCore(fs, ns)
        self.last = None
        count = self.core._count

        def counting(reason, now_ns=None, detail=''):
            self.last = reason
            count(reason, now_ns, detail)
        self.core._count = counting

    def feed(self, events, e):
        """Process event ``e``; return (outcome name, yielded an estimate)."""
        self.last = None
        msg = _message(events, e)
        if events.kinds[e] == layout.IMU:
            was = self.core.filter.initialized
            est = self.core.on_imu(msg)
            if self.last is not None:
                return self.last, est is not None
            return ('ok' if was else 'initialized'), est is not None
        was_init = self.core.filter.initialized
        res_before = self.core.filter.last_mag_update
        self.core.on_mag(msg)
        if self.last is not None:
            return self.last, False
        if not was_init:
            return 'mag_pending', False
        if not self.core.filter.settings.use_mag:
            return 'mag_disabled', False
        res = self.core.filter.last_mag_update
        if res is not None and res is not res_before and res.reason == 'heading_aligned':
            return 'heading_aligned', False
        return 'ok', False


def check_events(events, fs, ns=None, inject_at=None, inject=None):
    """Run both over ``events`` one at a time and compare after every event.

    :param inject: ``f(ekf, state)`` called on both before event ``inject_at`` to put the same
        (unusual) values into the oracle's filter and the kernel's state.
    :returns: ``{reason: count}`` of the outcomes seen (for coverage assertions).
    """
    ns = ns if ns is not None else NodeSettings()
    # The oracle has the NIS gate, not its timeout nor accel_external_gain (test_accel_model).
    fs = fs.replaced(accel_gate_timeout=0.0, accel_external_gain=0.0)
    oracle = _Oracle(fs, ns)
    kf = KernelFilter([fs], ns)
    seen = {}
    for e in range(len(events)):
        if e == inject_at:
            inject(oracle.core.filter, kf.state)
        want, est = oracle.feed(events, e)
        res = kf.run(events.slice(e, e + 1), reasons=True, record='imu')
        got = layout.REASONS[int(res.reasons[0, 0])]
        seen[want] = seen.get(want, 0) + 1
        where = f'event {e} (kind {events.kinds[e]}, want {want}, got {got})'
        assert got == want, where
        assert kf.counters() == oracle.core.counters, where
        if events.kinds[e] == layout.IMU:
            rec = res.record[0, 0]
            assert np.isnan(rec[0]) != est, where
        ref = _oracle_fields(oracle.core)
        if ref['last_imu_ns'] is not None:
            assert int(kf.state.last_imu_ns[0]) == ref['last_imu_ns'], where
        want_v, got_v, tol, names = _flatten(ref, kf.state)
        bad = ~_close_vec(got_v, want_v, tol)
        assert not np.any(bad), f'{where}: ' + ', '.join(
            f'{names[j]} {got_v[j]!r} != {want_v[j]!r}' for j in np.flatnonzero(bad)[:5])
    return seen


# --------------------------------------------------------------------- inputs


@lru_cache(maxsize=None)
def _bag(name):
    a = batched.load_arrays(BAGS_DIR / name)
    return a.kinds, a.stamps_ns, a.values


def bag_events(name, n):
    kinds, stamps, values = _bag(name)
    return Events.from_arrays(kinds[:n], stamps[:n], values[:n])


def synthetic_events(n_imu=600, rate=50.0, seed=0, mag_every=2, field=(2e-5, 0.0, -4e-5)):
    """Return a short recording: gently rotating body, gravity plus noise, a magnetometer."""
    rng = np.random.default_rng(seed)
    rows = []
    t0 = 1_000_000_000
    dt_ns = int(1e9 / rate)
    angle = 0.0
    for k in range(n_imu):
        t = t0 + k * dt_ns
        w = np.array([0.2 * math.sin(0.05 * k), 0.1 * math.cos(0.03 * k), 0.3]) + \
            rng.normal(0, 1e-3, 3)
        if k % 200 >= 150:                        # fast turns: F's closed form, not its series
            w *= 12.0
        elif k % 200 >= 120:                      # almost still: the step's sinc series
            w *= 1e-3
        angle += w[2] / rate
        c, s = math.cos(angle), math.sin(angle)
        acc = np.array([0.3 * math.sin(0.02 * k), -0.2, 9.80665]) + rng.normal(0, 0.05, 3)
        rows.append((layout.IMU, t, np.concatenate([w, acc])))
        if k % mag_every == 0:
            m = np.array([c * field[0], -s * field[0], field[2]]) + rng.normal(0, 2e-7, 3)
            rows.append((layout.MAG, t + dt_ns // 3, np.concatenate([m, np.zeros(3)])))
    kinds = np.array([r[0] for r in rows])
    stamps = np.array([r[1] for r in rows])
    values = np.array([r[2] for r in rows])
    return Events.from_arrays(kinds, stamps, values)


def messy_events():
    """Return a recording with NaN, duplicate/backward stamps, a gap, zero accel, a spike."""
    ev = synthetic_events(n_imu=400, seed=3)
    kinds, stamps, values = ev.kinds.copy(), ev.stamps.copy(), ev.values.copy()
    flags = np.zeros(len(kinds), dtype=np.int32)
    imu = np.flatnonzero(kinds == layout.IMU)
    mag = np.flatnonzero(kinds == layout.MAG)
    values[imu[0], 3:6] = 0.0                     # zero accelerometer: no tilt
    values[imu[1], 3:6] = [0.1, 0.0, 0.2]         # free fall at the start: no tilt
    values[imu[20], 0] = np.nan                   # NaN gyro
    values[imu[21], 4] = np.inf                   # inf accel
    values[imu[22], 0] = 5e3                      # implausible
    stamps[imu[30]] = stamps[imu[29]]             # duplicate stamp
    stamps[imu[40]] = stamps[imu[38]] - 1000      # backward (out of order)
    stamps[imu[50]] = 0                           # zero stamp
    flags[imu[60]] = layout.FLAG_NO_GYRO
    flags[imu[61]] = layout.FLAG_NO_ACCEL
    values[imu[62], 3:6] = 0.0                    # zero accel: free fall
    values[imu[63], 3:6] = [0.0, 30.0, 9.8]       # off gravity (with the rule on)
    values[imu[64], 3] = 200.0                    # saturated (with max_accel)
    values[imu[65], 0] = 40.0                     # gyro saturated
    stamps[imu[100]:] += 3_000_000_000            # a gap > max_dt
    stamps[mag[mag > imu[100]]] += 3_000_000_000
    stamps[imu[200]:] -= 5_000_000_000            # a time jump back
    stamps[mag[mag > imu[200]]] -= 5_000_000_000
    values[mag[10], 0:3] = [1e-3, 0.0, 0.0]       # a magnetometer spike
    values[mag[11], 1] = np.nan
    values[mag[12], 0:3] = 2.0                    # implausible field
    stamps[mag[13]] = 0
    stamps[mag[14]] -= 500_000_000                # stale
    values[mag[20]:mag[20] + 1, 0:3] = 0.0        # zero field
    # a filter that yields a non-finite state: an accel far beyond anything, but plausible
    return Events.from_arrays(kinds, stamps, values, flags)


# --------------------------------------------------------------------- tests


def test_defaults_on_a_synthetic_recording():
    assert set(_oracle_fields(PythonCore())) == set(_ORACLE_NAMES)
    # The recording's accelerometer ignores its rotation: the default NIS gate would reject
    # a third of it (test_accel_model has the gate).
    seen = check_events(synthetic_events(), FilterSettings(accel_nis_gate=0.0))
    assert seen['ok'] > 500 and seen['initialized'] == 1 and seen['heading_aligned'] == 1


@pytest.mark.parametrize('frame', ['enu', 'ned', 'nwu'])
def test_each_world_frame(frame):
    check_events(synthetic_events(n_imu=300), FilterSettings(world_frame=frame))


@pytest.mark.parametrize('changes', [
    {'integrator': 'suh3'}, {'gyro_step_rate': 'latest'}, {'a_matrix_block': 'zero'},
    {'process_noise': 'per_step'}, {'sign_flip': True}, {'use_mag': False},
    {'learn_magnetic_reference': False, 'magnetic_dip': 1.1, 'magnetic_field_strength': 4.5e-5},
    {'initial_heading_sigma': 0.1},
])
def test_each_model_choice(changes):
    check_events(synthetic_events(n_imu=300), FilterSettings(**changes))


def test_rest_detection_and_zero_rate_updates():
    ev = synthetic_events(n_imu=600, seed=1)
    v = ev.values.copy()
    imu = ev.kinds == layout.IMU
    v[imu, 0:3] = 0.01 + np.random.default_rng(5).normal(0, 1e-4, (imu.sum(), 3))
    ev = Events.from_arrays(ev.kinds, ev.stamps, v)
    fs = FilterSettings(rest_detection=True, rest_min_duration=0.5)
    check_events(ev, fs)
    kf = KernelFilter([fs])
    kf.run(ev)
    assert kf.state.zero_rate_updates[0] > 100


def test_lowpass_adaptive_and_nis_gate():
    fs = FilterSettings(accel_lowpass_time_constant=0.05, adaptive_external_accel=True,
                        external_accel_gamma=0.01, accel_nis_gate=3.0)
    ev = synthetic_events(n_imu=500, seed=2)
    v = ev.values.copy()
    imu = np.flatnonzero(ev.kinds == layout.IMU)
    v[imu[200:260], 3] += 3.0                     # an external acceleration
    ev = Events.from_arrays(ev.kinds, ev.stamps, v)
    seen = check_events(ev, fs)
    assert seen.get('accel_nis_gate', 0) > 0
    kf = KernelFilter([fs])
    kf.run(ev)
    assert kf.state.external_accel_updates[0] > 0


def test_mag_gates_learning_and_timeout():
    fs = FilterSettings(mag_norm_tolerance=0.1, mag_dip_tolerance=0.1,
                        mag_reference_time_constant=5.0, mag_disturbance_timeout=1.0)
    ev = synthetic_events(n_imu=500, seed=4, mag_every=1)
    v = ev.values.copy()
    mag = np.flatnonzero(ev.kinds == layout.MAG)
    v[mag[150:]] *= 1.5                           # a lasting disturbance: renewed
    ev = Events.from_arrays(ev.kinds, ev.stamps, v)
    seen = check_events(ev, fs)
    assert seen.get('mag_disturbed', 0) > 10
    kf = KernelFilter([fs])
    kf.run(ev)
    assert kf.state.mag_reference_renewals[0] >= 1


def test_messy_input_with_every_rule_on():
    ns = NodeSettings(max_accel=150.0, max_gyro_rate=30.0, accel_rejection_threshold=5.0)
    seen = check_events(messy_events(), FilterSettings(), ns)
    for reason in ('imu_no_tilt', 'imu_nonfinite', 'imu_implausible', 'imu_duplicate_stamp',
                   'imu_out_of_order', 'imu_zero_stamp', 'imu_no_gyro', 'accel_not_provided',
                   'accel_free_fall', 'accel_off_gravity', 'accel_saturated', 'gyro_saturated',
                   'imu_gap', 'time_jump_back', 'mag_nonfinite', 'mag_implausible',
                   'mag_zero_stamp', 'mag_stale', 'mag_pending'):
        assert seen.get(reason, 0) > 0, reason


def test_message_covariances():
    ev = synthetic_events(n_imu=200, seed=6)
    n = len(ev)
    covs = np.zeros((n, 9))
    covs[:, [0, 4, 8]] = 0.01
    mag = ev.kinds == layout.MAG
    covs[mag] = 0.0
    covs[mag, 0] = covs[mag, 4] = covs[mag, 8] = 1e-12
    covs[10, 1] = 5.0                             # asymmetric: invalid
    covs[11, 0] = np.nan                          # invalid
    covs[12] = 0.0                                # unknown: configured noise
    covs[13, 0] = -2.0                            # not positive definite
    flags, r = covariance_flags(covs)
    assert flags[10] == flags[11] == flags[13] == layout.FLAG_COV_INVALID and flags[12] == 0
    ev = Events.from_arrays(ev.kinds, ev.stamps, ev.values, flags, r)
    # the oracle reads the raw covariance; give it the same (symmetric where valid)
    raw = covs.copy()
    ok = flags == layout.FLAG_COV_GIVEN
    raw[ok] = r[ok]
    oracle_ev = Events(ev.kinds, ev.stamps, ev.values, ev.flags, raw)
    ns = NodeSettings(use_message_covariance=True)
    seen = _check_pair(oracle_ev, ev, FilterSettings(), ns)
    assert seen.get('accel_cov_invalid', 0) + seen.get('mag_cov_invalid', 0) >= 3


def _check_pair(oracle_events, kernel_events, fs, ns):
    """check_events with the oracle fed raw covariances and the kernel the pre-pass ones."""
    fs = fs.replaced(accel_gate_timeout=0.0, accel_external_gain=0.0)  # as check_events
    oracle = _Oracle(fs, ns)
    kf = KernelFilter([fs], ns)
    seen = {}
    for e in range(len(kernel_events)):
        want, _ = oracle.feed(oracle_events, e)
        res = kf.run(kernel_events.slice(e, e + 1), reasons=True)
        got = layout.REASONS[int(res.reasons[0, 0])]
        seen[want] = seen.get(want, 0) + 1
        assert got == want, e
        assert kf.counters() == oracle.core.counters, e
        assert _close(kf.state.q[0], oracle.core.filter.q, TOL), e
        assert _close(kf.state.P[0], oracle.core.filter.P, TOL), e
    return seen


def test_broad_yaml_settings():
    fs, ns = load_settings([CONFIG_DIR / 'broad.yaml'])
    check_events(synthetic_events(n_imu=400, seed=7), fs, ns)


def test_bundled_bag_auv_waves():
    fs, ns = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    check_events(bag_events('auv_waves', 1500), fs, ns)


def test_bundled_bag_seed_reference():
    fs, ns = load_settings([CONFIG_DIR / 'seed_reference.yaml'])
    check_events(bag_events('seed_reference', 1500), fs, ns)


def test_broad_trial_slice():
    bags = sorted(p for p in BROAD_DIR.glob('**/metadata.yaml')) if BROAD_DIR.exists() else []
    if not bags:
        pytest.skip('no BROAD data')
    a = batched.load_arrays(bags[0].parent)
    fs, ns = load_settings([CONFIG_DIR / 'broad.yaml'])
    check_events(Events.from_arrays(a.kinds[:1500], a.stamps_ns[:1500], a.values[:1500]),
                 fs, ns)


def test_mixed_sets_in_one_call_equal_the_sets_one_by_one():
    base = FilterSettings(rest_detection=True, adaptive_external_accel=True)
    sets = [base, base.replaced(accel_nis_gate=2.0), base.replaced(mag_norm_tolerance=0.05),
            base.replaced(gravity=9.5, magnetic_declination=0.3, rest_min_duration=0.1),
            base.replaced(initial_attitude_sigma=0.05, accel_lowpass_time_constant=0.2)]
    ev = messy_events()
    ns = NodeSettings(accel_rejection_threshold=2.0)
    kf = KernelFilter(sets, ns)
    res = kf.run(ev, reasons=True, record='imu')
    assert len(set(map(tuple, res.reasons.T.tolist()))) > 1   # the sets took other branches
    for k, s in enumerate(sets):
        one = KernelFilter([s], ns)
        r1 = one.run(ev, reasons=True, record='imu')
        assert np.array_equal(r1.reasons[:, 0], res.reasons[:, k])
        assert np.array_equal(r1.record[:, 0], res.record[:, k], equal_nan=True)
        assert np.array_equal(one.state.f[0], kf.state.f[k], equal_nan=True)
        assert np.array_equal(one.state.i[0], kf.state.i[k])


def test_state_transfer_equals_one_run():
    fs = FilterSettings(rest_detection=True, mag_norm_tolerance=0.2)
    ev = messy_events()
    whole = KernelFilter([fs])
    r_whole = whole.run(ev, record='imu')
    first = KernelFilter([fs])
    k = len(ev) // 3
    r1 = first.run(ev.slice(0, k), record='imu')
    second = KernelFilter([fs])
    second.set_state(first.state.copy())
    r2 = second.run(ev.slice(k, len(ev)), record='imu')
    assert np.array_equal(np.concatenate([r1.record, r2.record]), r_whole.record,
                          equal_nan=True)
    assert np.array_equal(second.state.f, whole.state.f, equal_nan=True)
    assert np.array_equal(second.state.i, whole.state.i)


def test_bad_arguments_are_clear_errors():
    kf = KernelFilter()
    with pytest.raises(ValueError, match='kinds'):
        Events.from_arrays([0, 5], [1, 2], np.zeros((2, 6)))
    with pytest.raises(ValueError, match='record_mode'):
        kf.run(synthetic_events(n_imu=2), record_mode='bad')
    from estimator.filter import _kernel
    with pytest.raises(ValueError, match='state_f'):
        _kernel.run_events(kf.switches, kf.rules, kf.params, kf.coeffs, np.zeros(3),
                           kf.state.i, np.zeros(0, np.int8), np.zeros(0, np.int64),
                           np.zeros((0, 6)), np.zeros(0, np.int32), None, None, None, None,
                           0)


def _small_angle_sides(events):
    """Return (steps in F's series, steps in its closed form, steps in the sinc series)."""
    imu = events.kinds == layout.IMU
    w = np.linalg.norm(events.values[imu, 0:3], axis=1)[1:]
    dt = np.diff(events.stamps[imu]) * 1e-9
    theta = w * dt
    return int(np.sum(theta < 1e-2)), int(np.sum(theta >= 1e-2)), int(np.sum(0.5 * theta < 1e-4))


def _indefinite_p(ekf, state):
    """Give the attitude block of P an indefinite value (no S can be factored)."""
    block = np.diag([0.04, -0.04, 0.04])
    ekf._P[0:3, 0:3] = block
    state.P[0, 0:3, 0:3] = block


def _negative_p(ekf, state):
    ekf._P[0:3, 0:3] = -np.eye(3)
    state.P[0, 0:3, 0:3] = -np.eye(3)


def _nan_p(ekf, state):
    ekf._P[0, 0] = np.nan
    state.P[0, 0, 0] = np.nan


def test_singular_innovation_covariances():
    ev = synthetic_events(n_imu=60, seed=8)
    seen = check_events(ev, FilterSettings(use_mag=False), inject_at=30, inject=_negative_p)
    assert seen.get('accel_singular_innovation_covariance', 0) > 0
    seen = check_events(ev, FilterSettings(), inject_at=30, inject=_indefinite_p)
    assert seen.get('mag_singular_innovation_covariance', 0) > 0


def test_a_vertical_field_is_degenerate_until_a_usable_one():
    ev = synthetic_events(n_imu=100, seed=8)
    v = ev.values.copy()
    imu = np.flatnonzero(ev.kinds == layout.IMU)
    mag = np.flatnonzero(ev.kinds == layout.MAG)
    v[imu[:40]] = [0.0, 0.0, 0.0, 0.0, 0.0, 9.80665]   # level and still
    v[mag[:20], 0:3] = [0.0, 0.0, -4e-5]                  # along the vertical
    seen = check_events(Events.from_arrays(ev.kinds, ev.stamps, v), FilterSettings())
    assert seen.get('mag_degenerate', 0) > 0 and seen.get('heading_aligned', 0) == 1


def test_a_nonfinite_state_is_counted_and_reset():
    ev = synthetic_events(n_imu=100, seed=9)
    seen = check_events(ev, FilterSettings(), inject_at=40, inject=_nan_p)
    assert seen.get('filter_nonfinite', 0) == 1 and seen.get('initialized', 0) == 2


# Outcomes the core's rules make unreachable: it rejects a non-finite message before the
# filter sees it (the filter's own non_finite check), and 'reset' is the facade's.
UNREACHABLE = {'accel_non_finite', 'mag_non_finite', 'reset'}


def test_coverage_guard_every_outcome_and_both_sides_of_the_thresholds():
    """Fail unless the scenarios above reach every outcome code (no vacuous equality)."""
    seen = set()

    def run(ev, fs, ns=None, inject_at=None, inject=None):
        kf = KernelFilter([fs], ns)
        if inject_at is not None:
            kf.run(ev.slice(0, inject_at))
            inject(SimpleNamespace(_P=np.zeros((9, 9))), kf.state)
            ev = ev.slice(inject_at, len(ev))
        seen.update(layout.REASONS[c] for c in np.unique(kf.run(ev, reasons=True).reasons))
        return kf

    ns = NodeSettings(max_accel=150.0, max_gyro_rate=30.0, accel_rejection_threshold=5.0)
    run(messy_events(), FilterSettings(), ns)
    run(messy_events(), FilterSettings(use_mag=False), ns)
    run(synthetic_events(n_imu=60), FilterSettings(use_mag=False), None, 30, _negative_p)
    run(synthetic_events(n_imu=60), FilterSettings(), None, 30, _indefinite_p)
    run(synthetic_events(n_imu=100), FilterSettings(), None, 40, _nan_p)
    ev = synthetic_events(n_imu=500, seed=2)
    v = ev.values.copy()
    imu = np.flatnonzero(ev.kinds == layout.IMU)
    v[imu[200:260], 3] += 3.0
    mag = np.flatnonzero(ev.kinds == layout.MAG)
    v[imu[:40]] = [0.0, 0.0, 0.0, 0.0, 0.0, 9.80665]
    v[mag[:5], 0:3] = [0.0, 0.0, -4e-5]
    v[mag[150:], 0:3] *= 1.5
    kf = run(Events.from_arrays(ev.kinds, ev.stamps, v),
             FilterSettings(accel_nis_gate=3.0, mag_norm_tolerance=0.1,
                            adaptive_external_accel=True, external_accel_gamma=0.01))
    assert kf.state.external_accel_updates[0] > 0
    covs = np.zeros((len(ev), 9))
    covs[:, 0] = np.nan
    flags, r = covariance_flags(covs)
    run(Events.from_arrays(ev.kinds, ev.stamps, ev.values, flags, r), FilterSettings(),
        NodeSettings(use_message_covariance=True))
    missing = set(layout.REASONS) - seen - UNREACHABLE
    assert not missing, f'outcomes never reached: {sorted(missing)}'
    series, closed, sinc = _small_angle_sides(synthetic_events())
    assert series > 0 and closed > 0 and sinc > 0


def test_estimator_core_equals_the_python_core_on_messy_input():
    """The node's and the replay's EstimatorCore (kernel) equals the rules in Python."""
    from estimator.core import EstimatorCore
    ns = NodeSettings(max_accel=150.0, max_gyro_rate=30.0, accel_rejection_threshold=5.0)
    # PythonCore drives estimator.ekf: the NIS gate without its timeout.
    fs = FilterSettings(rest_detection=True, mag_norm_tolerance=0.2, accel_gate_timeout=0.0)
    ev = messy_events()
    core, ref = EstimatorCore(fs, ns), PythonCore(fs, ns)
    batch = EstimatorCore(fs, ns)
    res, estimated = batch.run_events(ev)
    rows = iter(res.record[estimated, 0])
    n_est = 0
    for e in range(len(ev)):
        msg = _message(ev, e)
        if ev.kinds[e] == layout.IMU:
            got, want = core.on_imu(msg), ref.on_imu(msg)
            assert (got is None) == (want is None), e
            if got is not None:
                n_est += 1
                assert np.abs(got.orientation - want.orientation).max() < TOL, e
                assert np.abs(got.orientation_covariance
                              - want.orientation_covariance).max() < TOL, e
                assert np.array_equal(next(rows)[0:4], got.orientation), e
        else:
            core.on_mag(msg)
            ref.on_mag(msg)
        assert core.counters == ref.counters, e
    assert n_est > 300 and core.counters == batch.counters
    assert core.imu_count == ref.imu_count == batch.imu_count
    assert core.mag_count == ref.mag_count == batch.mag_count
    lines = core.pop_log()
    assert {r for _, r, _ in lines} == set(core.counters)
