r"""Measure how long a bag's gyro samples lag its ground truth (the ``gyro_delay`` setting).

For each bag with ground truth: the true body rate of every pair of consecutive ground-truth
samples (the rotation between them over their stamp difference, i.e. the mean rate at their
midpoint), against the gyro linearly interpolated at the midpoint plus a shift; the shift
with the smallest RMS difference (the gyro bias removed as the median difference) is the lag.
Prints the lag per bag in ms (positive: the gyro reports the motion that late) and the RMS at
no shift and at the lag (deg/s).

Usage::

    .venv/bin/python benchmarks/gyro_lag.py ../shared/data/broad/*/
"""

import argparse
from pathlib import Path
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator import quaternion as qm, replay  # noqa: E402

SHIFTS_S = np.arange(-10.0, 10.05, 0.1) * 1e-3  # candidate lags, s


def true_rates(stamps_ns, q):
    """Return ``(midpoint stamps s (m,), body rates rad/s (m, 3))`` of consecutive truth.

    :param stamps_ns: ground-truth stamps, int ns, increasing (n,).
    :param q: ground-truth orientations x, y, z, w (n, 4).
    """
    t = stamps_ns * 1e-9
    dt = np.diff(t)
    ok = dt > 0.0
    dq = qm.multiply(qm.inverse(q[:-1][ok]), q[1:][ok])
    dq = np.where(dq[:, 3:] < 0.0, -dq, dq)
    vec = np.linalg.norm(dq[:, :3], axis=1)
    angle = 2.0 * np.arctan2(vec, dq[:, 3])
    axis = dq[:, :3] / np.maximum(vec, 1e-12)[:, None]
    return 0.5 * (t[:-1][ok] + t[1:][ok]), axis * (angle / dt[ok])[:, None]


def gyro_lag(path):
    """Return ``(lag s, rms at no shift, rms at the lag)`` (rad/s) of one bag.

    :param path: a bag folder with an IMU topic and ground truth.
    :raises ValueError: without ground truth.
    """
    inputs = replay.load_inputs(path)
    if inputs.gt_stamps_ns is None or len(inputs.gt_stamps_ns) < 3:
        raise ValueError(f'{path}: no ground truth')
    imu = [(t, m) for t, kind, m in inputs.events if kind == replay._IMU]
    ts = np.array([t for t, _ in imu]) * 1e-9
    gyro = np.array([(m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z)
                     for _, m in imu])
    tm, w = true_rates(inputs.gt_stamps_ns, inputs.gt_q)
    rms = []
    for shift in SHIFTS_S:
        g = np.column_stack([np.interp(tm + shift, ts, gyro[:, j]) for j in range(3)])
        d = g - w
        d -= np.median(d, axis=0)
        rms.append(float(np.sqrt(np.mean(np.sum(d * d, axis=1)))))
    best = int(np.argmin(rms))
    return float(SHIFTS_S[best]), rms[int(np.argmin(np.abs(SHIFTS_S)))], rms[best]


def main(argv=None):
    """Print the gyro lag of every bag given."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('bags', nargs='+', help='bag folders with ground truth')
    args = parser.parse_args(argv)
    print('bag | lag (ms) | rms at 0 (deg/s) | rms at the lag (deg/s)')
    for path in args.bags:
        lag, rms0, rms = gyro_lag(Path(path))
        print(f'{Path(path).name} | {lag * 1e3:.1f} | {np.degrees(rms0):.2f} | '
              f'{np.degrees(rms):.2f}')


if __name__ == '__main__':
    main()
