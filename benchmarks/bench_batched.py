"""Per set-step cost of M parameter sets in one kernel run (the tuner's) against one set's.

One "step" is what a BROAD sample costs: predict + accelerometer update + magnetometer update,
with ``EstimatorCore``'s input rules. Prints the time per step and per set-step of the compiled
kernel (``KernelFilter``, what ``estimator tune`` runs) at 1, 64, 256 and 1024 parameter sets,
against two baselines measured in the same run: the numpy reference
(``KernelFilter(backend='reference')``, the specification) per set-step on the first
``--reference-steps`` steps of 4 sets, and the kernel with one set. Target (issue 12): 0.3 us
per set-step at 1024 sets.

The default settings are the plain filter's; ``--params-file config/broad.yaml`` times the
configuration ``estimator tune`` runs on BROAD (rest detector, low-pass, learned and gated
magnetic reference) on calmer inputs, which its rest detector takes for rest from about step
450 on (``--steps 900`` times about half the steps with the zero-rate update). ``--cpu``
measures the thread's CPU time instead of the wall clock, which other processes on a shared
machine inflate less. Each figure is the best of ``--repeat`` runs.

The kernel runs groups of 8 sets side by side on vectors (``_kernel.lanes()``: 'w4' AVX2 quads
where the processor has them, else 'w2' SSE2 pairs); ``--lanes none`` times the scalar
routines set by set (the loop before the lane groups), ``--lanes w2`` the SSE2 pairs on an
AVX2 machine. The path is printed with the figures.

Usage::

    .venv/bin/python benchmarks/bench_batched.py [--steps 300] [--params-file YAML] [--cpu]
        [--lanes none|w2|w4]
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

from bench_filter import kernel_events  # noqa: E402 (benchmarks/ is the script's folder)
from estimator import tune  # noqa: E402
from estimator.filter import _kernel  # noqa: E402
from estimator.filter.kernel import KernelFilter  # noqa: E402
from estimator.params import load_settings  # noqa: E402
from estimator.settings import FilterSettings  # noqa: E402


def _inputs(n, seed=0):
    rng = np.random.default_rng(seed)
    gyro = rng.normal(0.0, 0.3, (n, 3))
    accel = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.3, (n, 3))
    mag = 4.4e-5 * np.array([0.35, 0.0, -0.94]) + rng.normal(0.0, 1e-6, (n, 3))
    return gyro, accel, mag


def _run_kernel(sets, events, n, clock, repeat, backend='kernel'):
    """Return the best time per step of ``backend`` running ``sets`` over ``events``.

    The events are the steps (mag 0 and IMU 0 initialise, then IMU k, mag k), run by one
    ``KernelFilter.run`` call with ``EstimatorCore``'s input rules.
    """
    best = math.inf
    for _ in range(repeat):
        kf = KernelFilter(sets, backend=backend)
        t0 = clock()
        kf.run(events)
        best = min(best, (clock() - t0) / (n - 1))
    return best


def main(argv=None):
    """Run the benchmark; print one line per configuration."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=300)
    ap.add_argument('--sets', type=int, nargs='+', default=[1, 64, 256, 1024])
    ap.add_argument('--params-file', metavar='YAML',
                    help='start from these settings (e.g. config/broad.yaml)')
    ap.add_argument('--cpu', action='store_true', help='thread CPU time, not wall clock')
    ap.add_argument('--repeat', type=int, default=1, help='best of this many runs')
    ap.add_argument('--reference-steps', type=int, default=100,
                    help="the reference baseline's steps (4 sets; it is slow)")
    ap.add_argument('--lanes', choices=('none', 'w2', 'w4'),
                    help="the kernel's lane path (default: the widest this processor runs)")
    args = ap.parse_args(argv)
    if args.lanes:
        _kernel.lanes(args.lanes)
    gyro, accel, mag = _inputs(args.steps)
    dt = 1.0 / 285.714
    if args.params_file:
        base, _ = load_settings([args.params_file])
        base = tune._mode_settings(base, '9d')  # what the tuner runs (see score_sets)
        # Calm inputs: broad.yaml's rest detector sees rest from about step 450 on.
        gyro *= 0.05
        accel = np.array([0.0, 0.0, 9.81]) + 0.1 * (accel - np.array([0.0, 0.0, 9.81]))
    else:
        base = FilterSettings(gravity=9.81, accel_noise=1.0, learn_magnetic_reference=False,
                              magnetic_field_strength=4.4e-5, magnetic_dip=1.21)
    clock = time.thread_time if args.cpu else time.perf_counter
    events = kernel_events(gyro, accel, mag, dt)
    rng = np.random.default_rng(1)

    def sets_of(m):
        return [base.replaced(gyro_noise=float(10 ** rng.uniform(-4, -2)),
                              accel_noise=float(10 ** rng.uniform(-1, 1))) for _ in range(m)]

    nr = min(args.reference_steps, args.steps)
    ref = _run_kernel(sets_of(4), kernel_events(gyro[:nr], accel[:nr], mag[:nr], dt), nr, clock,
                      1, 'reference') / 4
    print(f'reference M=    4: {ref * 1e6:8.1f} us per set-step (numpy, {nr} steps) '
          f'[baseline]; kernel lane path {_kernel.lanes()}')
    single = None
    for m in args.sets:
        tk = _run_kernel(sets_of(m), events, len(gyro), clock, args.repeat)
        per = tk / m
        single = per if single is None else single
        print(f'kernel    M={m:5d}: {tk * 1e6:8.1f} us per step, {per * 1e6:8.3f} us per '
              f'set-step ({ref / per:8.0f}x the reference, {single / per:5.2f}x the '
              f'first M per set)')


if __name__ == '__main__':
    main()
