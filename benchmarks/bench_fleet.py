"""Throughput of ``estimator evaluate`` and of one tuning round against the number of workers.

Measures, in one run on the same bags: ``evaluate.evaluate`` (one single-filter replay per
bag, the node's code path) and one tuning round (``tune.Evaluator``: ``--sets`` parameter sets
scored on every bag by the batched filter) on a local process pool of 1 and of 2 workers
(``--workers``), optionally also on a local Ray instance (``--ray``); prints bags per second,
set-bags per second and the ratio of each to 1 worker. The round is timed twice: cold (each
worker reads the bags it is given first) and warm (the bags are in the workers' caches).
The workers are started before the timed parts. Per evaluated bag it also prints the CPU time
its task took and the time the task waited for a core (runnable while the cores ran other
processes: Linux's ``/proc/thread-self/schedstat``): on a shared machine the wall clock's
scaling is bound by that wait, while the CPU per bag with 1 and 2 workers shows whether the
pool adds work. ``--no-round`` times evaluate only. ``--repeat N`` times every executor N
times (new workers each time, forked first; the order alternates) and prints the median
ratio to the 1-worker run beside each: this virtual machine's cores change speed by tens of
percent from one minute to the next, so one run's ratio says little.

``--searches BUDGET`` also runs the three searches of ``estimator tune`` (lhs, optuna with
CMA-ES, optuna with TPE) with the same evaluation budget on the bags and prints the objective
each reaches (mean RMSE plus the prior) and its time: the measurement behind the README's
choice of sampler; ``--kinds`` runs only some of them (e.g. ``--kinds cmaes tpe``).

Without BAG arguments it simulates ``--bags`` AUV bags of ``--duration`` s in a temporary
folder. Tune's start is ``--params-file`` / ``-p`` (default ``config/auv_waves.yaml`` with a
deliberately poor ``accel_noise`` and ``gyro_noise``, so that the searches have work to do).

Usage::

    .venv/bin/python benchmarks/bench_fleet.py [BAG ...] [--bags 4] [--duration 60]
        [--sets 64] [--workers 1 2] [--repeat N] [--ray] [--no-round]
        [--searches 49 [--seeds 0 1 2] [--batch 8] [--metric 9d] [--kinds lhs cmaes tpe]]
        [--no-throughput]
        [--params-file YAML]
        [-p N:=V]
"""

import argparse
import json
import math
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator import evaluate, executor, malloc, simulate, tune  # noqa: E402
from estimator.params import DEFAULT_NODE_NAME, load_settings, merge_parameters  # noqa: E402
from estimator.settings import settings_from_parameters  # noqa: E402

POOR_START = ['accel_noise:=0.01', 'gyro_noise:=0.01']
# The searches --searches compares: estimator tune's lhs, and optuna with each sampler.
SEARCH_KINDS = ('lhs', 'cmaes', 'tpe')


def _runqueue_wait_s():
    """Return the s this thread has waited for a core so far (Linux schedstat; else NaN)."""
    try:
        with open('/proc/thread-self/schedstat') as f:
            return int(f.read().split()[1]) * 1e-9
    except (OSError, IndexError, ValueError):
        return math.nan


def _timed(fn, args):
    """Run ``fn(*args)``; return ``(its result, its CPU time, its time waiting for a core)``.

    Both times in s, in the process it ran in; the wait is the time the task was runnable but
    the machine's cores were busy with other processes (the load), not work of the task.
    """
    w0 = _runqueue_wait_s()
    c0 = time.process_time()
    res = fn(*args)
    return res, time.process_time() - c0, _runqueue_wait_s() - w0


