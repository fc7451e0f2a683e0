r"""BROAD scores and heading honesty of magnetometer-disturbance variants, through the kernel.

Every variant is one set of one ``KernelFilter`` run per trial and mode (the sets share the
events; their bool/str settings must agree), in the order ``EstimatorCore`` gets a BROAD bag
(the IMU message, then the magnetometer message of the same stamp). Per variant and mode it
prints BROAD's score per trial and the mean, next to VQF's; then per variant (9D) the
references renewed by a new field (``mag_new_field_renewals``), by the deprecated timeout,
the samples used with a reduced gain and the heading honesty over the scored samples: the
fraction of heading errors inside +-1.96 published sigma (world vertical) and
``mean(err^2) / mean(var)``.

Usage::

    .venv/bin/python benchmarks/mag_disturbance_eval.py --params-file config/broad.yaml \
        --variant shipped --variant no_new_field -p mag_new_field_time:=0.0

``--variant NAME`` starts a new group of ``-p NAME:=VALUE`` overrides on top of the files.
"""

import argparse
import json
import math
from pathlib import Path
import sys
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator import bag, metrics, params  # noqa: E402
from estimator.filter import layout  # noqa: E402
from estimator.filter.kernel import Events, KernelFilter  # noqa: E402

BROAD_DIR = REPO.parent / 'shared' / 'data' / 'broad'
# BROAD README anchors (VQF 2.1.2 defaults), degrees, per trial prefix: (9D, 6D).
VQF = {'02': (1.38, 0.63), '04': (1.07, 3.92), '07': (1.75, 1.55), '08': (3.34, 7.92),
       '10': (1.80, 1.06), '15': (2.31, 1.51), '24': (1.55, 0.84), '26': (1.75, 1.06),
       '30': (2.57, 5.21), '32': (7.67, 2.09)}
STATE_COUNTS = ('mag_new_field_renewals', 'mag_reference_renewals', 'mag_reduced_gain_updates',
                'skipped_mag_disturbed')


def trial_events(folder):
    """Return ``(Events, imu stamps, reference stamps, reference q, intervals)`` of a trial."""
    t = bag.read_topic_arrays(folder, ['/imu/data_raw', '/imu/mag', '/ground_truth/pose'])
    imu, mag, gt = t['/imu/data_raw'], t['/imu/mag'], t['/ground_truth/pose']
    n, n_mag = len(imu['stamps_ns']), len(mag['stamps_ns'])
    kinds = np.concatenate([np.full(n, layout.IMU), np.full(n_mag, layout.MAG)])
    stamps = np.concatenate([imu['stamps_ns'], mag['stamps_ns']])
    values = np.zeros((n + n_mag, 6))
    values[:n, 0:3], values[:n, 3:6], values[n:, 0:3] = imu['gyro'], imu['accel'], mag['mag']
    order = np.lexsort((kinds, stamps))  # by stamp, the IMU message first
    ev = Events.from_arrays(kinds[order], stamps[order], values[order])
    return (ev, imu['stamps_ns'], gt['stamps_ns'], gt['q'],
            metrics.load_broad_intervals(folder))


def heading_honesty(q_est, cov, q_ref):
    """Return (fraction of |heading error| <= 1.96 sigma, mean(err^2) / mean(var)).

    :param q_est: (N, 4) estimates; ``cov`` (N, 3, 3) orientation covariance, world axes,
        rad^2; ``q_ref`` (N, 4) truth (world z is the vertical: ENU).
    """
    err = metrics.angle_errors(q_est, q_ref).heading
    var = cov[:, 2, 2]
    inside = float(np.mean(err * err <= 1.96 ** 2 * var))
    return inside, float(np.mean(err * err) / np.mean(var))


