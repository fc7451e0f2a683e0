"""One filter step of the compiled kernel against the numpy reference and VQF, in one run.

One step is predict + accelerometer update + magnetometer update, as a BROAD sample or an IMU
message with a magnetometer sample costs, with ``EstimatorCore``'s input rules (default
settings, a slowly turning, shaking body at 100 Hz). Measured in the same process, on the
same steps:

* the baseline: the numpy reference (``estimator.filter.reference``, the specification the
  kernel is tested against), one step called from Python (``KernelEKF(backend='reference')``:
  ``.imu`` + ``.mag``), median of ``perf_counter`` around each step, on the first
  ``--reference-steps`` steps (it is slow);
* the kernel, one step called from Python (``KernelEKF.imu`` + ``.mag``: two kernel calls),
  median as above, and the kernel's own loop over the steps' arrays (one
  ``KernelFilter.run`` call), the thread's CPU time per sample (one long call: its wall time
  would include every preemption on a shared machine, which the medians leave out);
* VQF 2.1.2 (``pip install -r benchmarks/requirements.txt``; skipped when not installed) on
  the same samples: its per-sample Python loop (``VQF.update``, median) and ``updateBatch``
  (CPU time per sample).

Printed: each figure, the ratios to the reference and to VQF, and the largest difference of
the kernel's final ``q`` from the reference's on the reference's steps (they must agree to
1e-12: exit code 1 otherwise). Issue 12 targets: <= 3 us per call, <= 0.7 us per sample in the
loop, faster than VQF in both.

Usage::

    .venv/bin/python benchmarks/bench_filter.py [--steps 100000] [--reference-steps 3000]
        [--rounds 1] [--frame enu]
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

from estimator.filter import layout  # noqa: E402
from estimator.filter.kernel import Events, KernelEKF, KernelFilter  # noqa: E402
from estimator.settings import FilterSettings  # noqa: E402

try:
    from vqf import VQF
except ImportError:  # a benchmark-only dependency (benchmarks/requirements.txt)
    VQF = None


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


def per_call(settings, gyro, accel, mag, dt, backend):
    """Time one step called from Python with ``backend``; return (times (n - 1,), final q).

    A step is ``KernelEKF.imu`` + ``KernelEKF.mag`` (the node's per-message path) after the
    first sample's field and IMU message initialised the filter.
    """
    one = KernelEKF(settings, backend=backend)
    t_ns = int(round(dt * 1e9))
    stamps = (1_000_000_000 + np.arange(len(gyro), dtype=np.int64) * t_ns).tolist()
    one.mag(stamps[0], mag[0])
    one.imu(stamps[0], gyro[0], accel[0])
    clock = time.perf_counter
    n = len(gyro)
    times = np.empty(n - 1)
    g, a, m = gyro.tolist(), accel.tolist(), mag.tolist()
    imu, upd = one.imu, one.mag
    for k in range(1, n):
        t0 = clock()
        imu(stamps[k], g[k], a[k])
        upd(stamps[k], m[k])
        times[k - 1] = clock() - t0
    return times, one.q


def kernel_loop(settings, gyro, accel, mag, dt):
    """Return (CPU us per sample, final q) of one ``KernelFilter.run`` over all the steps."""
    ev = kernel_events(gyro, accel, mag, dt)
    kf = KernelFilter([settings])
    t0 = time.thread_time()
    kf.run(ev)
    return (time.thread_time() - t0) / len(gyro) * 1e6, kf.state.q[0].copy()


def vqf_timings(gyro, accel, mag, dt):
    """Return VQF's (per-sample Python loop times, updateBatch CPU us per sample), or None."""
    if VQF is None:
        return None
    f = VQF(dt)
    clock = time.perf_counter
    n = len(gyro)
    times = np.empty(n)
    g, a, m = (np.ascontiguousarray(x) for x in (gyro, accel, mag))
    update = f.update
    for k in range(n):
        t0 = clock()
        update(g[k], a[k], m[k])
        times[k] = clock() - t0
    batch = VQF(dt)
    t0 = time.thread_time()
    batch.updateBatch(g, a, m)
    return times, (time.thread_time() - t0) / n * 1e6


def main(argv=None):
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=100_000, help='filter steps per round')
    ap.add_argument('--reference-steps', type=int, default=3000,
                    help="the reference's steps (the first of them; it is slow)")
    ap.add_argument('--rounds', type=int, default=1, help='repeat and report each round')
    ap.add_argument('--frame', default='enu', choices=['enu', 'ned', 'nwu'])
    args = ap.parse_args(argv)
    dt = 0.01
    gyro, accel, mag = inputs(args.steps + 1, frame=args.frame, dt=dt)
    settings = FilterSettings(world_frame=args.frame)
    nr = min(args.reference_steps, args.steps) + 1
    print(f'{args.steps} steps (predict + accel + mag update, the input rules of '
          f'EstimatorCore), world frame {args.frame}, default settings; per call: median of '
          'perf_counter around each step; loop: thread CPU time per sample; the reference on '
          f'the first {nr - 1} steps')
    if VQF is None:
        print('VQF not installed (pip install -r benchmarks/requirements.txt): its lines are '
              'skipped')
    worst = 0.0
    for r in range(args.rounds):
        t_ref, q_ref = per_call(settings, gyro[:nr], accel[:nr], mag[:nr], dt, 'reference')
        t_k, q_k = per_call(settings, gyro, accel, mag, dt, 'kernel')
        _, q_k_ref = per_call(settings, gyro[:nr], accel[:nr], mag[:nr], dt, 'kernel')
        loop_us, q_loop = kernel_loop(settings, gyro, accel, mag, dt)
        dq = max(float(np.abs(q_k_ref - q_ref).max()), float(np.abs(q_loop - q_k).max()))
        worst = max(worst, dq)
        mr, mk = np.median(t_ref) * 1e6, np.median(t_k) * 1e6
        pr, pk = np.percentile(t_ref, 90) * 1e6, np.percentile(t_k, 90) * 1e6
        print(f'round {r + 1}: reference per call {mr:8.1f} us (p90 {pr:8.1f})  [baseline]')
        print(f'round {r + 1}: kernel per call    {mk:8.2f} us (p90 {pk:8.2f})  '
              f'{mr / mk:7.1f}x the reference')
        print(f'round {r + 1}: kernel loop        {loop_us:8.3f} us CPU per sample  '
              f'{mr / loop_us:7.1f}x the reference per call  '
              f'max |dq| kernel vs reference {dq:.1e}')
        v = vqf_timings(gyro, accel, mag, dt)
        if v is not None:
            mv, loop_v = np.median(v[0]) * 1e6, v[1]
            print(f'round {r + 1}: VQF per call       {mv:8.2f} us  '
                  f'(kernel / VQF time per call {mk / mv:5.2f}; < 1: the kernel is faster)')
            print(f'round {r + 1}: VQF updateBatch    {loop_v:8.3f} us CPU per sample  '
                  f'(kernel loop / VQF updateBatch {loop_us / loop_v:5.2f})')
    if not worst <= 1e-12 or math.isnan(worst):
        print(f'FAIL: the kernel and the reference differ by {worst:.1e} > 1e-12')
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
