"""Evaluate one settings file on many bags with ground truth: a per-bag table and the mean.

Replays every bag through ``estimator.replay.replay_bag`` (the node's code path, one
``EstimatorCore`` per bag) with the settings of ``--params-file`` / ``-p`` and prints, per bag:
the scored samples (ground-truth samples matched by an estimate of their stamp), the
sign-invariant attitude error RMSE over the whole recording (total, inclination, heading;
degrees), BROAD's score over the movement intervals where a sidecar ``<bag>.broad.json`` lies
beside the bag (9D with ``use_mag``, heading-aligned 6D without) and BROAD's inclination
(``B-incl``: the heading part removed, movement intervals only), the covariance honesty of
the full attitude after ``replay.NEES_WARMUP_S`` (``NEES`` the mean NEES, consistent: 3;
``in95`` the fraction inside the 95 % chi-square band; ``trace`` the empirical over the
published trace; per part in ``--json``), and the number of counted rejections (every counter
of the core: rejected or dropped messages, skipped updates, re-initialisations). The last row
is the mean over the bags (BROAD's over the bags with a sidecar). ``--json`` prints one JSON
object instead, ``--csv`` CSV rows. The bags run in parallel on the executor
(``--workers``, ``--ray``); each is read where it is. A progress bar over the bags appears on
stderr when it is a terminal.

Exit codes: 0 success; 2 bad arguments, a missing bag, or a bag that could not be evaluated
(its row says why; the other bags are still printed).
"""

import csv
import io
import json
import math
from pathlib import Path
import sys

from estimator import executor as ex
from estimator import replay
from estimator.params import load_settings

PROG = 'estimator evaluate'
# Columns of the table (and of --csv): key, header, format.
COLUMNS = (('bag', 'bag', '{}'), ('samples', 'samples', '{:d}'),
           ('rmse_deg', 'RMSE', '{:.3f}'), ('inclination_rmse_deg', 'incl', '{:.3f}'),
           ('heading_rmse_deg', 'heading', '{:.3f}'), ('broad_rmse_deg', 'BROAD', '{:.3f}'),
           ('broad_inclination_deg', 'B-incl', '{:.3f}'), ('nees_mean', 'NEES', '{:.2f}'),
           ('nees_inside', 'in95', '{:.3f}'), ('nees_trace_ratio', 'trace', '{:.2f}'),
           ('rejected', 'rejected', '{:d}'))
MEAN_KEYS = ('samples', 'rmse_deg', 'inclination_rmse_deg', 'heading_rmse_deg',
             'broad_rmse_deg', 'broad_inclination_deg', 'nees_mean', 'nees_inside',
             'nees_trace_ratio', 'rejected')


def evaluate_bag(path, filter_settings, node_settings, parameters=None):
    """Replay one bag and return its row (a small dict; the unit of work of ``evaluate``).

    :param path: the bag folder, read where it is (a path every worker can read).
    :param filter_settings: ``FilterSettings``; ``node_settings``: ``NodeSettings``.
    :param parameters: None, or ``(params_files, overrides, node_name, namespace)`` to replay
        with the settings ``replay.settings_for_bag`` makes of them for this bag (the world
        frame its metadata declares unless the parameters set one), resolved here in the
        task rather than in the calling process (it opens the bag); when the bag's metadata
        cannot be read, ``filter_settings`` / ``node_settings`` are used and the replay says
        why.
    :returns: ``{'bag', 'path', 'samples', 'missing', 'rmse_deg', 'inclination_rmse_deg',
        'heading_rmse_deg', 'max_error_deg', 'broad_mode', 'broad_rmse_deg',
        'broad_inclination_deg', 'broad_scored', 'nees_mean', 'nees_inside',
        'nees_trace_ratio', 'nees', 'rejected', 'counters', 'error'}``; ``error`` is None or
        why the bag could not be scored (then the scores are None). ``nees_*`` are the full
        attitude's honesty scores (``replay.score``), ``nees`` has them per part.
    """
    path = Path(path)
    row = {'bag': path.name, 'path': str(path), 'samples': 0, 'missing': 0, 'rmse_deg': None,
           'inclination_rmse_deg': None, 'heading_rmse_deg': None, 'max_error_deg': None,
           'broad_mode': None, 'broad_rmse_deg': None, 'broad_inclination_deg': None,
           'broad_scored': 0, 'nees_mean': None, 'nees_inside': None, 'nees_trace_ratio': None,
           'nees': None, 'rejected': 0, 'counters': {}, 'error': None}
    if parameters is not None:
        try:
            filter_settings, node_settings = replay.settings_for_bag(path, *parameters)[:2]
        except ValueError:
            pass
    try:
        result = replay.replay_bag(path, None, filter_settings, node_settings,
                                   sidecar='auto', progress=False)
    except (ValueError, OSError) as err:  # BagError is a ValueError
        row['error'] = ' '.join(str(err).split())
        return row
    try:
        m = result.metrics
        row['counters'] = dict(sorted(result.counters.items()))
        row['rejected'] = int(sum(result.counters.values()))
        if result.truth is None:
            row['error'] = 'no ground truth in the bag'
            return row
        row['samples'] = int(m.get('matched', 0))
        row['missing'] = int(m.get('missing', 0))
        if row['samples'] < 2:
            row['error'] = 'fewer than two ground-truth samples matched by an estimate'
            return row
        for k, src in (('rmse_deg', 'angle_rmse_deg'),
                       ('inclination_rmse_deg', 'inclination_rmse_deg'),
                       ('heading_rmse_deg', 'heading_rmse_deg'),
                       ('max_error_deg', 'max_error_deg')):
            row[k] = replay._finite_or_none(m[src])
        row['nees'] = m.get('nees')
        full = (m.get('nees') or {}).get('attitude') or {}
        row['nees_mean'] = replay._finite_or_none(full.get('mean_nees'))
        row['nees_inside'] = replay._finite_or_none(full.get('inside_band'))
        row['nees_trace_ratio'] = replay._finite_or_none(full.get('trace_ratio'))
        if result.broad:
            row['broad_mode'] = result.broad['mode']
            row['broad_rmse_deg'] = replay._finite_or_none(result.broad['rmse_deg'])
            row['broad_inclination_deg'] = replay._finite_or_none(
                result.broad['inclination_rmse_deg'])
            row['broad_scored'] = int(result.broad['scored'])
    finally:
        result.close()
    return row


