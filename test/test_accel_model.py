"""The accelerometer model: rest noise, external-acceleration power, the NIS gate's timeout.

The kernel equals the numpy reference on them (every field after every event, as
``test_reference_kernel``); with the package defaults one accelerometer sample 60 sigma off (a
knock on the hull) moves no bias and no angle measurably; a lasting disagreement is accepted
after ``accel_gate_timeout``; at rest the tilt follows the accelerometer with
``accel_rest_noise``.
"""

import math

import numpy as np
import pytest
from reference_cases import events, messy, motion, Msg
from reference_compare import arrays, KERNEL

from estimator import quaternion as qm
from estimator.filter import layout, reference as ref
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings, NodeSettings

needs_kernel = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')
# An opening gate resets the tilt's covariance to initial_attitude_sigma and the next update
# shrinks it ~1e4 times (the stiff case of the reference's docstring): q, P and what follows
# them agree to ~1e-11 there, not to the 1e-12 of check_states.
RTOL, ATOL = 1e-9, 1e-10


def _check_states(st, kst, where):
    """Assert the reference's and the kernel's states agree (ints exactly)."""
    assert np.array_equal(st.i, kst.i), where
    assert np.array_equal(np.isnan(st.f), np.isnan(kst.f)), where
    ok = np.isnan(st.f) | np.isclose(st.f, kst.f, rtol=RTOL, atol=ATOL)
    if not np.all(ok):
        k, j = np.argwhere(~ok)[0]
        name = next(f.name for f in layout.STATE_F.fields
                    if layout.STATE_F.slice(f.name).start <= j < layout.STATE_F.slice(f.name).stop)
        raise AssertionError(f'{where} set {k}: {name} {st.f[k, j]!r} != {kst.f[k, j]!r}')


def compare_every_event(settings, msgs, where):
    """Run ``msgs`` through the reference and the kernel one event at a time; return the state.

    After every event the states (``_check_states``) and the outcomes must agree.

    :param settings: ``FilterSettings`` of the sets (their switches must agree).
    :param msgs: the recording (``reference_cases.Msg`` list).
    :param where: the recording's name in a failure's message.
    :returns: the reference's ``layout.State`` after the last event.
    """
    sw, ru, pa, co, st = arrays(settings, NodeSettings())
    kst = layout.State(len(settings))
    KERNEL.reset(sw, ru, pa, co, kst.f, kst.i)
    ev = events(msgs)
    m = len(settings)
    reasons, k_reasons = np.zeros((1, m), dtype=np.int16), np.zeros((1, m), dtype=np.int16)
    for e in range(len(msgs)):
        one = tuple(a[e:e + 1] for a in ev)
        ref.run_events(sw, ru, pa, co, st.f, st.i, *one, reasons, None, None, 0)
        KERNEL.run_events(sw, ru, pa, co, kst.f, kst.i, *one, k_reasons, None, None, 0)
        _check_states(st, kst, f'{where} event {e}')
        assert np.array_equal(reasons, k_reasons), f'{where} event {e}'
    return st


SETTINGS = [  # the switches (rest_detection, ...) are common to the sets of a run
    FilterSettings(rest_detection=True, accel_rest_noise=0.02, rest_min_duration=0.2,
                   accel_nis_gate=0.0),
    FilterSettings(rest_detection=True, accel_rest_noise=0.05, accel_nis_gate=9.0,
                   accel_gate_timeout=0.15, accel_lowpass_time_constant=0.3,
                   accel_external_gain=0.5),
    FilterSettings(rest_detection=True, rest_gyro_threshold=1e-6, accel_nis_gate=16.0,
                   accel_gate_timeout=0.1, accel_noise=0.05),
    FilterSettings(rest_detection=True, accel_rest_noise=0.05, accel_nis_gate=30.0,
                   accel_gate_timeout=0.0, accel_noise=0.05),
]


