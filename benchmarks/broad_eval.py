"""Score the filter on the BROAD trials (9D and 6D) next to VQF's anchors (development tool).

Runs each trial through ``EstimatorCore.run_events`` (the compiled kernel with the node's input
rules: what ``estimator replay`` and ``estimator evaluate`` run) on the bag's IMU and
magnetometer arrays (``estimator.bag.load_arrays``) with the bag's declared world frame unless
the parameters set one (``replay.settings_for_bag``'s rule), and scores the estimates with
``estimator.metrics.broad_rmse`` (BROAD's rule). The BROAD column of
``estimator evaluate BAGS --params-file FILE`` (9D) and of the same with ``-p use_mag:=false``
(6D) gives the same numbers; this tool reads each bag once and runs variants side by side.

Usage::

    .venv/bin/python benchmarks/broad_eval.py --params-file config/broad_candidate.yaml
    .venv/bin/python benchmarks/broad_eval.py -p rest_detection:=false --mode 9d

``--variant NAME -p ...`` may be given several times: each ``--variant`` starts a new list of
overrides (on top of the parameter files), and one table row per variant and mode is printed.
The bag arrays are cached as ``.npz`` in ``--cache`` (default: the system temp folder).
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import json
import math
from pathlib import Path
import sys
import tempfile
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator import bag, metrics, params  # noqa: E402
from estimator.core import EstimatorCore  # noqa: E402
from estimator.filter import layout  # noqa: E402
from estimator.filter.kernel import Events  # noqa: E402

BROAD_DIR = REPO.parent / 'shared' / 'data' / 'broad'


def _index_trials(broad_dir=BROAD_DIR):
    """Return the trial names the data folder's ``index.json`` lists (() without it)."""
    index = Path(broad_dir) / 'index.json'
    if not index.is_file():
        return ()
    return tuple(t['trial'] for t in json.loads(index.read_text())['trials'])


TRIALS = _index_trials()
# BROAD README anchors (VQF 2.1.2 defaults), degrees, per trial: (9D, 6D).
VQF_TRIALS = {
    '02_undisturbed_slow_rotation_B': (1.38, 0.63),
    '04_undisturbed_slow_rotation_with_breaks_A': (1.07, 3.92),
    '07_undisturbed_fast_rotation_B': (1.75, 1.55),
    '08_undisturbed_fast_rotation_with_breaks_A': (3.34, 7.92),
    '10_undisturbed_slow_translation_A': (1.80, 1.06),
    '15_undisturbed_fast_translation_A': (2.31, 1.51),
    '24_disturbed_tapping_A': (1.55, 0.84),
    '26_disturbed_phone_vibration_A': (1.75, 1.06),
    '30_disturbed_stationary_magnet_C': (2.57, 5.21),
    '32_disturbed_attached_magnet_1cm': (7.67, 2.09),
}


def load_trial(name, broad_dir=BROAD_DIR, cache=None):
    """Return the arrays of one trial: events, reference, intervals and the declared frame.

    ``kinds``, ``stamps``, ``values`` (``bag.load_arrays``: the replay's order), ``ref_stamps``,
    ``ref_q``, ``intervals`` (ns) and ``world_frame`` (the bag's metadata's, '' if none).

    :param name: trial folder name.
    :param broad_dir: folder of the BROAD bags.
    :param cache: folder for the ``.npz`` cache, or None for the system temp folder.
    """
    cache = Path(cache) if cache else Path(tempfile.gettempdir()) / 'estimator_broad_cache'
    path = cache / f'{name}.events.npz'
    if path.exists():
        d = dict(np.load(path))
    else:
        folder = Path(broad_dir) / name
        a = bag.load_arrays(folder)
        d = dict(kinds=a.kinds, stamps=a.stamps_ns, values=a.values, ref_stamps=a.gt_stamps_ns,
                 ref_q=a.gt_q, world_frame=np.array(bag.bag_world_frame(folder) or ''),
                 intervals=np.array(metrics.load_broad_intervals(folder), dtype=np.int64))
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, **d)
    return d


def run_filter(settings, node_settings, d):
    """Run a trial through ``EstimatorCore.run_events``; return (stamps, (E, 4) q, core)."""
    core = EstimatorCore(settings, node_settings)
    events = Events.from_arrays(d['kinds'], d['stamps'], d['values'])
    res, estimated = core.run_events(events, record_mode='q')
    stamps = events.stamps[res.record_events[estimated]]
    return stamps, res.record[estimated, 0, :], core


def score_trial(job):
    """Return ``(trial, mode, rmse_deg, info)`` for ``job = (trial, param dict, mode, ...)``."""
    name, param_dict, mode, broad_dir, cache = job
    d = load_trial(name, broad_dir, cache)
    p = dict(param_dict, use_mag=(mode == '9d'))
    frame = str(d['world_frame'])
    if 'world_frame' not in param_dict and frame:
        p['world_frame'] = frame  # the bag's declared frame, as replay.settings_for_bag
    fs, ns = params.settings_from_parameters(p)
    t0 = time.perf_counter()
    stamps, q, core = run_filter(fs, ns, d)
    elapsed = time.perf_counter() - t0
    intervals = [tuple(int(x) for x in iv) for iv in d['intervals']]
    sc = metrics.broad_rmse(stamps, q, d['ref_stamps'], d['ref_q'], intervals, mode)
    f = core.filter
    n_imu = int(np.count_nonzero(d['kinds'] == layout.IMU))
    info = dict(seconds=elapsed, us_per_step=1e6 * elapsed / max(n_imu, 1),
                missing=sc.n_missing, skipped=f.skipped_updates,
                zero_rate=f.zero_rate_updates, external=f.external_accel_updates,
                renewals=f.mag_reference_renewals, gyro_bias=f.gyro_bias.tolist())
    return name, mode, sc.rmse_deg, info


