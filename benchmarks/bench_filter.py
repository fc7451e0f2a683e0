"""One filter step of AttitudeEKF against a straightforward numpy implementation of it.

One step is ``predict`` + ``update_accel`` + ``update_mag``, as a BROAD sample or an IMU
message with a magnetometer sample costs. ``ReferenceEKF`` below is the same filter (the
default settings: ``exact`` integrator with the mean rate, ``skew`` block, continuous process
noise, robustness features off) written the plain way: dense ``F`` (9, 9) from the closed
form of ``expm(A dt)``, dense ``Q``, dense ``H`` (3, 9), ``np.linalg.inv(S)`` and Joseph's form
with ``np.eye(9)`` built in every update. Both run the same steps in the same process; the
benchmark prints the median time per step of each (``perf_counter`` around every step), the
ratio, and the largest difference of ``q`` and ``P`` between the two (they must agree to
1e-12). Target (performance issue): at least 7x.

Beside them, in the same run, the compiled kernel (``estimator.filter``) on the same steps:
one step called from Python (``KernelEKF.imu`` + ``.mag``: two kernel calls with
``EstimatorCore``'s input rules) and the kernel's own loop over the steps' arrays (one
``run_events`` call, per sample), with their ratios to AttitudeEKF's step and the largest
difference of the final ``q`` from AttitudeEKF's (issue 12 targets: <= 3 us per call,
<= 0.7 us per sample in the loop).

The reference multiplies quaternions with the textbook formula and ``np.cross``, as
``quaternion.multiply`` does; ``np.cross`` on 3-vectors is slow (three calls are about a third
of the reference step). ``--explicit-product`` writes the product out component by component
instead, for a ratio that does not rest on that.

Usage::

    .venv/bin/python benchmarks/bench_filter.py [--steps 100000] [--rounds 3]
        [--explicit-product]
"""

import argparse
import math
from pathlib import Path
import sys
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator.ekf import AttitudeEKF  # noqa: E402
from estimator.filter import layout  # noqa: E402
from estimator.filter.kernel import Events, KernelEKF, KernelFilter  # noqa: E402
from estimator.settings import FilterSettings  # noqa: E402


def skew(p):
    """Return ``[p x]`` (3, 3)."""
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


def dcm(q):
    """Return ``C(q) = (eta^2 - e.e) I + 2 e e^T - 2 eta [e x]`` (world to body)."""
    e, eta = q[:3], q[3]
    return (eta * eta - e @ e) * np.eye(3) + 2.0 * np.outer(e, e) - 2.0 * eta * skew(e)


def qmul(a, b):
    """Return Hamilton's product ``a (x) b`` in ``[e, eta]`` order."""
    return np.concatenate([a[3] * b[:3] + b[3] * a[:3] + np.cross(a[:3], b[:3]),
                           [a[3] * b[3] - a[:3] @ b[:3]]])


def qmul_explicit(a, b):
    """Return Hamilton's product ``a (x) b`` in ``[e, eta]`` order, written out."""
    a1, a2, a3, a0 = a
    b1, b2, b3, b0 = b
    return np.array([a0 * b1 + b0 * a1 + a2 * b3 - a3 * b2, a0 * b2 + b0 * a2 + a3 * b1 - a1 * b3,
                     a0 * b3 + b0 * a3 + a1 * b2 - a2 * b1, a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3])


def transition(w, dt, skew_block=True):
    """Return ``F = expm(A dt)`` (9, 9) for ``A = [[-[w x], -0.5 I, 0], 0, 0]`` (closed form).

    :param w: bias-corrected rate held over the step, rad/s, body axes, shape (3,).
    :param dt: step in s.
    """
    f = np.eye(9)
    if not skew_block:
        f[0:3, 3:6] = -0.5 * dt * np.eye(3)
        return f
    rate2 = w @ w
    theta2 = rate2 * dt * dt
    if theta2 < 1e-4:
        s1 = dt * (1.0 - theta2 / 6.0 * (1.0 - theta2 / 20.0))
        c1 = dt * dt * (0.5 - theta2 / 24.0 * (1.0 - theta2 / 30.0))
        s2 = dt ** 3 * (1.0 / 6.0 - theta2 / 120.0 * (1.0 - theta2 / 42.0))
    else:
        rate = np.sqrt(rate2)
        s1 = np.sin(rate * dt) / rate
        c1 = (1.0 - np.cos(rate * dt)) / rate2
        s2 = (dt - np.sin(rate * dt) / rate) / rate2
    wx = skew(w)
    wx2 = wx @ wx
    f[0:3, 0:3] = np.eye(3) - s1 * wx + c1 * wx2
    f[0:3, 3:6] = -0.5 * (dt * np.eye(3) - c1 * wx + s2 * wx2)
    return f