def _with_knock(msgs, index, kick):
    """Return ``msgs`` with the accelerometer of IMU message ``index`` offset by ``kick``."""
    out = list(msgs)
    imu = [k for k, m in enumerate(out) if m.kind == layout.IMU]
    m = out[imu[index]]
    v = np.array(m.v, dtype=float)
    v[3:6] += kick
    out[imu[index]] = Msg(**{**m.__dict__, 'v': v})
    return out


@needs_kernel
@pytest.mark.parametrize('recording', ['motion', 'messy', 'knock'])
def test_kernel_equals_the_reference_after_every_event(recording):
    msgs = motion(400, seed=7)
    if recording == 'messy':
        msgs = messy(msgs)
    elif recording == 'knock':
        msgs = _with_knock(msgs, 100, np.array([3.0, 0.0, 0.0]))
    st = compare_every_event(SETTINGS, msgs, recording)
    if recording == 'messy':
        return  # its faults restart the filter too often to reach the branches below
    # The runs reached what they test: rest noise, gated updates and the timeout opening.
    assert np.all(st.skipped_nis[2:] > 0)  # set 1's external power keeps it under its gate
    assert st.accel_gate_timeouts[3] == 0  # no timeout: never opened
    assert st.accel_external_power[1] > 0.0 and np.all(st.accel_external_power[[0, 2, 3]] == 0)
    if recording == 'motion':
        assert np.all(st.zero_rate_updates[[0, 1, 3]] > 0) and st.zero_rate_updates[2] == 0
        assert st.accel_gate_timeouts[2] > 0


# A still sensor at 100 Hz in ENU, tilted, with the defaults' noise; the knock at 20 s.
RATE_HZ = 100.0
KNOCK_S = 20.0
DURATION_S = 25.0
ACCEL_STD = 0.05  # the sensor's white noise, m/s^2 (the defaults' accel_noise)


def _still(fs, knock_sigma, seed=3, drop=False):
    """Return the kernel's record (R, NREC) of a still sensor with one knocked sample.

    :param drop: give the knocked sample no accelerometer (``FLAG_NO_ACCEL``) instead.
    """
    rng = np.random.default_rng(seed)
    n = int(DURATION_S * RATE_HZ)
    q = qm.from_euler(0.1, -0.05, 0.3)
    c = qm.rotation_matrix(q)
    accel = c @ np.array([0.0, 0.0, fs.gravity]) + rng.normal(0.0, ACCEL_STD, (n, 3))
    gyro = rng.normal(0.0, fs.gyro_noise * math.sqrt(RATE_HZ), (n, 3))
    mag = c @ np.array([0.0, 2e-5, -4e-5]) + rng.normal(0.0, fs.mag_noise, (n, 3))
    k = int(KNOCK_S * RATE_HZ)
    accel[k, 0] += knock_sigma * ACCEL_STD
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    kinds = np.tile(np.array([layout.IMU, layout.MAG], dtype=np.int8), n)
    values = np.zeros((2 * n, 6))
    values[0::2, 0:3], values[0::2, 3:6], values[1::2, 0:3] = gyro, accel, mag
    flags = np.zeros(2 * n, dtype=np.int32)
    if drop:
        flags[2 * k] = layout.FLAG_NO_ACCEL
    kf = KernelFilter(fs)
    rec = kf.run(Events.from_arrays(kinds, np.repeat(stamps, 2), values, flags),
                 record='imu').record
    return rec[:, 0], k, kf


def _moved(fs, drop=False):
    """Return how far one 60-sigma sample moves the bias (m/s^2) and the angle (rad).

    Against the same recording without the knock (``drop``: with the knocked sample's
    accelerometer missing instead, what a rejection should equal).
    """
    clean, k, _ = _still(fs, 0.0, drop=drop)
    knocked, _, kf = _still(fs, 60.0)
    ab = layout.RECORD.slice('accel_bias')
    bias = float(np.max(np.abs(knocked[k:, ab] - clean[k:, ab])))
    qs = layout.RECORD.slice('q')
    e = qm.multiply(knocked[k:, qs], qm.inverse(clean[k:, qs]))
    angle = float(np.max(2.0 * np.arctan2(np.linalg.norm(e[:, :3], axis=1), np.abs(e[:, 3]))))
    return bias, angle, kf


