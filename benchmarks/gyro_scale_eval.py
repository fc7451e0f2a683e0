r"""Grid of the gyro scale-factor calibration (``gyro_scale_x``, ``gyro_scale_z``) on BROAD.

Runs every grid point of ``gyro_scale_x`` x ``gyro_scale_z`` (``1 + e`` for the errors given)
on top of the parameter files, on every trial of the BROAD folder in 9D and 6D (the kernel
path of ``estimator evaluate``: ``broad_eval.run_filter``), and prints per point the means of
the 6D and 9D BROAD RMSE and of the 9D BROAD inclination, then a leave-one-out: for each
trial, the point chosen on the other trials alone (the lowest 6D mean among the points whose
9D mean and inclination mean on those trials are no worse than the first point's, which
must be the files' own setting), scored on the left-out trial.

Usage::

    .venv/bin/python benchmarks/gyro_scale_eval.py --params-file config/broad.yaml \
        --x 0 0.0005 0.001 --z 0 0.0005 0.001 --jobs 2
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import itertools
import json
from pathlib import Path
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO, REPO / 'benchmarks'):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import broad_eval  # noqa: E402
from estimator import metrics, params  # noqa: E402


def score(job):
    """Return ``(trial, x, z, 6D, 9D, 9D inclination)`` (deg) of one trial at one point.

    :param job: ``(trial, base parameter dict, x error, z error, broad folder)``.
    """
    name, base, ex, ez, broad_dir = job
    d = broad_eval.load_trial(name, broad_dir)
    intervals = [tuple(int(v) for v in iv) for iv in d['intervals']]
    out = {}
    for mode in ('6d', '9d'):
        p = dict(base, use_mag=(mode == '9d'), gyro_scale_x=1.0 + ex, gyro_scale_z=1.0 + ez)
        frame = str(d['world_frame'])
        if 'world_frame' not in base and frame:
            p['world_frame'] = frame
        fs, ns = params.settings_from_parameters(p)
        stamps, q, _ = broad_eval.run_filter(fs, ns, d)
        out[mode] = metrics.broad_rmse(stamps, q, d['ref_stamps'], d['ref_q'], intervals,
                                       mode).rmse_deg
        if mode == '9d':
            out['incl'] = metrics.broad_rmse(stamps, q, d['ref_stamps'], d['ref_q'],
                                             intervals, 'inclination').rmse_deg
    return name, ex, ez, out['6d'], out['9d'], out['incl']


def leave_one_out(grid, trials):
    """Return ``{trial: (point, 6D, 9D, inclination)}`` at the point chosen on the others.

    The chosen point: the lowest 6D mean on the other trials among the points whose 9D and
    inclination means there are no worse than the first point's.

    :param grid: ``{point: (6D (T,), 9D (T,), incl (T,))}``, insertion order; the first point
        is the reference.
    :param trials: the trial names, in the arrays' order.
    """
    points = list(grid)
    ref = grid[points[0]]
    out = {}
    for k, name in enumerate(trials):
        keep = np.arange(len(trials)) != k
        best = None
        for pt in points:
            r6, r9, ri = (np.asarray(a)[keep] for a in grid[pt])
            if r9.mean() > np.asarray(ref[1])[keep].mean() + 1e-12 or \
                    ri.mean() > np.asarray(ref[2])[keep].mean() + 1e-12:
                continue
            if best is None or r6.mean() < best[1]:
                best = (pt, r6.mean())
        pt = best[0]
        out[name] = (pt, grid[pt][0][k], grid[pt][1][k], grid[pt][2][k])
    return out


def main(argv=None):
    """Parse the command line, run the grid, print the means and the leave-one-out."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--params-file', action='append', default=[])
    ap.add_argument('--x', type=float, nargs='+', default=[0.0, 0.0005, 0.001],
                    help='errors e of gyro_scale_x = 1 + e (the first point: the first x, z)')
    ap.add_argument('--z', type=float, nargs='+', default=[0.0, 0.0005, 0.001])
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--broad-dir', default=str(broad_eval.BROAD_DIR))
    ap.add_argument('--json', default=None, help='also write the grid to this JSON file')
    args = ap.parse_args(argv)
    base = params.merge_parameters(args.params_file, ())
    trials = broad_eval._index_trials(args.broad_dir)
    pts = list(itertools.product(args.x, args.z))
    jobs = [(t, base, ex, ez, args.broad_dir) for ex, ez in pts for t in trials]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(score, jobs))
    grid = {pt: ([], [], []) for pt in pts}
    for _, ex, ez, r6, r9, ri in rows:
        for arr, v in zip(grid[(ex, ez)], (r6, r9, ri)):
            arr.append(v)
    print('| gyro_scale_x | gyro_scale_z | 6D | 9D | incl | 6D per trial |')
    print('|---|---|---|---|---|---|')
    for (ex, ez), (r6, r9, ri) in grid.items():
        print(f'| {1 + ex:.4f} | {1 + ez:.4f} | {np.mean(r6):.3f} | {np.mean(r9):.3f} | '
              f'{np.mean(ri):.3f} | ' + ' '.join(f'{v:.2f}' for v in r6) + ' |')
    loo = leave_one_out(grid, trials)
    print('\nleave-one-out (point chosen on the other trials):')
    for name, (pt, r6, r9, ri) in loo.items():
        print(f'{name[:2]} x {1 + pt[0]:.4f} z {1 + pt[1]:.4f}: 6D {r6:.3f} 9D {r9:.3f} '
              f'incl {ri:.3f}')
    means = np.mean([v[1:] for v in loo.values()], axis=0)
    print(f'mean: 6D {means[0]:.3f} 9D {means[1]:.3f} incl {means[2]:.3f}')
    if args.json:
        Path(args.json).write_text(json.dumps(
            {f'{ex}|{ez}': dict(zip(('6d', '9d', 'incl'), v)) for (ex, ez), v in grid.items()},
            indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