def process_noise(s, dt):
    """Return the discretised ``Q`` (9, 9) of ``FilterSettings`` ``s`` (continuous model)."""
    qg, qbg, qba = 0.25 * s.gyro_noise ** 2, s.gyro_bias_noise ** 2, s.accel_bias_noise ** 2
    q = np.zeros((9, 9))
    q[0:3, 0:3] = (qg * dt + qbg * dt ** 3 / 12.0) * np.eye(3)
    q[0:3, 3:6] = q[3:6, 0:3] = -0.25 * qbg * dt * dt * np.eye(3)
    q[3:6, 3:6] = qbg * dt * np.eye(3)
    q[6:9, 6:9] = qba * dt * np.eye(3)
    return q


def joseph(p, k, h, r):
    """Return ``(I - K H) P (I - K H)^T + K R K^T``, symmetrised."""
    ikh = np.eye(9) - k @ h
    p = ikh @ p @ ikh.T + k @ r @ k.T
    return 0.5 * (p + p.T)


class ReferenceEKF:
    """The filter step written the straightforward way, started from an AttitudeEKF's state.

    Default-like settings only (``exact`` integrator, continuous process noise, no robustness
    feature); ``gyro_step_rate`` and ``a_matrix_block`` are followed.

    :param ekf: an initialised, heading-aligned ``AttitudeEKF``; its state is copied.
    :param product: the quaternion product, ``qmul`` or ``qmul_explicit``.
    """

    def __init__(self, ekf, product=qmul):
        s = ekf.settings
        if s.integrator != 'exact' or s.process_noise != 'continuous':
            raise ValueError('ReferenceEKF implements the exact integrator, continuous noise')
        if not (ekf.initialized and ekf.heading_aligned):
            raise ValueError('ekf must be initialised with its heading aligned')
        self.settings = s
        self.qmul = product
        self.q = ekf.q
        self.P = ekf.P
        self.bg = ekf.gyro_bias
        self.ba = ekf.accel_bias
        up = {'enu': [0, 0, 1.0], 'ned': [0, 0, -1.0], 'nwu': [0, 0, 1.0]}[s.world_frame]
        self.up = np.array(up)
        self.g = s.gravity * self.up
        self.m = ekf.magnetic_reference
        self.gyro_prev = None
        self.r_accel = s.accel_noise ** 2 * np.eye(3)
        self.r_mag = s.mag_noise ** 2 * np.eye(3)

    def predict(self, gyro, dt):
        """Propagate ``q`` (exponential map) and ``P = F P F^T + Q``."""
        y = np.asarray(gyro, dtype=float)
        if self.settings.gyro_step_rate == 'mean' and self.gyro_prev is not None:
            w = 0.5 * (y + self.gyro_prev) - self.bg
        else:
            w = y - self.bg
        self.gyro_prev = y
        rate = np.linalg.norm(w)
        half = 0.5 * rate * dt
        sinc = 0.5 * dt * (1.0 - half * half / 6.0) if half < 1e-4 else np.sin(half) / rate
        q = self.qmul(self.q, np.append(w * sinc, np.cos(half)))
        self.q = q / np.linalg.norm(q)
        f = transition(w, dt, self.settings.a_matrix_block == 'skew')
        self.P = f @ self.P @ f.T + process_noise(self.settings, dt)

    def _update(self, z, h, r, r3=None):
        s = h @ self.P @ h.T + r
        s = 0.5 * (s + s.T)
        s_inv = np.linalg.inv(s)
        k = self.P @ h.T @ s_inv
        if r3 is not None:
            k[0:3] = np.outer(r3, r3) @ k[0:3]
            k[3:9] = 0.0
        self.P = joseph(self.P, k, h, r)
        dx = k @ z
        q = self.qmul(self.q, np.append(dx[0:3], 1.0))
        self.q = q / np.linalg.norm(q)
        self.bg = self.bg + dx[3:6]
        self.ba = self.ba + dx[6:9]
        return z, s, float(z @ s_inv @ z)

    def update_accel(self, accel):
        """Accelerometer update: ``H = [2 [(C g) x], 0, I]``."""
        c = dcm(self.q) @ self.g
        h = np.zeros((3, 9))
        h[:, 0:3] = 2.0 * skew(c)
        h[:, 6:9] = np.eye(3)
        return self._update(np.asarray(accel) - (c + self.ba), h, self.r_accel)

    def update_mag(self, mag):
        """Magnetometer update: ``H = [2 [(C m) x], 0, 0]``, gain projected on the vertical."""
        cq = dcm(self.q)
        c = cq @ self.m
        h = np.zeros((3, 9))
        h[:, 0:3] = 2.0 * skew(c)
        return self._update(np.asarray(mag) - c, h, self.r_mag, r3=cq @ self.up)