def test_one_knock_moves_no_bias_and_no_angle_with_the_defaults():
    """With the defaults a knock is rejected: as if the sample had had no accelerometer."""
    bias, angle, kf = _moved(FilterSettings(), drop=True)
    assert kf.counters() == {'accel_nis_gate': 1}
    assert bias == 0.0 and angle == 0.0
    # Against the clean recording: one ordinary sample less, 6e-5 m/s^2 and 0.015 deg.
    bias, angle, _ = _moved(FilterSettings())
    assert bias < 1e-4 and angle < math.radians(0.02)
    # Without the gate the same knock moves them by 4e-4 m/s^2 and 0.45 deg.
    bias0, angle0, _ = _moved(FilterSettings(accel_nis_gate=0.0))
    assert bias0 > 5 * bias and angle0 > math.radians(0.3)


def test_a_lasting_tilt_change_is_taken_after_the_gate_timeout():
    """Take a lasting tilt change after the gate's timeout.

    A driver stall (0.5 s, below max_dt) while the sensor tilted 20 deg: the filter comes back
    20 deg off, its updates are gated for ``accel_gate_timeout`` and then taken.
    """
    fs = FilterSettings()
    n = int(12.0 * RATE_HZ)
    rng = np.random.default_rng(5)
    tilt = np.where(np.arange(n) >= 300, math.radians(20.0), 0.0)
    accel = np.column_stack([np.zeros(n), -np.sin(tilt), np.cos(tilt)]) * fs.gravity + \
        rng.normal(0.0, fs.accel_noise, (n, 3))
    gyro = rng.normal(0.0, fs.gyro_noise * math.sqrt(RATE_HZ), (n, 3))
    keep = (np.arange(n) < 250) | (np.arange(n) >= 300)  # the stall: samples 250-299 lost
    values = np.column_stack([gyro, accel])[keep]
    stamps = (1_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000)[keep]
    kf = KernelFilter(fs)
    rec = kf.run(Events.from_arrays(np.zeros(len(stamps), dtype=np.int8), stamps, values),
                 record='imu').record[:, 0]
    roll = np.degrees(qm.to_euler(rec[:, layout.RECORD.slice('q')])[:, 0])
    gated = kf.counters()['accel_nis_gate']
    assert 90 <= gated <= 110  # the timeout's 1 s of samples, then accepted
    assert int(kf.state.accel_gate_timeouts[0]) >= 1
    assert np.all(np.abs(np.abs(roll[-300:]) - 20.0) < 0.5)  # the new tilt is taken
    # Without the timeout the filter would stay 20 deg off: every update gated.
    kf = KernelFilter(fs.replaced(accel_gate_timeout=0.0))
    rec = kf.run(Events.from_arrays(np.zeros(len(stamps), dtype=np.int8), stamps, values),
                 record='imu').record[:, 0]
    assert abs(np.degrees(qm.to_euler(rec[-1:, layout.RECORD.slice('q')])[0, 0])) < 1.0


def test_rest_noise_makes_the_tilt_converge_at_rest():
    """At rest ``accel_rest_noise`` replaces a large ``accel_noise``: the tilt converges."""
    base = FilterSettings(rest_detection=True, accel_noise=5.0, initial_attitude_sigma=0.1,
                          accel_nis_gate=0.0)
    rec_off, _, _ = _still(base, 0.0)
    rec_on, _, kf = _still(base.replaced(accel_rest_noise=0.05), 0.0)
    sig = layout.RECORD.slice('attitude_sigma')
    assert int(kf.state.zero_rate_updates[0]) > 0
    assert np.max(rec_on[-1, sig][:2]) < 0.2 * np.max(rec_off[-1, sig][:2])
