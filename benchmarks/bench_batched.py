"""Per set-step cost of the batched filter (the tuner's) against the single filter's step.

One "step" is what a BROAD sample costs: ``predict`` + ``update_accel`` + ``update_mag``.
Prints the time per step and per set-step at 1, 64, 256 and 1024 parameter sets, and the
single ``AttitudeEKF`` step measured in the same run. Target (performance issue): 0.3 us per
set-step at 1024 sets.

Usage::

    .venv/bin/python benchmarks/bench_batched.py [--steps 300]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator.batched import BatchedEKF  # noqa: E402
from estimator.ekf import AttitudeEKF  # noqa: E402
from estimator.settings import FilterSettings  # noqa: E402


def _inputs(n, seed=0):
    rng = np.random.default_rng(seed)
    gyro = rng.normal(0.0, 0.3, (n, 3))
    accel = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.3, (n, 3))
    mag = 4.4e-5 * np.array([0.35, 0.0, -0.94]) + rng.normal(0.0, 1e-6, (n, 3))
    return gyro, accel, mag


def _run(f, gyro, accel, mag, dt):
    f.initialize(accel[0], mag[0])
    t0 = time.perf_counter()
    for k in range(1, len(gyro)):
        f.predict(gyro[k], dt)
        f.update_accel(accel[k])
        f.update_mag(mag[k])
    return (time.perf_counter() - t0) / (len(gyro) - 1)


def main(argv=None):
    """Run the benchmark; print one line per configuration."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=300)
    ap.add_argument('--sets', type=int, nargs='+', default=[1, 64, 256, 1024])
    args = ap.parse_args(argv)
    gyro, accel, mag = _inputs(args.steps)
    dt = 1.0 / 285.714
    base = FilterSettings(gravity=9.81, accel_noise=1.0, learn_magnetic_reference=False,
                          magnetic_field_strength=4.4e-5, magnetic_dip=1.21)
    single = _run(AttitudeEKF(base), gyro, accel, mag, dt)
    print(f'single AttitudeEKF: {single * 1e6:8.1f} us per step')
    rng = np.random.default_rng(1)
    for m in args.sets:
        sets = [base.replaced(gyro_noise=float(10 ** rng.uniform(-4, -2)),
                              accel_noise=float(10 ** rng.uniform(-1, 1)))
                for _ in range(m)]
        t = _run(BatchedEKF(sets), gyro, accel, mag, dt)
        print(f'batched M={m:5d}: {t * 1e6:8.1f} us per step, {t / m * 1e6:8.3f} us per '
              f'set-step ({single / (t / m):6.1f}x the single filter per set)')


if __name__ == '__main__':
    main()
