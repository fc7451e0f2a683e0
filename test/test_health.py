"""Long-run numerical health of the filter (the compiled kernel): 10^6 steps of mixed motion.

``P`` stays symmetric positive definite (eigenvalues checked), ``||q|| = 1`` to 1e-12,
``trace(P)`` stays bounded and the estimate stays close to the true attitude (checked every
``CHECK_EVERY`` steps, sign invariant, with a bound on the worst and on the mean error).
The motion is precomputed per block and run as one batch of events (``KernelFilter.run``):
an IMU message per step (its accelerometer marked as not provided every second step: predict
only) and a magnetometer message every tenth.
"""

import math
import time

import numpy as np
import pytest

from estimator import metrics
from estimator import quaternion as quat
from estimator.filter import layout
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings

pytestmark = pytest.mark.slow

STEPS = 1_000_000
DT = 0.01
CHECK_EVERY = 10_000
BLOCK = CHECK_EVERY  # motion is precomputed and run per block of steps
T0 = 1_000_000_000
DT_NS = 10_000_000
G = 9.80665
MAG_WORLD = np.array([0.0, 2.0e-5, -4.0e-5])  # ENU, T
# Bounds on the error to the true attitude at the check points (deg). Measured (seed 2024):
# inclination max 1.1, mean 0.2; total max 32, mean 7.0. The heading error is large because
# the magnetometer update leaves the gyro bias untouched (Suh 2010) and its vertical part is
# learnt only as the body turns; a wrong sign in an update gives tens of degrees everywhere.
MAX_INCLINATION_DEG = 4.0
MEAN_INCLINATION_DEG = 0.6
MAX_ERROR_DEG = 60.0
MEAN_ERROR_DEG = 15.0


def _qmul(a, b):
    """Return ``a (x) b`` for (4,) ``a`` and (N, 4) ``b`` (the note's product, x y z w)."""
    ea, ha = a[:3], a[3]
    eb, hb = b[:, :3], b[:, 3:4]
    return np.concatenate([ha * eb + hb * ea + np.cross(ea, eb), ha * hb - eb @ ea[:, None]],
                          axis=1)


def _dcm(q):
    """Return C(q) (world to body) for (N, 4) quaternions, shape (N, 3, 3)."""
    e, h = q[:, :3], q[:, 3]
    c = (h * h - np.einsum('ij,ij->i', e, e))[:, None, None] * np.eye(3)
    c = c + 2.0 * np.einsum('ij,ik->ijk', e, e)
    sk = np.zeros_like(c)
    sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = -e[:, 2], e[:, 1], -e[:, 0]
    sk[:, 1, 0], sk[:, 2, 0], sk[:, 2, 1] = e[:, 2], -e[:, 1], e[:, 0]
    return c - 2.0 * h[:, None, None] * sk


