"""The compiled kernel equals the numpy reference event by event, on scenarios of its own.

Beside the cases of ``test_reference_kernel``: synthetic recordings that cross F's series and
closed form, every model choice and world frame, rest, the adaptive estimate, the NIS gate,
the magnetometer's gates and timeout, messy input with every input rule on, message
covariances, the bundled bags and a BROAD slice, and injected states (singular S, a
non-finite P). Both backends run through the facade ``KernelFilter`` in lockstep; after every
event the outcome codes are equal, the whole state agrees (``reference_compare.check_states``:
q, P, biases to 1e-12, ints exactly) and so does the estimate. ``EstimatorCore`` per message
(the node's path) equals its batch entry point (the replay's) and the core on the reference.
"""

from functools import lru_cache
import math
from types import SimpleNamespace

from conftest import BAGS_DIR, BROAD_DIR, CONFIG_DIR
import numpy as np
import pytest
from reference_cases import bag_arrays
from reference_compare import BROAD_TRIAL, check_states, NIS_TOL

from estimator.core import message_covariance
from estimator.filter import layout
from estimator.filter.kernel import covariance_flags, Events, KernelFilter
from estimator.params import load_settings
from estimator.settings import FilterSettings, NodeSettings

TOL = 1e-12          # q and the world covariance of the estimates


# --------------------------------------------------------------------- lockstep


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


def _records_agree(a, b, where):
    assert np.array_equal(np.isnan(a), np.isnan(b)), where
    ok = ~np.isnan(a)
    assert np.all(np.abs(a[ok] - b[ok]) <= NIS_TOL * np.maximum(1.0, np.abs(a[ok]))), where


def check_events(events, fs, ns=None, inject_at=None, inject=None):
    """Run the kernel and the reference over ``events`` one at a time, compare after each.

    :param inject: ``f(state)`` called on both states before event ``inject_at`` to put the
        same (unusual) values into them.
    :returns: ``{outcome name: count}`` of the outcomes seen (for coverage assertions).
    """
    ns = ns if ns is not None else NodeSettings()
    kf = KernelFilter([fs], ns)
    rf = KernelFilter([fs], ns, backend='reference')
    check_states(rf.state.f, rf.state.i, kf.state.f, kf.state.i, 'after reset')
    seen = {}
    for e in range(len(events)):
        if e == inject_at:
            inject(rf.state)
            inject(kf.state)
        one = events.slice(e, e + 1)
        want = rf.run(one, reasons=True, record='imu')
        got = kf.run(one, reasons=True, record='imu')
        name = layout.REASONS[int(want.reasons[0, 0])]
        seen[name] = seen.get(name, 0) + 1
        where = f'event {e} (kind {events.kinds[e]}, reference {name}, kernel ' \
                f'{layout.REASONS[int(got.reasons[0, 0])]})'
        assert got.reasons[0, 0] == want.reasons[0, 0], where
        check_states(rf.state.f, rf.state.i, kf.state.f, kf.state.i, where)
        _records_agree(want.record, got.record, where)
    assert kf.counters() == rf.counters()
    return seen


# --------------------------------------------------------------------- inputs