class CpuCounting:
    """An executor that adds up its tasks' CPU time (``cpu_s``) and core waits (``wait_s``)."""

    def __init__(self, inner):
        self.inner = inner
        self.cpu_s = 0.0
        self.wait_s = 0.0

    def map(self, fn, tasks, on_result=None):
        """Run the tasks on the inner executor, counting their CPU time."""
        def done(i, r):
            self.cpu_s += r[1]
            self.wait_s += r[2]
            if on_result is not None:
                on_result(i, r[0])
        return [r[0] for r in self.inner.map(_timed, [(fn, t) for t in tasks], done)]

    def start(self):
        """Start the inner executor's workers."""
        self.inner.start()

    def close(self):
        """Close the inner executor."""
        self.inner.close()


def _make_executor(kind, workers):
    if kind == 'ray':
        return CpuCounting(executor.RayExecutor('local', workers))
    return CpuCounting(executor.LocalExecutor(workers))


def round_sets(start, names, sets):
    """Return the tuning round's ``sets`` parameter sets (seeded: the same every call)."""
    return tune.candidates(start, names, sets, 1.5, np.random.default_rng(0),
                           include_center=True)


def measure(bags, start, names, sets, ex, parameters, round_=True):
    """Return wall times (evaluate, cold round, warm round), CPU times and the round's scores.

    :param ex: a ``CpuCounting`` executor, closed here. Every prepared bag of this process's
        cache is dropped first (``tune``'s, which a 1-worker run fills), so that the cold round
        reads the bags again wherever it runs. The CPU times are those the tasks of
        evaluate and of the warm round took in the workers. Evaluate's tasks make each bag's
        settings of ``parameters``, as ``estimator evaluate`` does. Without ``round_`` the
        round's times and CPU are NaN and its scores None.
    """
    _, ns = load_settings([])
    tune._BAG_CACHE.clear()
    try:
        ex.start()
        t0 = time.perf_counter()
        rows = evaluate.evaluate(bags, start, ns, ex, parameters=parameters)
        t_eval = time.perf_counter() - t0
        cpu_eval = ex.cpu_s
        wait_eval = ex.wait_s
        bad = [r for r in rows if r['error']]
        if bad:
            raise SystemExit(f'{bad[0]["path"]}: {bad[0]["error"]}')
        if not round_:
            return (t_eval, math.nan, math.nan), (cpu_eval, math.nan, wait_eval), None
        cands = round_sets(start, names, sets)
        ev = tune.Evaluator(bags, '9d', executor=ex)
        t0 = time.perf_counter()
        ev.check()
        first = ev(cands)
        t_cold = time.perf_counter() - t0
        cpu0 = ex.cpu_s
        t0 = time.perf_counter()
        second = ev(cands)
        t_warm = time.perf_counter() - t0
        cpu_warm = ex.cpu_s - cpu0
        np.testing.assert_array_equal(first, second)
    finally:
        ex.close()
    return (t_eval, t_cold, t_warm), (cpu_eval, cpu_warm, wait_eval), first


def _solo(bags, parameters, start=None, names=None, sets=0):
    """Evaluate ``bags`` in this process, then score the round's sets on them twice.

    Prints JSON ``{'eval': [[cpu s, wait s], ...] per bag, 'warm': CPU s of the second
    scoring of all bags}`` (``warm`` 0 without ``sets``): the tasks of ``measure`` without a
    pool.
    """
    fs, ns = settings_from_parameters(merge_parameters(parameters[0], parameters[1]))
    out = []
    for b in bags:
        row, cpu, wait = _timed(evaluate.evaluate_bag, (b, fs, ns, parameters))
        if row['error']:
            raise SystemExit(f'{b}: {row["error"]}')
        out.append([cpu, wait])
    warm = 0.0
    if sets:
        cands = round_sets(start, names, sets)
        ev = tune.Evaluator(bags, '9d', workers=1)  # the round's tasks, in this process
        for _ in range(2):
            c0 = time.process_time()
            ev(cands)
            warm = time.process_time() - c0
    print(json.dumps({'eval': out, 'warm': warm}))