def inputs(n, seed=0, frame='enu', dt=0.01):
    """Return gyro, accel, mag (n, 3) of a slowly turning, shaking body (seeded)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    gyro = np.stack([0.5 * np.sin(0.7 * t), 0.3 * np.sin(0.4 * t + 1.0),
                     0.4 * np.sin(0.2 * t + 2.0)], axis=1)
    gyro += np.array([0.01, -0.02, 0.005]) + rng.normal(0.0, 2e-3, (n, 3))
    up = np.array([0.0, 0.0, -1.0 if frame == 'ned' else 1.0])
    north = np.array([0.0, 1.0, 0.0]) if frame == 'enu' else np.array([1.0, 0.0, 0.0])
    angle = np.cumsum(gyro, axis=0) * dt  # a rough attitude, enough to move the vectors
    g_b = 9.80665 * np.stack([np.sin(angle[:, 1]), -np.sin(angle[:, 0]),
                              np.cos(angle[:, 0]) * np.cos(angle[:, 1])], axis=1)
    g_b *= up[2]
    m_w = 5e-5 * (math.cos(1.0) * north - math.sin(1.0) * up)
    m_b = np.stack([m_w[0] * np.cos(angle[:, 2]) + m_w[1] * np.sin(angle[:, 2]),
                    -m_w[0] * np.sin(angle[:, 2]) + m_w[1] * np.cos(angle[:, 2]),
                    np.full(n, m_w[2])], axis=1)
    accel = g_b + rng.normal(0.0, 0.05, (n, 3))
    mag = m_b + rng.normal(0.0, 5e-7, (n, 3))
    return gyro, accel, mag


def _time_steps(f, gyro, accel, mag, dt):
    clock = time.perf_counter
    times = np.empty(len(gyro))
    predict, update_accel, update_mag = f.predict, f.update_accel, f.update_mag
    for k in range(len(gyro)):
        t0 = clock()
        predict(gyro[k], dt)
        update_accel(accel[k])
        update_mag(mag[k])
        times[k] = clock() - t0
    return times


def compare(settings, gyro, accel, mag, dt, product=qmul):
    """Run AttitudeEKF and ReferenceEKF on the same steps; return (times_fast, times_ref, dq, dP).

    ``dq`` and ``dP`` are the largest absolute differences of ``q`` and ``P`` over all steps;
    ``product`` is the reference's quaternion product.
    """
    fast = AttitudeEKF(settings)
    fast.initialize(accel[0], mag[0])
    ref = ReferenceEKF(fast, product)
    clock = time.perf_counter
    n = len(gyro)
    t_fast, t_ref = np.empty(n - 1), np.empty(n - 1)
    dq = dp = 0.0
    for k in range(1, n):
        t0 = clock()
        fast.predict(gyro[k], dt)
        fast.update_accel(accel[k])
        fast.update_mag(mag[k])
        t1 = clock()
        ref.predict(gyro[k], dt)
        ref.update_accel(accel[k])
        ref.update_mag(mag[k])
        t2 = clock()
        t_fast[k - 1], t_ref[k - 1] = t1 - t0, t2 - t1
        if k % 16 == 0 or k == n - 1:
            dq = max(dq, float(np.abs(fast.q - ref.q).max()))
            dp = max(dp, float(np.abs(fast.P - ref.P).max()))
    return t_fast, t_ref, dq, dp


def kernel_events(gyro, accel, mag, dt):
    """Return the steps as kernel ``Events``: mag 0, IMU 0 (initialises), then IMU k, mag k."""
    n = len(gyro)
    kinds = np.empty(2 * n, dtype=np.int8)
    kinds[0::2], kinds[1::2] = layout.IMU, layout.MAG
    kinds[0], kinds[1] = layout.MAG, layout.IMU
    stamps = 1_000_000_000 + np.repeat(np.arange(n, dtype=np.int64), 2) * int(round(dt * 1e9))
    values = np.zeros((2 * n, 6))
    imu = kinds == layout.IMU
    values[imu, 0:3], values[imu, 3:6] = gyro, accel
    values[~imu, 0:3] = mag
    return Events.from_arrays(kinds, stamps, values)


def kernel_timings(settings, gyro, accel, mag, dt):
    """Time the compiled kernel on the same steps; return (per-call times, loop us, dq).

    Per call: one step = ``KernelEKF.imu`` + ``KernelEKF.mag`` (two kernel calls from Python,
    with ``EstimatorCore``'s rules), timed as ``compare`` times AttitudeEKF (median of the
    steps). Loop: one ``run_events`` over all the steps' arrays, the thread's CPU time per
    sample (one long call: its wall time would include every preemption on a shared machine,
    which the medians leave out). ``dq``: the largest difference of the
    final ``q`` from AttitudeEKF's (both paths).
    """
    ev = kernel_events(gyro, accel, mag, dt)
    ref = AttitudeEKF(settings)
    ref.initialize(accel[0], mag[0])
    for k in range(1, len(gyro)):
        ref.predict(gyro[k], dt)
        ref.update_accel(accel[k])
        ref.update_mag(mag[k])
    one = KernelEKF(settings)
    one.mag(int(ev.stamps[0]), mag[0])
    one.imu(int(ev.stamps[1]), gyro[0], accel[0])
    clock = time.perf_counter
    n = len(gyro)
    times = np.empty(n - 1)
    g, a, m = gyro.tolist(), accel.tolist(), mag.tolist()
    st = ev.stamps[0::2].tolist()
    imu, upd = one.imu, one.mag
    for k in range(1, n):
        t0 = clock()
        imu(st[k], g[k], a[k])
        upd(st[k], m[k])
        times[k - 1] = clock() - t0
    dq = float(np.abs(one.q - ref.q).max())
    batch = KernelFilter([settings])
    t0 = time.thread_time()  # CPU time: one long call, so preemption would count in wall time
    batch.run(ev)
    loop_us = (time.thread_time() - t0) / n * 1e6
    dq = max(dq, float(np.abs(batch.state.q[0] - ref.q).max()))
    return times, loop_us, dq


def main(argv=None):
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=100_000, help='filter steps per round')
    ap.add_argument('--rounds', type=int, default=1, help='repeat and report each round')
    ap.add_argument('--frame', default='enu', choices=['enu', 'ned', 'nwu'])
    ap.add_argument('--explicit-product', action='store_true',
                    help='the reference writes the quaternion product out (no np.cross)')
    args = ap.parse_args(argv)
    dt = 0.01
    gyro, accel, mag = inputs(args.steps + 1, frame=args.frame, dt=dt)
    # the reference has no robustness rules: the magnetometer gate (on by default since
    # issue 13) off, as the defaults were before
    settings = FilterSettings(world_frame=args.frame, mag_norm_tolerance=0.0,
                              mag_dip_tolerance=0.0)
    product = 'written out' if args.explicit_product else 'with np.cross'
    print(f'{args.steps} steps (predict + accel + mag update), world frame {args.frame}, '
          f'default settings, reference quaternion product {product}; median of '
          'perf_counter around each step')
    worst = 0.0
    for r in range(args.rounds):
        t_fast, t_ref, dq, dp = compare(settings, gyro, accel, mag, dt,
                                        qmul_explicit if args.explicit_product else qmul)
        mf, mr = np.median(t_fast) * 1e6, np.median(t_ref) * 1e6
        pf, pr = np.percentile(t_fast, 90) * 1e6, np.percentile(t_ref, 90) * 1e6
        print(f'round {r + 1}: AttitudeEKF {mf:6.1f} us (p90 {pf:6.1f})'
              f'  reference numpy {mr:6.1f} us (p90 {pr:6.1f})'
              f'  ratio {mr / mf:5.2f}x  max |dq| {dq:.1e}  max |dP| {dp:.1e}')
        worst = max(worst, dq, dp)
        t_kernel, loop_us, dqk = kernel_timings(settings, gyro, accel, mag, dt)
        mk, pk = np.median(t_kernel) * 1e6, np.percentile(t_kernel, 90) * 1e6
        print(f'round {r + 1}: kernel per call {mk:6.2f} us (p90 {pk:6.2f})'
              f'  kernel loop {loop_us:6.3f} us CPU per sample'
              f'  AttitudeEKF / kernel per call {mf / mk:6.1f}x, / kernel loop '
              f'{mf / loop_us:6.1f}x  max |dq| vs AttitudeEKF {dqk:.1e}')
        worst = max(worst, dqk)
    if worst > 1e-12:
        print(f'FAIL: the two differ by {worst:.1e} > 1e-12')
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