def run_trial(folder, variants, mode):
    """Return per variant ``(score, counts, honesty)`` of one trial in one mode."""
    ev, stamps, ref_stamps, ref_q, intervals = trial_events(folder)
    settings = [params.settings_from_parameters(dict(v, use_mag=(mode == '9d')))[0]
                for v in variants.values()]
    kf = KernelFilter(settings)
    out = kf.run(ev, record='imu', record_mode='full')
    rec = out.record
    scored = metrics.in_intervals(ref_stamps, intervals)
    pos = np.searchsorted(stamps, ref_stamps[scored])
    rows = []
    for k in range(len(settings)):
        view = layout.View(layout.RECORD, rec[:, k, :])
        q = view.q
        score = metrics.broad_rmse(stamps, q, ref_stamps, ref_q, intervals, mode).rmse_deg
        counts = {c: int(getattr(kf.state, c)[k]) for c in STATE_COUNTS}
        honesty = heading_honesty(q[pos], view.orientation_covariance[pos],
                                  ref_q[scored]) if mode == '9d' else (math.nan, math.nan)
        rows.append((score, counts, honesty))
    return rows


class _Variant(argparse.Action):
    """``--variant NAME`` opens a group; ``-p`` appends to the group opened last."""

    def __call__(self, parser, namespace, values, option_string=None):
        groups = getattr(namespace, 'groups', None) or [('given', [])]
        if self.dest == 'variant':
            if groups == [('given', [])]:
                groups = []
            groups.append((values, []))
        else:
            groups[-1][1].append(values)
        namespace.groups = groups


def main(argv=None):
    """Run the variants on the trials; print the tables; return the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--params-file', action='append', default=[])
    ap.add_argument('--mode', choices=('9d', '6d', 'both'), default='both')
    ap.add_argument('--broad-dir', default=str(BROAD_DIR))
    ap.add_argument('--trials', nargs='*', default=None, help='trial name prefixes')
    ap.add_argument('--json', default=None, help='also write the results to this file')
    ap.add_argument('--variant', action=_Variant, help='start a new variant NAME')
    ap.add_argument('-p', dest='override', action=_Variant,
                    help='NAME:=VALUE override of the current variant')
    args = ap.parse_args(argv)
    groups = getattr(args, 'groups', None) or [('given', [])]
    base = params.merge_parameters(args.params_file, ())
    variants = {n: dict(base, **params.merge_parameters((), ov)) for n, ov in groups}
    index = json.loads((Path(args.broad_dir) / 'index.json').read_text())
    trials = [t['trial'] for t in index['trials']
              if not args.trials or any(t['trial'].startswith(p) for p in args.trials)]
    modes = ('9d', '6d') if args.mode == 'both' else (args.mode,)
    t0 = time.time()
    res = {(v, m): [] for m in modes for v in variants}
    for m in modes:
        for t in trials:
            for v, row in zip(variants, run_trial(Path(args.broad_dir) / t, variants, m)):
                res[(v, m)].append(row)
    short = [t[:2] for t in trials]
    print('| variant | mode | ' + ' | '.join(short) + ' | mean |')
    print('|---|---|' + '---|' * (len(short) + 1))
    for (v, m), rows in res.items():
        s = [r[0] for r in rows]
        print(f'| {v} | {m} | ' + ' | '.join(f'{x:.2f}' for x in s) + f' | **{np.mean(s):.2f}** |')
    for m in modes:
        a = [VQF.get(t, (math.nan, math.nan))[m == '6d'] for t in short]
        print(f'| VQF 2.1.2 (README) | {m} | ' + ' | '.join(f'{x:.2f}' for x in a)
              + f' | {np.mean(a):.2f} |')
    print(f'\n{len(trials) * len(modes)} kernel runs of {len(variants)} sets in '
          f'{time.time() - t0:.0f} s')
    for (v, m), rows in res.items():
        if m != '9d':
            continue
        counts = {c: [r[1][c] for r in rows] for c in STATE_COUNTS}
        print(f'{v} 9d: ' + ', '.join(f'{c} {counts[c]}' for c in STATE_COUNTS))
        print(f'{v} 9d: heading inside 1.96 sigma ' + ' '.join(f'{r[2][0]:.2f}' for r in rows)
              + '; err^2/var ' + ' '.join(f'{r[2][1]:.2g}' for r in rows))
    if args.json:
        Path(args.json).write_text(json.dumps({f'{v}|{m}': rows for (v, m), rows in
                                               res.items()}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