def control(bags, files, overrides, sets=0):
    """Evaluate half the bags in each of two new interpreters at once (no pool, no fork).

    With ``sets`` each interpreter then scores that many sets of the round on its bags twice
    (``_solo``).

    :returns: ``(bags/s, CPU s per bag, wait s per bag, warm round CPU s)``: what two
        processes that share nothing with this one pay when they run at the same time (the
        control of the pool); the last is the CPU of both interpreters' second scoring (0
        without ``sets``).
    """
    argv = [sys.executable, __file__, '--solo', '--sets', str(sets), '--params-file', *files]
    argv += [f'-p={o}' for o in overrides] + (['--no-round'] if not sets else [])
    procs = []
    t0 = time.perf_counter()
    for half in (bags[0::2], bags[1::2]):
        procs.append(subprocess.Popen(argv + list(half), stdout=subprocess.PIPE, text=True))
    got, warm = [], 0.0
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode:
            raise SystemExit(f'the control process failed ({proc.returncode})')
        res = json.loads(out)
        got += res['eval']
        warm += res['warm']
    # The interpreters' start (imports) is in the wall time: it is not a fair rate.
    wall = time.perf_counter() - t0
    cpu, wait = np.mean(got, axis=0)
    return len(bags) / wall, cpu, wait, warm


def compare_searches(bags, start, names, budget, workers, prior_weight, batch, seeds,
                     metric='9d', kinds=SEARCH_KINDS):
    """Run lhs, optuna-cmaes and optuna-tpe with one budget; print objective and time.

    :param seeds: the search seeds; each search runs once per seed, the mean is printed too.
    :param metric: ``9d``, ``6d`` or ``both``, as ``estimator tune --metric``.
    :param kinds: the searches to run, of ``SEARCH_KINDS``.
    """
    ex = executor.LocalExecutor(workers)
    ev = tune.Evaluator(bags, metric, executor=ex)
    ev.check()
    obj = [list(range(len(bags) * len(tune.metric_modes(metric))))]
    print(f'\nsearches, metric {metric}, budget {budget} parameter sets each, {len(bags)} bags, '
          f'prior '
          f'{prior_weight:g}, optuna batches of {batch}, seeds {" ".join(map(str, seeds))}:')
    print(f'{"search":<8} {"seed":>5} {"objective":>10} {"mean RMSE":>10} {"time s":>8}')
    try:
        for name in kinds:
            got = []
            for seed in seeds:
                t0 = time.perf_counter()
                if name == 'lhs':
                    res = tune.search(ev, start, names, budget, obj, seed=seed,
                                      prior_weight=prior_weight)
                else:
                    res = tune.optuna_search(ev, start, names, budget, obj, seed=seed,
                                             prior_weight=prior_weight, sampler=name,
                                             batch=batch)
                dt = time.perf_counter() - t0
                best, after, before = res[0]
                pen = tune.prior_penalty([best], start, names, prior_weight)[0]
                if name == kinds[0] and not got:
                    print(f'{"start":<8} {"":>5} {np.mean(before):10.4f} '
                          f'{np.mean(before):10.4f}')
                got.append((np.mean(after) + pen, np.mean(after), dt))
                print(f'{name:<8} {seed:5d} {got[-1][0]:10.4f} {got[-1][1]:10.4f} {dt:8.1f}',
                      flush=True)
            if len(seeds) > 1:
                m = np.mean(got, axis=0)
                print(f'{name:<8} {"mean":>5} {m[0]:10.4f} {m[1]:10.4f} {m[2]:8.1f}')
    finally:
        ex.close()


