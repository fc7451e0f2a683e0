"""Set-bag replays per minute of ``estimator tune``: this tree against a baseline checkout.

Runs the same ``estimator tune`` command (same bags, settings, budget, seed and workers; the
Latin hypercube search, the only one the old code has) with this repository's code and with
the code of another checkout of it (``--baseline-tree``, e.g. the commit before the compiled
kernel: ``git worktree add --detach /some/dir REV``), alternately, ``--repeat`` times each, in
one run, so that both see the same machine load. Each run is a fresh process: its
``PYTHONPATH`` is the tree's root, and the benchmark checks that the process imported the
tree's ``estimator``.

Per run it prints the parameter sets the search scored, the search's own time (the
``searched N parameter sets in X s`` line of the command: the scoring, without reading the
bags in this tree; with the pool's start, which sends the bags to the workers, in the old
one), the whole command's wall clock and CPU time (children included, reading the bags
included), and the set-bag replays per minute of each (sets x bags x modes scored per minute
of the search, of the wall clock, and of CPU time: on a loaded machine the last is the one
that does not depend on the wait for a core), then the ratio of this tree's median rates to
the baseline's (issue 12's target: >= 20x). The objective each run
reaches is printed too: both searches make the same Latin-hypercube draws, so their tuned
values should agree to the filter's round-off (a different value means a different
filter, not a faster one).

Usage::

    .venv/bin/python benchmarks/bench_tune.py --baseline-tree DIR [BAG ...] [--budget 128]
        [--metric 9d] [--workers 2] [--repeat 2] [--params-file YAML] [-p N:=V]

Default bags: BROAD 02 and 07 (``../shared/data/broad``); default settings file: the
baseline tree's ``config/broad.yaml`` (read by both trees, so that both run the same
settings even when this tree's file has settings the old code lacks).
"""

import argparse
import os
from pathlib import Path
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parents[1]
BROAD = REPO.parent / 'shared' / 'data' / 'broad'
DEFAULT_BAGS = ('02_undisturbed_slow_rotation_B', '07_undisturbed_fast_rotation_B')
SEARCHED = re.compile(r'searched (\d+) parameter sets in ([0-9.]+) s')
TUNED = re.compile(r'^tuned: (.*)$', re.M)
MEAN = re.compile(r'^mean\s+([0-9.]+)\s+([0-9.]+)\s*$', re.M)


def _children_cpu_s():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_tune(tree, bags, args, out_dir, label):
    """Run ``estimator tune`` with the code of ``tree``; return a dict of its figures.

    :param tree: root of a checkout of this repository (its ``estimator`` is imported).
    :param bags: bag folders, list of str.
    :param args: the parsed arguments (budget, metric, workers, seed, settings).
    :param out_dir: folder for the tuned file.
    :param label: name of the run in the output file name.
    :raises RuntimeError: when the command fails or imports another tree's code.
    """
    tree = Path(tree).resolve()
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    probe = subprocess.run(
        [sys.executable, '-c', 'import estimator; print(estimator.__file__)'],
        env=env, cwd=str(out_dir), capture_output=True, text=True, check=True)
    if Path(probe.stdout.strip()).resolve().parent.parent != tree:
        raise RuntimeError(f'{label}: imported {probe.stdout.strip()}, not the code of {tree}')
    out = Path(out_dir) / f'{label}.yaml'
    cmd = [sys.executable, '-c', 'import sys; from estimator.cli import main; '
           'sys.argv[0] = "estimator"; sys.exit(main())', 'tune', *bags,
           '--params-file', str(args.params_file), '--metric', args.metric,
           '--budget', str(args.budget), '--seed', str(args.seed),
           '--workers', str(args.workers), '--out', str(out)]
    for p in args.params:
        cmd += ['-p', p]
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=str(out_dir), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    cpu = _children_cpu_s() - cpu0
    if proc.returncode != 0:
        raise RuntimeError(f'{label}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}')
    m = SEARCHED.search(proc.stdout)
    if m is None:
        raise RuntimeError(f'{label}: no "searched ... parameter sets" line\n{proc.stdout}')
    sets, search_s = int(m.group(1)), float(m.group(2))
    modes = 2 if args.metric == 'both' else 1
    set_bags = sets * len(bags) * modes
    tuned = TUNED.search(proc.stdout)
    mean = MEAN.search(proc.stdout)
    return {'sets': sets, 'set_bags': set_bags, 'search_s': search_s, 'wall_s': wall,
            'cpu_s': cpu, 'per_min_search': 60.0 * set_bags / search_s,
            'per_min_wall': 60.0 * set_bags / wall,
            'tuned': tuned.group(1) if tuned else '?',
            'mean': mean.group(2) if mean else '?'}