def evaluate(variants, modes=('9d', '6d'), trials=TRIALS, jobs=2, broad_dir=BROAD_DIR,
             cache=None):
    """Return ``{(variant, mode): [rmse per trial]}`` and infos for ``{variant: param dict}``.

    :param variants: ``{name: {parameter: value}}``.
    :param modes: ``9d`` and/or ``6d`` (``use_mag`` follows the mode).
    :param jobs: worker processes.
    """
    work = [(t, p, m, str(broad_dir), cache) for p in variants.values() for m in modes
            for t in trials]
    keys = [(v, m) for v in variants for m in modes for _ in trials]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(score_trial, work))
    table, infos = {}, {}
    for key, (name, mode, rmse, info) in zip(keys, results):
        table.setdefault(key, []).append(rmse)
        infos.setdefault(key, []).append(info)
    return table, infos


def format_table(table, trials=TRIALS):
    """Return the table as Markdown rows, with VQF's anchors per mode."""
    short = [t[:2] for t in trials]
    lines = ['| variant | mode | ' + ' | '.join(short) + ' | mean |',
             '|---|---|' + '---|' * (len(short) + 1)]
    modes = []
    for (variant, mode), r in table.items():
        if mode not in modes:
            modes.append(mode)
        lines.append(f'| {variant} | {mode} | ' + ' | '.join(f'{x:.2f}' for x in r)
                     + f' | **{np.mean(r):.2f}** |')
    for mode in modes:
        v = [VQF_TRIALS[t][0 if mode == '9d' else 1] if t in VQF_TRIALS else math.nan
             for t in trials]
        lines.append(f'| VQF 2.1.2 (README) | {mode} | ' + ' | '.join(f'{x:.2f}' for x in v)
                     + f' | {np.mean(v):.2f} |')
    return '\n'.join(lines)


def main(argv=None):
    """Parse the command line, run the variants, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--params-file', action='append', default=[],
                    help='ROS 2 parameter file(s), applied in order')
    ap.add_argument('-p', dest='overrides', action='append', default=[],
                    help='name:=value override (applies to the current --variant)')
    ap.add_argument('--variant', action='append', default=[], dest='variant_marks',
                    help='start a new variant NAME; the -p that follow belong to it')
    ap.add_argument('--mode', choices=('9d', '6d', 'both'), default='both')
    ap.add_argument('--trials', nargs='*', default=None, help='trial name prefixes, e.g. 02 30')
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--broad-dir', default=str(BROAD_DIR))
    ap.add_argument('--cache', default=None)
    ap.add_argument('--json', default=None, help='also write the results to this JSON file')
    argv = sys.argv[1:] if argv is None else list(argv)
    # Split the command line into variants: '--variant NAME' starts a new group of -p.
    groups, current, name = [], [], 'given'
    rest = []
    i = 0
    while i < len(argv):
        if argv[i] == '--variant':
            if current or groups or name != 'given':
                groups.append((name, current))
            name, current = argv[i + 1], []
            i += 2
        elif argv[i] == '-p':
            current.append(argv[i + 1])
            i += 2
        else:
            rest.append(argv[i])
            i += 1
    groups.append((name, current))
    args = ap.parse_args(rest)
    base = params.merge_parameters(args.params_file, ())
    variants = {}
    for vname, ov in groups:
        p = params.merge_parameters((), ov)
        variants[vname] = dict(base, **p)
        params.settings_from_parameters(variants[vname])  # fail early on a bad value
    listed = _index_trials(args.broad_dir)
    if not listed:
        print(f'broad_eval: no index.json in {args.broad_dir}', file=sys.stderr)
        return 2
    trials = listed if not args.trials else tuple(
        t for t in listed if any(t.startswith(x) for x in args.trials))
    modes = ('9d', '6d') if args.mode == 'both' else (args.mode,)
    t0 = time.time()
    table, infos = evaluate(variants, modes, trials, args.jobs, args.broad_dir, args.cache)
    print(format_table(table, trials))
    us = [i['us_per_step'] for v in infos.values() for i in v]
    print(f'\n{len(us)} runs in {time.time() - t0:.0f} s, {np.mean(us):.2f} us per IMU sample '
          '(the filter)')
    for key, inf in infos.items():
        sk = [i['skipped'] for i in inf]
        print(f'{key[0]} {key[1]}: zero-rate updates {[i["zero_rate"] for i in inf]}, '
              f'external accel {[i["external"] for i in inf]}, '
              f'skipped {[(s["accel_nis_gate"], s["mag_disturbed"]) for s in sk]}, '
              f'renewals {[i["renewals"] for i in inf]}')
    if args.json:
        Path(args.json).write_text(json.dumps(
            {f'{v}|{m}': dict(rmse=r, params=variants[v], mean=float(np.mean(r)))
             for (v, m), r in table.items()}, indent=1, default=str))
    bad = [k for k, r in table.items() if not all(math.isfinite(x) for x in r)]
    return 1 if bad else 0


if __name__ == '__main__':
    sys.exit(main())