def mean_row(rows):
    """Return the mean row over the rows without an error (each key over its non-None values).

    :returns: a row dict with ``bag`` ``mean``, ``bags`` the count, None where no value.
    """
    ok = [r for r in rows if r['error'] is None]
    out = {'bag': 'mean', 'bags': len(ok)}
    for k in MEAN_KEYS:
        vals = [r[k] for r in ok if r[k] is not None]
        out[k] = (math.fsum(vals) / len(vals)) if vals else None
    return out


def _cell(value, fmt):
    if value is None:
        return '-'
    if fmt == '{:d}' and isinstance(value, float):
        return f'{value:.1f}'
    return fmt.format(value)


def format_table(rows):
    """Return the text table: one line per bag, then the mean."""
    mean = mean_row(rows)
    cells = [[h for _, h, _ in COLUMNS]]
    for r in rows + [mean]:
        cells.append([_cell(r.get(k), f) for k, _, f in COLUMNS])
    widths = [max(len(c[i]) for c in cells) for i in range(len(COLUMNS))]
    lines = []
    for j, c in enumerate(cells):
        line = '  '.join(c[i].ljust(widths[i]) if i == 0 else c[i].rjust(widths[i])
                         for i in range(len(c)))
        if 0 < j <= len(rows) and rows[j - 1]['error'] is not None:
            line += f'  error: {rows[j - 1]["error"]}'
        lines.append(line)
    return lines


def format_csv(rows):
    """Return CSV text: a header, one line per bag, then the mean (empty cells for none)."""
    buf = io.StringIO()
    keys = [k for k, _, _ in COLUMNS] + ['missing', 'max_error_deg', 'broad_mode', 'error']
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(keys)
    for r in rows + [mean_row(rows)]:
        w.writerow(['' if r.get(k) is None else repr(r[k]) if isinstance(r[k], float)
                    else r[k] for k in keys])
    return buf.getvalue()


def evaluate(bags, filter_settings, node_settings, executor=None, progress=False,
             per_bag=None, parameters=None):
    """Evaluate settings on bags; return their rows in the order of ``bags``.

    :param bags: bag folders.
    :param executor: ``executor.LocalExecutor`` or ``RayExecutor`` (None: this process).
    :param progress: show a tqdm bar over the bags on stderr.
    :param per_bag: ``[(FilterSettings, NodeSettings)]`` per bag (e.g. each bag's declared
        world frame, ``replay.settings_for_bag``), or None for the same settings on all.
    :param parameters: None, or ``(params_files, overrides, node_name, namespace)``: each
        task makes its bag's settings of them (``evaluate_bag``), as ``estimator evaluate``.
    """
    executor = executor or ex.LocalExecutor(1)
    settings = per_bag if per_bag is not None else [(filter_settings, node_settings)] * len(bags)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(bags), unit='bag', file=sys.stderr, leave=False)
    try:
        return executor.map(evaluate_bag, [(str(b), fs, ns, parameters)
                                           for b, (fs, ns) in zip(bags, settings)],
                            on_result=None if bar is None else lambda i, r: bar.update(1))
    finally:
        if bar is not None:
            bar.close()


def add_arguments(parser):
    """Add the ``estimator evaluate`` arguments to ``parser``."""
    parser.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 bags with ground truth')
    replay.add_settings_arguments(parser)
    fmt = parser.add_mutually_exclusive_group()
    fmt.add_argument('--json', action='store_true',
                     help='print one JSON object (rows, mean, settings) instead of the table')
    fmt.add_argument('--csv', action='store_true', help='print CSV instead of the table')
    ex.add_arguments(parser)


def run(args):
    """Run ``estimator evaluate``; return the exit code."""
    executor = None
    try:
        fs, ns = load_settings(args.params_file, args.params,
                               *replay.parameter_scope(args))
        for b in args.bags:
            if not Path(b).exists():
                raise ValueError(f'bag {b} does not exist')
        executor = ex.make_executor(args.workers, args.ray)
        executor.start()
    except (ValueError, ex.ExecutorError) as err:
        if executor is not None:
            executor.close()
        return replay.error(PROG, err)
    try:
        # Each task makes its bag's settings (the world frame the bag declares, unless the
        # parameters set one, as replay): reading the bags' metadata runs in the workers,
        # not one bag after the other here.
        rows = evaluate(args.bags, fs, ns, executor, progress=sys.stderr.isatty(),
                        parameters=(args.params_file, args.params,
                                    *replay.parameter_scope(args)))
    except ex.ExecutorError as err:
        return replay.error(PROG, err)
    finally:
        executor.close()
    if args.json:
        print(json.dumps({'bags': rows, 'mean': mean_row(rows),
                          'settings': replay.settings_dict(fs, ns)}))
    elif args.csv:
        sys.stdout.write(format_csv(rows))
    else:
        for line in format_table(rows):
            print(line)
    failed = [r for r in rows if r['error'] is not None]
    for r in failed:
        print(f'{PROG}: error: {r["path"]}: {r["error"]}', file=sys.stderr)
    return 2 if failed else 0
