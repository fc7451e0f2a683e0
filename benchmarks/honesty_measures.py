r"""Print, per trial, the attitude's errors against its published variance and the measures.

For each bag with ground truth, replayed with the given settings (the node's code path): after
the replay's NEES warm-up, the mean squared tilt and heading error over the mean published
tilt and heading variance (the parts' trace ratios), the heading error's RMS, mean and std;
the fit of the heading error on the net rotation about the world vertical (``a + s theta``:
a gyro scale error s turns the heading by s times the rotation, the consider term of
``published_gyro_scale_sigma``; meaningful in 6D); and per-trial means of the measures the
filter has (rotation rate; the field's norm and dip deviation from its value over the first
20 s, all samples and those the gates would accept, 5 % / 10 deg; the fraction of
magnetometer samples the filter rejected; the external acceleration |a| - g; the time at
rest). Last, for every measure, the pairs of
trials whose squared heading errors differ by more than 4x against the measure's order: any
such pair rules out a published heading variance increasing (or decreasing) with the measure
that puts both trials' heading trace ratios within 0.5-2 (README "Tilt ...").

Usage::

    .venv/bin/python benchmarks/honesty_measures.py ../shared/data/broad/*/ \
        --params-file config/broad.yaml [-p use_mag:=false]
"""

import argparse
from pathlib import Path
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator import metrics, quaternion as qm, replay  # noqa: E402

REST_S = 20.0  # the field's reference: its median over the first REST_S seconds
NORM_GATE, DIP_GATE = 0.05, np.radians(10.0)


def _to_world(q, v):
    """Return the body vectors ``v`` (n, 3) in the world frame of attitudes ``q`` (n, 4)."""
    return np.einsum('nji,nj->ni', qm.rotation_matrix(q), v)


def _raw(bag):
    """Return ``(imu stamps, gyro, accel, mag stamps, mag)`` of a bag (ns, rad/s, m/s^2, T)."""
    inp = replay.load_inputs(bag)
    imu = [(t, m) for t, k, m in inp.events if k == replay._IMU]
    mag = [(t, m) for t, k, m in inp.events if k != replay._IMU]
    vec = (lambda v: (v.x, v.y, v.z))
    return (np.array([t for t, _ in imu]), np.array([vec(m.angular_velocity) for _, m in imu]),
            np.array([vec(m.linear_acceleration) for _, m in imu]),
            np.array([t for t, _ in mag], dtype=np.int64).reshape(-1),
            np.array([vec(m.magnetic_field) for _, m in mag]).reshape(-1, 3))


def trial(bag, params_files, overrides):
    """Return ``(row of numbers, {measure: value}, squared heading error)`` of one bag."""
    fs, ns, _ = replay.settings_for_bag(bag, params_files, overrides)
    r = replay.replay_bag(bag, None, fs, ns, sidecar=None)
    idx, qt, _ = replay.matched_truth(r)
    st = r.stamps_ns[idx]
    t = (st - r.stamps_ns[0]) * 1e-9
    warm = t >= replay.NEES_WARMUP_S
    ev = metrics.rotation_vector_world(metrics.error_quaternion(r.q[idx], qt))[warm]
    cov = r.orientation_covariance[idx].reshape(-1, 3, 3)[warm]
    rejected = r.counters.get('mag_disturbed', 0) / max(r.n_estimates, 1)
    imu_t, gyro, accel, mag_t, mag = _raw(bag)
    j = np.clip(np.searchsorted(imu_t, st), 0, len(imu_t) - 1)
    rate_v = _to_world(qt, gyro[j])[:, 2]
    theta = np.cumsum(rate_v * np.diff(st, prepend=st[0]) * 1e-9)[warm]
    theta -= theta[0]
    g, a = np.linalg.norm(gyro[j], axis=1)[warm], np.linalg.norm(accel[j], axis=1)[warm]
    tilt2, head2 = np.mean(np.sum(ev[:, :2] ** 2, axis=1)), np.mean(ev[:, 2] ** 2)
    fit, *_ = np.linalg.lstsq(np.stack((np.ones_like(theta), theta), axis=1), ev[:, 2],
                              rcond=None)
    resid = ev[:, 2] - fit[0] - fit[1] * theta
    row = [tilt2 / np.mean(cov[:, 0, 0] + cov[:, 1, 1]), np.degrees(np.sqrt(head2)),
           head2 / np.mean(cov[:, 2, 2]), np.degrees(np.mean(ev[:, 2])),
           np.degrees(np.std(ev[:, 2])), np.degrees(np.sqrt(np.mean(theta ** 2))),
           100.0 * fit[1], np.degrees(np.sqrt(np.mean(resid ** 2)))]
    meas = {'rate deg/s': np.degrees(np.sqrt(np.mean(g ** 2))), 'rejected': rejected,
            'ext acc m/s^2': np.sqrt(np.mean((a - fs.gravity) ** 2)),
            'rest': float(np.mean(g < 0.05))}
    if len(mag_t):
        k = np.clip(np.searchsorted(mag_t, st), 0, len(mag_t) - 1)
        mw = _to_world(qt, mag[k])
        norm = np.linalg.norm(mag[k], axis=1)
        dip = np.arctan2(mw[:, 2], np.hypot(mw[:, 0], mw[:, 1]))
        first = t < REST_S
        dn = (norm / np.median(norm[first]) - 1.0)[warm]
        dd = (dip - np.median(dip[first]))[warm]
        ok = (np.abs(dn) < NORM_GATE) & (np.abs(dd) < DIP_GATE)
        meas.update({'norm dev %': 100.0 * np.mean(np.abs(dn)),
                     'dip dev deg': np.degrees(np.mean(np.abs(dd))),
                     'accepted norm dev %': 100.0 * np.mean(np.abs(dn[ok])),
                     'accepted dip dev deg': np.degrees(np.mean(np.abs(dd[ok])))})
    return row, meas, head2


HEADER = ('tilt ratio', 'heading RMS deg', 'heading ratio', 'heading mean deg',
          'heading std deg', 'net vertical rotation RMS deg', 'fit s %', 'fit residual deg')


def main(argv=None):
    """Print the per-trial table and the measures' order check."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('bags', nargs='+', help='bag folders with ground truth')
    ap.add_argument('--params-file', action='append', default=[], help='parameter file')
    ap.add_argument('-p', action='append', default=[], dest='overrides', help='NAME:=VALUE')
    args = ap.parse_args(argv)
    rows, meas, head2 = {}, {}, {}
    for bag in args.bags:
        name = Path(bag.rstrip('/')).name[:2]
        rows[name], meas[name], head2[name] = trial(bag, args.params_file, args.overrides)
    print('| trial | ' + ' | '.join(HEADER) + ' |')
    print('|---' * (len(HEADER) + 1) + '|')
    for name, row in rows.items():
        print(f'| {name} | ' + ' | '.join(f'{v:.3g}' for v in row) + ' |')
    names = list(rows)
    for m in meas[names[0]]:
        v = {n: meas[n][m] for n in names}
        up = [f'{a}<{b}' for a in names for b in names if v[a] < v[b] and head2[a] > 4 * head2[b]]
        dn = [f'{a}<{b}' for a in names for b in names if v[a] < v[b] and head2[b] > 4 * head2[a]]
        print(f'{m}: ' + ' '.join(f'{n} {v[n]:.3g}' for n in names))
        print('  against an increasing rule: ' + (' '.join(up) or 'none'))
        print('  against a decreasing rule: ' + (' '.join(dn) or 'none'))
    return 0


if __name__ == '__main__':
    sys.exit(main())