def main(argv=None):
    """Run the benchmark; print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('bags', nargs='*', metavar='BAG')
    p.add_argument('--bags', dest='n_bags', type=int, default=4,
                   help='simulated bags when no BAG is given')
    p.add_argument('--duration', type=float, default=60.0, help='s of each simulated bag')
    p.add_argument('--sets', type=int, default=64, help='parameter sets of the tuning round')
    p.add_argument('--workers', type=int, nargs='+', default=[1, 2])
    p.add_argument('--repeat', type=int, default=1, metavar='N',
                   help='time every executor N times, alternating their order, and print the '
                        'median of the ratios of each run to the 1-worker run next to it')
    p.add_argument('--ray', action='store_true', help='also time a local Ray instance')
    p.add_argument('--no-round', action='store_true', help='only time evaluate')
    p.add_argument('--control', action='store_true',
                   help='also evaluate half the bags in each of two new interpreters at once '
                        '(no pool), and score the round on them twice (its warm task CPU in '
                        'the "task cpu" column): what two processes pay side by side')
    p.add_argument('--solo', action='store_true', help=argparse.SUPPRESS)
    p.add_argument('--searches', type=int, default=0, metavar='BUDGET',
                   help='also compare the three searches with this budget')
    p.add_argument('--no-throughput', action='store_true',
                   help='only compare the searches (--searches)')
    p.add_argument('--seeds', type=int, nargs='+', default=[0], help='search seeds')
    p.add_argument('--kinds', nargs='+', choices=SEARCH_KINDS, default=list(SEARCH_KINDS),
                   help='the searches to compare (--searches; default all three)')
    p.add_argument('--batch', type=int, default=tune.OPTUNA_BATCH, help='optuna batch')
    p.add_argument('--metric', choices=tune.METRICS, default='9d',
                   help='metric of the searches (--searches), as estimator tune --metric')
    p.add_argument('--prior-weight', type=float, default=tune.PRIOR_WEIGHT)
    p.add_argument('--params-file', action='append', default=None)
    p.add_argument('-p', '--param', action='append', default=None, dest='params')
    args = p.parse_args(argv)
    malloc.keep_freed_memory()  # as the estimator command does (the 1-worker runs are in it)
    files = args.params_file or [str(REPO / 'config' / 'auv_waves.yaml')]
    overrides = args.params if args.params is not None else (
        POOR_START if args.params_file is None else [])
    if args.solo:
        start, _ = settings_from_parameters(merge_parameters(files, overrides))
        start = tune._mode_settings(start, '9d')
        _solo(args.bags, (files, overrides, DEFAULT_NODE_NAME, '/'), start,
              tune.tunable_names(start, '9d'), 0 if args.no_round else args.sets)
        return 0
    start, _ = settings_from_parameters(merge_parameters(files, overrides))
    start = tune._mode_settings(start, args.metric)
    names = tune.tunable_names(start, args.metric)
    # The pools' workers are forked first, from this process before it simulates bags or runs
    # anything in itself (the 1-worker run's round grows it), as estimator evaluate and tune
    # fork theirs before their work.
    if args.repeat < 1:
        raise SystemExit('--repeat must be >= 1')
    pools = []
    if not args.no_throughput:
        pools = [{w: _make_executor('pool', w) for w in sorted(set(args.workers))}
                 for _ in range(args.repeat)]
    for ex in (e for run in pools for e in run.values()):
        ex.start()
    try:
        return _main(args, files, overrides, start, names, pools)
    finally:
        for ex in (e for run in pools for e in run.values()):
            ex.close()


def _main(args, files, overrides, start, names, pools):
    with tempfile.TemporaryDirectory() as tmp:
        bags = args.bags
        if not bags:
            for i in range(args.n_bags):
                path = Path(tmp) / f'auv{i}'
                simulate.write_scenario_bag(
                    simulate.auv_scenario(seed=i, duration=args.duration), path)
                bags.append(str(path))
        print(f'{len(bags)} bags; tuning round: {args.sets} sets of {", ".join(names)}; '
              f'start {" ".join(overrides) or "as the file"}')
        print(f'load average {" ".join(f"{x:.1f}" for x in os.getloadavg())}')
        print(f'{"executor":<18} {"evaluate bags/s":>16} {"x":>6} {"round cold set-bag/s":>21} '
              f'{"x":>6} {"round warm set-bag/s":>21} {"x":>6} {"task cpu s eval/warm":>21} '
              f'{"eval cpu s/bag":>15} {"eval wait s/bag":>16}')
        ref_scores = None
        runs = [('pool', w) for w in args.workers] + \
            ([('ray', max(args.workers))] if args.ray else [])
        if args.no_throughput:
            runs = []
        ratios = {}  # label -> [(x evaluate, x cold, x warm) of each repeat]
        for r in range(args.repeat if runs else 0):
            base = None
            # odd repeats run the executors in the opposite order, so that a drift of the
            # machine's speed during the run does not favour one of them
            order = runs if r % 2 == 0 else runs[::-1]
            got = {}
            for kind, w in order:
                ex = pools[r].pop(w, None) if kind == 'pool' else None
                (t_eval, t_cold, t_warm), cpu, scores = measure(
                    bags, start, names, args.sets, ex or _make_executor(kind, w),
                    (files, overrides, DEFAULT_NODE_NAME, '/'), not args.no_round)
                if ref_scores is None:
                    ref_scores = scores
                same = np.array_equal(scores, ref_scores)
                rates = (len(bags) / t_eval, args.sets * len(bags) / t_cold,
                         args.sets * len(bags) / t_warm)
                got[(kind, w)] = rates, cpu, same
            base = got[runs[0]][0]
            for kind, w in runs:
                rates, cpu, same = got[(kind, w)]
                label = f'{kind} {w} worker{"s" if w > 1 else ""}'
                x = [a / b for a, b in zip(rates, base)]
                ratios.setdefault(label, []).append(x)
                print(f'{label:<18} {rates[0]:16.3f} {x[0]:6.2f} '
                      f'{rates[1]:21.1f} {x[1]:6.2f} {rates[2]:21.1f} '
                      f'{x[2]:6.2f} {cpu[0]:10.1f} {cpu[1]:10.1f} '
                      f'{cpu[0] / len(bags):15.3f} {cpu[2] / len(bags):16.3f}'
                      + ('' if same else '  SCORES DIFFER'), flush=True)
            if args.control:
                rate, cpu, wait, warm = control(bags, files, overrides,
                                                0 if args.no_round else args.sets)
                x = rate / base[0]
                if warm:  # its wall time has the scoring too: no rate of evaluate
                    rate = x = math.nan
                else:
                    ratios.setdefault('2 interpreters', []).append([x, math.nan, math.nan])
                print(f'{"2 interpreters":<18} {rate:16.3f} {x:6.2f} {"":>21} {"":>6} '
                      f'{"":>21} {"":>6} {cpu * len(bags):10.1f} '
                      f'{warm if warm else math.nan:10.1f} {cpu:15.3f} '
                      f'{wait:16.3f}  (control: no pool; its wall time has two interpreter '
                      'starts)', flush=True)
        if args.repeat > 1 and runs:
            print(f'median over {args.repeat} runs of the ratio to the 1-worker run beside it '
                  '(evaluate, cold round, warm round); lowest and highest in brackets:')
            for label, xs in ratios.items():
                xs = np.array(xs)
                cells = [f'{np.median(xs[:, j]):.2f} [{xs[:, j].min():.2f}-{xs[:, j].max():.2f}]'
                         if np.isfinite(xs[:, j]).all() else '-' for j in range(3)]
                print(f'  {label:<18} ' + '   '.join(cells))
        if runs:
            print(f'load average {" ".join(f"{x:.1f}" for x in os.getloadavg())}')
        if args.searches:
            compare_searches(bags, start, names, args.searches, max(args.workers),
                             args.prior_weight, args.batch, args.seeds, args.metric,
                             args.kinds)
    return 0


if __name__ == '__main__':
    sys.exit(main())