@lru_cache(maxsize=None)
def _bag(name):
    a = bag_arrays(str(BAGS_DIR / name))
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
    seen = check_events(synthetic_events(), FilterSettings())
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
    ns = NodeSettings(max_accel=150.0, max_gyro_rate=30.0, accel_rejection_threshold=5.0,
                      max_gap=2.0)  # its 3-s gap re-initialises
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
    covs[14, 0] = -1.0                            # unknown (the -1 convention)
    covs[15, [1, 3]] = 1e-12                      # symmetric to round-off: valid
    flags, r = covariance_flags(covs)
    assert flags[10] == flags[11] == flags[13] == layout.FLAG_COV_INVALID
    assert flags[12] == flags[14] == 0
    # The batch pre-pass decides as the core's per-message rule (message_covariance).
    for row, flag, rr in zip(covs, flags, r):
        want = message_covariance(row)
        if want is False:
            assert flag == layout.FLAG_COV_INVALID
        elif want is None:
            assert flag == 0
        else:
            assert flag == layout.FLAG_COV_GIVEN and np.array_equal(rr, want.reshape(9))
    ev = Events.from_arrays(ev.kinds, ev.stamps, ev.values, flags, r)
    seen = check_events(ev, FilterSettings(), NodeSettings(use_message_covariance=True))
    assert seen.get('accel_cov_invalid', 0) + seen.get('mag_cov_invalid', 0) >= 3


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
    """A slice from the middle of the BROAD trial of ``reference_compare`` (read once)."""
    if not BROAD_TRIAL.exists():
        pytest.skip(f'no BROAD data ({BROAD_DIR})')
    a = bag_arrays(str(BROAD_TRIAL))
    fs, ns = load_settings([CONFIG_DIR / 'broad.yaml'])
    sl = slice(50000, 51500)
    check_events(Events.from_arrays(a.kinds[sl], a.stamps_ns[sl], a.values[sl]), fs, ns)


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


def _indefinite_p(state):
    """Give the attitude block of P an indefinite value (no S can be factored)."""
    state.P[0, 0:3, 0:3] = np.diag([0.04, -0.04, 0.04])


def _negative_p(state):
    state.P[0, 0:3, 0:3] = -np.eye(3)


def _nan_p(state):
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
            inject(kf.state)
            ev = ev.slice(inject_at, len(ev))
        seen.update(layout.REASONS[c] for c in np.unique(kf.run(ev, reasons=True).reasons))
        return kf

    ns = NodeSettings(max_accel=150.0, max_gyro_rate=30.0, accel_rejection_threshold=5.0,
                      max_gap=2.0)
    run(messy_events(), FilterSettings(), ns)
    run(messy_events(), FilterSettings(use_mag=False), ns)
    # The 3-s gap bridged: the shifted samples did not turn with the prior (inconsistent).
    run(messy_events(), FilterSettings(), NodeSettings())
    run(synthetic_events(n_imu=60), FilterSettings(), NodeSettings(max_dt=0.001))  # bridged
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


@pytest.mark.parametrize('backend', ['kernel', 'reference'])
def test_estimator_core_per_message_equals_its_batch_and_the_reference(backend):
    """The node's path (``on_imu``/``on_mag``) equals the replay's (``run_events``).

    On messy input with every rule on: the estimates, the counters, the counts and the log
    lines' reasons; ``backend='reference'``: the core on the reference equals the kernel's.
    """
    from estimator.core import EstimatorCore
    ns = NodeSettings(max_accel=150.0, max_gyro_rate=30.0, accel_rejection_threshold=5.0)
    # PythonCore drives estimator.ekf: the NIS gate without its timeout.
    fs = FilterSettings(rest_detection=True, mag_norm_tolerance=0.2, accel_gate_timeout=0.0)
    ev = messy_events()
    core, other = EstimatorCore(fs, ns), EstimatorCore(fs, ns, backend=backend)
    assert other.filter.backend == backend
    batch = EstimatorCore(fs, ns)
    res, estimated = batch.run_events(ev)
    rows = iter(res.record[estimated, 0])
    n_est = 0
    for e in range(len(ev)):
        msg = _message(ev, e)
        if ev.kinds[e] == layout.IMU:
            got, want = core.on_imu(msg), other.on_imu(msg)
            assert (got is None) == (want is None), e
            if got is not None:
                n_est += 1
                assert np.abs(got.orientation - want.orientation).max() < TOL, e
                assert np.abs(got.orientation_covariance
                              - want.orientation_covariance).max() < TOL, e
                assert np.array_equal(next(rows)[0:4], got.orientation), e
        else:
            core.on_mag(msg)
            other.on_mag(msg)
        assert core.counters == other.counters, e
    assert n_est > 300 and core.counters == batch.counters
    assert core.imu_count == other.imu_count == batch.imu_count
    assert core.mag_count == other.mag_count == batch.mag_count
    lines = core.pop_log()
    assert {r for _, r, _ in lines} == set(core.counters)