def main(argv=None):
    """Run the benchmark; return the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('bags', nargs='*', metavar='BAG',
                        help='bags with ground truth (default: BROAD 02 and 07)')
    parser.add_argument('--baseline-tree', required=True, metavar='DIR',
                        help='root of a checkout of the baseline code')
    parser.add_argument('--budget', type=int, default=128, help='parameter sets per search')
    parser.add_argument('--metric', default='9d', choices=('9d', '6d', 'both'))
    parser.add_argument('--workers', type=int, default=2, help='worker processes of both')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--repeat', type=int, default=2,
                        help='runs of each tree, alternating (baseline first)')
    parser.add_argument('--params-file', metavar='YAML',
                        help="settings file (default: the baseline tree's config/broad.yaml)")
    parser.add_argument('-p', '--param', dest='params', action='append', default=[],
                        metavar='NAME:=VALUE')
    args = parser.parse_args(argv)
    base = Path(args.baseline_tree).resolve()
    if not (base / 'estimator' / 'tune.py').is_file():
        parser.error(f'--baseline-tree {base}: no estimator/tune.py there')
    if args.repeat < 1:
        parser.error('--repeat must be >= 1')
    if args.params_file is None:
        args.params_file = base / 'config' / 'broad.yaml'
    args.params_file = Path(args.params_file).resolve()
    bags = [str(Path(b).resolve()) for b in args.bags] or [
        str(BROAD / b) for b in DEFAULT_BAGS]
    for b in bags:
        if not Path(b).is_dir():
            parser.error(f'bag {b} does not exist')
    rows = {'baseline': [], 'this tree': []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            for name, tree in (('baseline', base), ('this tree', REPO)):
                res = run_tune(tree, bags, args, tmp, f'{name.replace(" ", "_")}{r}')
                rows[name].append(res)
                print(f'{name:9s} run {r}: {res["sets"]} sets x {len(bags)} bags, search '
                      f'{res["search_s"]:.1f} s, wall {res["wall_s"]:.1f} s, CPU '
                      f'{res["cpu_s"]:.1f} s: {res["per_min_search"]:.0f} set-bags/min '
                      f'(search), {res["per_min_wall"]:.0f} (wall); mean RMSE '
                      f'{res["mean"]}; tuned {res["tuned"]}', flush=True)
    print(f'\nbags: {", ".join(Path(b).name for b in bags)}; settings {args.params_file}; '
          f'budget {args.budget}, metric {args.metric}, {args.workers} workers, '
          f'load average {os.getloadavg()[0]:.1f}')
    print(f'{"":10s} {"set-bags/min (search)":>22s} {"set-bags/min (wall)":>20s} '
          f'{"set-bags/CPU-min":>17s}')
    med = {}
    for name, rs in rows.items():
        med[name] = (statistics.median(x['per_min_search'] for x in rs),
                     statistics.median(x['per_min_wall'] for x in rs),
                     statistics.median(60.0 * x['set_bags'] / x['cpu_s'] for x in rs))
        print(f'{name:10s} {med[name][0]:22.0f} {med[name][1]:20.0f} {med[name][2]:17.0f}')
    print(f'ratio this tree / baseline: {med["this tree"][0] / med["baseline"][0]:.1f}x '
          f'(search), {med["this tree"][1] / med["baseline"][1]:.1f}x (wall), '
          f'{med["this tree"][2] / med["baseline"][2]:.1f}x (per CPU minute); '
          f'issue 12 target >= 20x')
    return 0


if __name__ == '__main__':
    sys.exit(main())