def _block(rng, k0, q):
    """Return (gyro, accel, mag, q_true) for BLOCK steps from step k0 and attitude q.

    ``q_true`` (BLOCK, 4) is the true attitude at each step (x, y, z, w, body in ENU).

    Mixed motion, one random body axis per block: slow swaying, fast spins (up to 6 rad/s),
    still periods, reversals; bursts of external acceleration, sensor noise, a gyro bias.
    """
    t = np.arange(1, BLOCK + 1) * DT
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    amp = (0.3, 6.0, 0.0, 1.5)[(k0 // BLOCK) % 4]
    rate = amp * np.sin(2 * math.pi * t / rng.uniform(2.0, 20.0)) + 0.1 * amp
    theta = np.cumsum(rate) * DT
    rel = np.concatenate([np.sin(0.5 * theta)[:, None] * axis, np.cos(0.5 * theta)[:, None]],
                         axis=1)
    qs = _qmul(q, rel)
    qs /= np.linalg.norm(qs, axis=1)[:, None]
    c = _dcm(qs)
    ext = np.where((np.arange(BLOCK) % 500 < 50)[:, None],
                   rng.normal(0.0, 3.0, (BLOCK, 3)), 0.0)
    accel = c @ np.array([0.0, 0.0, G]) + ext + rng.normal(0.0, 0.05, (BLOCK, 3))
    mag = c @ MAG_WORLD + rng.normal(0.0, 2e-7, (BLOCK, 3))
    gyro = rate[:, None] * axis + rng.normal(0.0, 1e-3, (BLOCK, 3)) + [0.01, -0.02, 0.005]
    return gyro, accel, mag, qs


def _events(k0, i0, gyro, accel, mag):
    """Return the events of steps ``k0 + i0 .. k0 + BLOCK - 1`` of a block (step ``i``).

    Step ``i``: an IMU message (accelerometer marked as not provided when ``i`` is odd), then
    a magnetometer message when ``i % 10 == 0``.
    """
    i = np.arange(i0, BLOCK)
    with_mag = i % 10 == 0
    n = len(i) + int(np.sum(with_mag))
    pos = np.arange(len(i)) + np.concatenate([[0], np.cumsum(with_mag)[:-1]])
    kinds = np.full(n, layout.MAG, dtype=np.int8)
    stamps = np.empty(n, dtype=np.int64)
    values = np.zeros((n, 6))
    flags = np.zeros(n, dtype=np.int32)
    kinds[pos] = layout.IMU
    stamps[pos] = T0 + (k0 + i) * DT_NS
    values[pos, 0:3], values[pos, 3:6] = gyro[i], accel[i]
    flags[pos] = np.where(i % 2 == 1, layout.FLAG_NO_ACCEL, 0)
    mpos = pos[with_mag] + 1
    stamps[mpos] = stamps[pos[with_mag]]
    values[mpos, 0:3] = mag[i[with_mag]]
    return Events.from_arrays(kinds, stamps, values, flags)


class _View:
    """The q and P of set 0 of a ``KernelFilter``."""

    def __init__(self, kf):
        self.q, self.P = kf.state.q[0].copy(), kf.state.P[0].copy()


def _check(f, where, trace_max):
    f = _View(f)
    q = f.q
    assert abs(math.sqrt(float(q @ q)) - 1.0) <= 1e-12, where
    p = f.P
    assert np.all(np.isfinite(p)), where
    asym = float(np.max(np.abs(p - p.T)))
    assert asym <= 1e-12 * float(np.max(np.abs(p))), (where, asym)
    eig = np.linalg.eigvalsh(0.5 * (p + p.T))
    assert eig[0] > 0.0, (where, eig)
    trace = float(np.trace(p))
    assert trace <= trace_max, (where, trace)
    return eig[0], trace


def test_a_million_steps_keep_p_spd_q_unit_and_trace_bounded():
    rng = np.random.default_rng(2024)
    # the NIS gate off: its external bursts would be skipped (10 % of the samples with the
    # default gate 30), and the test is about P under every update
    fs = FilterSettings(accel_nis_gate=0.0)
    f = KernelFilter([fs])
    q0 = quat.from_euler(0.2, -0.1, 0.7)
    gyro, accel, mag, q_true = _block(rng, 0, q0)
    errors = []  # (step, total and inclination error to the true attitude, deg)
    first = Events.from_arrays([layout.MAG, layout.IMU], [T0, T0],
                               [np.r_[mag[0], 0, 0, 0], np.r_[gyro[0], accel[0]]])
    assert layout.REASONS[f.run(first, reasons=True).reasons[1, 0]] == 'initialized'
    trace_max = float(np.trace(f.state.P[0])) * 1.5  # never above the initial uncertainty
    min_eig, traces = math.inf, []
    start = time.perf_counter()
    k = 1
    while k < STEPS:
        i0 = k % BLOCK
        if i0 == 0:
            gyro, accel, mag, q_true = _block(rng, k, q_true[-1])
        f.run(_events(k - i0, i0, gyro, accel, mag))  # the rest of the block
        k += BLOCK - i0
        e, tr = _check(f, k, trace_max)  # CHECK_EVERY == BLOCK: a check per block
        min_eig, traces = min(min_eig, e), traces + [tr]
        err = metrics.angle_errors(f.state.q[0], q_true[-1])
        errors.append((k, math.degrees(err.total[0]), math.degrees(err.inclination[0])))
    counters = f.counters()
    assert f.state.imu_count[0] == STEPS
    assert counters.pop('accel_not_provided') == STEPS // 2
    # the core's rule skips an accelerometer sample of an external burst near free fall
    assert set(counters) <= {'accel_free_fall'} and counters.get('accel_free_fall', 0) < 10
    elapsed = time.perf_counter() - start
    assert k == STEPS
    # Bounded and settled: the trace of the last 10 % stays within a factor of 3 of itself.
    tail = traces[-len(traces) // 10:]
    assert max(tail) <= 3.0 * min(tail), (min(tail), max(tail))
    # Close to the truth all along (a wrong sign in an update drifts or diverges): the worst
    # check point (in a fast spin or a burst of external acceleration) and the mean of all.
    for col, name, bound, mean_bound in ((1, 'total', MAX_ERROR_DEG, MEAN_ERROR_DEG),
                                         (2, 'inclination', MAX_INCLINATION_DEG,
                                          MEAN_INCLINATION_DEG)):
        worst = max(errors, key=lambda e: e[col])
        mean = sum(e[col] for e in errors) / len(errors)
        print(f'{name} error to the truth: mean {mean:.2f} deg, max {worst[col]:.2f} deg '
              f'(step {worst[0]})')
        assert worst[col] < bound, f'{name} error {worst[col]:.2f} deg at step {worst[0]}'
        assert mean < mean_bound, f'mean {name} error {mean:.2f} deg'
    print(f'{STEPS} steps in {elapsed:.1f} s ({elapsed / STEPS * 1e6:.1f} us/step), '
          f'min eig(P) {min_eig:.3g}, trace(P) last {traces[-1]:.3g} max {max(traces):.3g}')
