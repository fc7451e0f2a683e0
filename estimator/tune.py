"""Tune the noise settings on bags with ground truth (batched filter, BROAD-style RMSE).

Searches the noise settings (in log space) that minimise the mean BROAD-style RMSE over the
given bags: the movement intervals of the sidecar ``<bag>.broad.json`` beside a bag, or the
whole bag after its first 10 s when there is none; ``--metric 9d`` scores the sign-invariant
attitude angle with the magnetometer, ``6d`` without it (``use_mag`` false) after removing one
constant heading offset per bag, ``both`` averages both over every bag (one settings file for
9D and 6D). The search runs many parameter sets at once through
``estimator.batched.BatchedEKF``: a Latin-hypercube round over +-1.5 decades around the start
settings (the start itself included), then two refinement rounds (+-0.4 and +-0.1 decades)
around the best so far. A set's objective is its mean RMSE plus a regularising penalty,
``--prior-weight`` degrees per squared decade it lies from the start (a log-space prior
around the start settings), so that a search on few bags keeps what the start was chosen for
unless the data asks clearly for something else. ``--out`` receives the start parameters
with the tuned values, as a ROS 2 parameter file the node and ``estimator replay`` accept; the
before/after table (per bag and mean) is printed. ``--loo`` also runs the cross-check: for each
bag, the same search on the other bags only (the first round is shared), then the left-out bag
scored with the result.

``--out`` is written under a temporary name and renamed when complete: a search stopped by
SIGINT or SIGTERM writes nothing (exit code 130 or 143) and leaves an existing file as it was.

Exit codes: 0 success, 2 bad arguments or unreadable input (one line on stderr), 130 after
SIGINT, 143 after SIGTERM.
"""

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
import math
from pathlib import Path
import signal
import sys
import time

import numpy as np

from estimator import batched, interrupt, metrics
from estimator import quaternion as qm
from estimator.params import _yaml_scalar, merge_parameters
from estimator.settings import FilterSettings, settings_from_parameters

# Settings the search may change (those whose start value is > 0; mag_noise only in 9d,
# zero_rate_noise only with rest_detection).
TUNABLE = ('gyro_noise', 'gyro_bias_noise', 'accel_bias_noise', 'accel_noise', 'mag_noise',
           'zero_rate_noise')
# Half-widths of the search rounds, decades, and each round's share of the budget.
ROUND_SPREADS = (1.5, 0.4, 0.1)
ROUND_SHARES = (0.5, 0.3, 0.2)
# --metric choices: 9D, 6D, or both (each bag scored in both modes, one settings file).
METRICS = ('9d', '6d', 'both')
# Default regularisation: degrees of mean RMSE per squared decade away from the start (a mild
# prior: a move of one decade must gain 0.05 deg). It makes a search on few bags move less; it
# cannot protect a kind of motion those bags lack (README, "Tuning": leave-one-out on BROAD).
PRIOR_WEIGHT = 0.05
# Without a sidecar a bag is scored after this long from its first estimate.
SKIP_NO_SIDECAR_NS = 10_000_000_000
# At most this many parameter sets per batched run (memory of the recorded estimates).
MAX_SETS_PER_RUN = 256


@dataclass
class TuneBag:
    """A bag prepared for scoring: inputs, which estimates to record, the reference.

    :param arrays: ``batched.BagArrays``.
    :param record: (R,) indices into the bag's estimates to record.
    :param ref_rows: (n,) row of the recorded estimates for each scored reference sample.
    :param ref_q: (n, 4) reference attitudes of the scored samples.
    :param n_missing: scored reference samples without an estimate of the same stamp.
    """

    name: str
    arrays: object
    record: np.ndarray
    ref_rows: np.ndarray
    ref_q: np.ndarray
    n_missing: int
    sidecar: bool


def prepare_bag(path):
    """Read a bag with ground truth and work out its scored samples (BROAD's matching rule).

    :param path: the bag folder; its sidecar is ``<folder>.broad.json`` beside it, if any.
    :raises ValueError: on an unreadable bag, one without ground truth or nothing to score.
    """
    path = Path(path)
    arrays = batched.load_arrays(path)
    if arrays.gt_q is None or not len(arrays.gt_q):
        raise ValueError(f'{path}: no ground truth (/ground_truth/pose) to tune against')
    est = batched.estimate_events(arrays)
    if not len(est):
        raise ValueError(f'{path}: no IMU message gives an estimate')
    se = arrays.stamps_ns[est]
    side = Path(str(path).rstrip('/') + '.broad.json')
    if side.is_file():
        intervals = metrics.load_broad_intervals(side)
    else:
        intervals = [(int(se[0]) + SKIP_NO_SIDECAR_NS, int(arrays.gt_stamps_ns.max()) + 1)]
    sr = arrays.gt_stamps_ns
    ref_idx = np.flatnonzero(metrics.in_intervals(sr, intervals))
    order = np.argsort(se, kind='stable')
    se_sorted = se[order]
    pos = np.searchsorted(se_sorted, sr[ref_idx], side='right') - 1
    ok = (pos >= 0) & (se_sorted[np.clip(pos, 0, None)] == sr[ref_idx])
    est_idx = order[pos[ok]]
    if not len(est_idx):
        raise ValueError(f'{path}: no estimate matches a ground-truth sample to score')
    record, rows = np.unique(est_idx, return_inverse=True)
    return TuneBag(path.name, arrays, record, rows, arrays.gt_q[ref_idx[ok]],
                   int(np.count_nonzero(~ok)), side.is_file())


def score_estimates(q_rec, bag, mode):
    """Return BROAD RMSE in degrees per set of recorded estimates (as ``metrics.broad_rmse``).

    :param q_rec: (R, 4, M) recorded estimates x, y, z, w.
    :param bag: ``TuneBag``.
    :param mode: ``9d`` (angle) or ``6d`` (after removing the mean heading offset).
    :returns: (M,) RMSE in degrees (nan when an estimate is not finite).
    """
    qe = q_rec[bag.ref_rows].astype(float)  # (n, 4, M)
    qe /= np.sqrt(np.einsum('nim,nim->nm', qe, qe))[:, None]
    qr = qm.normalize(bag.ref_q)
    # e = q_est (x) q_ref^-1 with q_ref^-1 = [-v, w]
    a1, a2, a3, a0 = qe[:, 0], qe[:, 1], qe[:, 2], qe[:, 3]
    b1, b2, b3, b0 = (-qr[:, 0:1], -qr[:, 1:2], -qr[:, 2:3], qr[:, 3:4])
    e1 = a0 * b1 + b0 * a1 + a2 * b3 - a3 * b2
    e2 = a0 * b2 + b0 * a2 + a3 * b1 - a1 * b3
    e3 = a0 * b3 + b0 * a3 + a1 * b2 - a2 * b1
    e0 = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
    if mode == '6d':
        heading = 2.0 * np.arctan2(e3, e0)
        heading = (heading + math.pi) % (2.0 * math.pi) - math.pi
        off = np.arctan2(np.mean(np.sin(heading), axis=0), np.mean(np.cos(heading), axis=0))
        c, s = np.cos(-0.5 * off), np.sin(-0.5 * off)  # [0, 0, s, c] (x) e
        e1, e2, e3, e0 = c * e1 - s * e2, c * e2 + s * e1, c * e3 + s * e0, c * e0 - s * e3
    vec = np.sqrt(e1 * e1 + e2 * e2 + e3 * e3)
    total = 2.0 * np.arctan2(vec, np.abs(e0))
    return np.degrees(np.sqrt(np.mean(total * total, axis=0)))


def _mode_settings(s, mode):
    return s.replaced(use_mag=False) if mode == '6d' and s.use_mag else s


def score_sets(bag, settings_list, mode='9d'):
    """Return the BROAD RMSE (deg) of each parameter set on one bag, (M,)."""
    sets = [_mode_settings(s, mode) for s in settings_list]
    out = np.empty(len(sets))
    for i in range(0, len(sets), MAX_SETS_PER_RUN):
        chunk = sets[i:i + MAX_SETS_PER_RUN]
        with np.errstate(all='ignore'):
            q = batched.run_arrays(bag.arrays, chunk, record=bag.record, dtype=np.float32)
            out[i:i + len(chunk)] = score_estimates(q, bag, mode)
    return np.where(np.isfinite(out), out, np.inf)


_WORKER_BAGS = None


def _init_worker(bags):
    global _WORKER_BAGS
    _WORKER_BAGS = bags
    # Ctrl-C reaches the whole process group: the main process stops the workers
    # (Evaluator.abort), which would otherwise each print a KeyboardInterrupt traceback.
    # SIGTERM kills a worker (a forked one inherits the main process's handler).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _task(b, settings_list, mode):
    return b, score_sets(_WORKER_BAGS[b], settings_list, mode)


def metric_modes(metric):
    """Return the scoring modes of a ``--metric``: ``9d``, ``6d`` or ``both`` (9D and 6D)."""
    if metric not in METRICS:
        raise ValueError(f'metric must be one of {", ".join(METRICS)}, got {metric!r}')
    return ('9d', '6d') if metric == 'both' else (metric,)


class Evaluator:
    """Score parameter sets on every bag, in a pool of ``workers`` processes (0: in process).

    Columns of the result: bag ``b`` in the ``k``-th mode of ``metric_modes(metric)`` is
    column ``k * B + b`` (``both``: the 9D scores of all bags, then their 6D scores).
    """

    def __init__(self, bags, mode, workers=2, bar=None):
        self.bags = bags
        self.modes = metric_modes(mode)
        self.bar = bar
        self.pool = ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(bags,)) \
            if workers > 1 else None

    def __call__(self, settings_list):
        """Return (M, B * number of modes) RMSE in degrees."""
        nb = len(self.bags)
        out = np.empty((len(settings_list), nb * len(self.modes)))
        tasks = [(b, settings_list[i:i + MAX_SETS_PER_RUN], i, k)
                 for i in range(0, len(settings_list), MAX_SETS_PER_RUN)
                 for k in range(len(self.modes)) for b in range(nb)]
        if self.pool is None:
            for b, chunk, i, k in tasks:
                out[i:i + len(chunk), k * nb + b] = score_sets(self.bags[b], chunk,
                                                               self.modes[k])
                self._advance(len(chunk))
        else:
            futures = {self.pool.submit(_task, b, chunk, self.modes[k]): (i, len(chunk), k)
                       for b, chunk, i, k in tasks}
            for fut in futures:
                i, n, k = futures[fut]
                b, res = fut.result()
                out[i:i + n, k * nb + b] = res
                self._advance(n)
        return out

    def _advance(self, n):
        if self.bar is not None:
            self.bar.update(n)

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()

    def abort(self):
        """Stop the workers now, their running tasks unfinished (on SIGINT/SIGTERM)."""
        if self.pool is not None:
            # shutdown() alone waits for the running tasks (tens of seconds on a big budget);
            # ProcessPoolExecutor has no public way to stop its processes before 3.14.
            procs = list((getattr(self.pool, '_processes', None) or {}).values())
            for proc in procs:
                proc.terminate()
            for proc in procs:
                proc.join(5.0)
            # The pool sees its workers gone (broken): its threads end without waiting.
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def tunable_names(start, mode):
    """Return the settings the search changes: those of ``TUNABLE`` with a start value > 0."""
    names = []
    for n in TUNABLE:
        if n == 'mag_noise' and (mode == '6d' or not start.use_mag):
            continue
        if n == 'zero_rate_noise' and not start.rest_detection:
            continue
        if getattr(start, n) > 0.0:
            names.append(n)
    return names


def _bounds(name):
    for f in FilterSettings.__dataclass_fields__.values():
        if f.name == name:
            lo = f.metadata['low'] or 0.0
            hi = f.metadata['high']
            return math.log10(max(lo, 1e-15)), math.log10(hi)
    raise ValueError(name)


def candidates(center, names, n, spread, rng, include_center=False):
    """Return ``n`` Latin-hypercube samples (log10) within +-``spread`` decades of ``center``.

    :param center: ``FilterSettings``; ``names``: the settings to vary.
    :returns: list of ``FilterSettings``.
    """
    out = [center] if include_center else []
    k = n - len(out)
    if k <= 0 or not names:
        return out[:max(n, 1)]
    u = (rng.permuted(np.tile(np.arange(k), (len(names), 1)), axis=1).T
         + rng.random((k, len(names)))) / k
    for row in u:
        changes = {}
        for name, x in zip(names, row):
            lo, hi = _bounds(name)
            c = math.log10(getattr(center, name))
            changes[name] = float(10.0 ** min(hi, max(lo, c + spread * (2.0 * x - 1.0))))
        out.append(center.replaced(**changes))
    return out


def round_sizes(budget):
    """Return the number of parameter sets per round for a total ``budget`` (>= 3)."""
    sizes = [max(1, int(round(budget * s))) for s in ROUND_SHARES]
    sizes[0] += budget - sum(sizes)
    return sizes


def prior_penalty(sets, start, names, weight):
    """Return the regularising penalty of each set: ``weight`` times its squared log distance.

    :param sets: list of ``FilterSettings``.
    :param start: the start ``FilterSettings`` (the prior's centre).
    :param names: the tuned settings.
    :param weight: degrees of RMSE per squared decade away from the start (>= 0).
    :returns: (M,) penalty in degrees.
    """
    if weight == 0.0 or not names:
        return np.zeros(len(sets))
    c = np.log10([getattr(start, n) for n in names])
    x = np.log10([[getattr(s, n) for n in names] for s in sets])
    return weight * np.sum((x - c) ** 2, axis=1)


def search(evaluate, start, names, budget, objectives, seed=0, prior_weight=0.0):
    """Minimise the mean RMSE over each objective's bags; return the best per objective.

    The objective of a set is its mean RMSE over the objective's bags plus
    ``prior_penalty`` (a Gaussian prior in log space around the start): a set far from the
    start must earn its distance, which keeps a search on few bags from trading the unseen
    cases the start was chosen for against small gains on the seen ones.

    :param evaluate: callable ``settings_list -> (M, B)`` RMSE.
    :param objectives: list of bag-index lists; the first round is shared by all of them,
        the refinements of all objectives run in one batch.
    :param prior_weight: degrees per squared decade (0: plain mean RMSE).
    :returns: list per objective of ``(best FilterSettings, its (B,) RMSE, start (B,) RMSE)``.
    """
    rng = np.random.default_rng(seed)
    sizes = round_sizes(budget)
    sets = candidates(start, names, sizes[0], ROUND_SPREADS[0], rng, include_center=True)
    scores = evaluate(sets)
    pen = prior_penalty(sets, start, names, prior_weight)
    start_scores = scores[0]
    best = []
    for obj in objectives:
        i = int(np.argmin(scores[:, obj].mean(axis=1) + pen))
        best.append((sets[i], scores[i], scores[i, obj].mean() + pen[i]))
    for size, spread in zip(sizes[1:], ROUND_SPREADS[1:]):
        batch, owner = [], []
        for k, (s, _, _) in enumerate(best):
            c = candidates(s, names, size, spread, rng)
            batch += c
            owner += [k] * len(c)
        if not batch:
            break
        sc = evaluate(batch)
        pen = prior_penalty(batch, start, names, prior_weight)
        owner = np.asarray(owner)
        for k, obj in enumerate(objectives):
            rows = np.flatnonzero(owner == k)
            objective = sc[rows][:, obj].mean(axis=1) + pen[rows]
            j = int(np.argmin(objective))
            if objective[j] < best[k][2]:
                best[k] = (batch[rows[j]], sc[rows[j]], objective[j])
    return [(s, sc, start_scores) for s, sc, _ in best]


def write_params(path, params, tuned, header_lines):
    """Write a ROS 2 parameter file: ``params`` with ``tuned`` values, under ``/**``."""
    merged = dict(params)
    merged.update(tuned)
    lines = [f'# {h}' for h in header_lines] + ['/**:', '  ros__parameters:']
    lines += [f'    {k}: {_yaml_scalar(v)}' for k, v in merged.items()]
    interrupt.write_text(path, '\n'.join(lines) + '\n', prog='estimator tune')


def format_table(names, before, after, title_after='tuned'):
    """Return table lines: bag, RMSE before and after (deg), then the mean."""
    w = max([len(n) for n in names] + [4])
    lines = [f'{"bag":<{w}}  {"start":>8}  {title_after:>8}']
    for n, b, a in zip(names, before, after):
        lines.append(f'{n:<{w}}  {b:8.3f}  {a:8.3f}')
    lines.append(f'{"mean":<{w}}  {np.mean(before):8.3f}  {np.mean(after):8.3f}')
    return lines


def add_arguments(parser):
    """Add the ``estimator tune`` arguments to ``parser``."""
    from estimator.replay import add_settings_arguments
    parser.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 bags with ground truth')
    parser.add_argument('--out', required=True, metavar='YAML',
                        help='parameter file to write (start parameters + tuned values)')
    parser.add_argument('--metric', choices=METRICS, default='9d',
                        help='9d: with the magnetometer; 6d: use_mag false, heading-aligned; '
                             'both: the mean over both (one file for 9D and 6D)')
    parser.add_argument('--budget', type=int, default=192,
                        help='parameter sets evaluated by the search (>= 3)')
    parser.add_argument('--loo', action='store_true',
                        help='also tune on all bags but one and score the left-out one, '
                             'for each bag')
    parser.add_argument('--prior-weight', type=float, default=PRIOR_WEIGHT, metavar='DEG',
                        help='regularisation: degrees of RMSE a set must gain per squared '
                             'decade it moves from the start (0: plain mean RMSE; default '
                             f'{PRIOR_WEIGHT})')
    parser.add_argument('--workers', type=int, default=2, help='processes (bags in parallel)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the search')
    add_settings_arguments(parser)


def _error(message):
    print(f'estimator tune: error: {" ".join(str(message).split())}', file=sys.stderr)
    return 2


def run(args):
    """Run ``estimator tune``; return the exit code."""
    try:
        if args.budget < 3:
            raise ValueError(f'--budget must be >= 3, got {args.budget}')
        if not (args.prior_weight >= 0.0 and math.isfinite(args.prior_weight)):
            raise ValueError(f'--prior-weight must be >= 0, got {args.prior_weight}')
        if args.loo and len(args.bags) < 2:
            raise ValueError('--loo needs at least two bags')
        out = Path(args.out)
        if not out.parent.is_dir():
            raise ValueError(f'the folder of --out {out} does not exist')
        params = merge_parameters(args.params_file, args.params)
        start, _ = settings_from_parameters(params)
        start = _mode_settings(start, args.metric)
        bags = [prepare_bag(b) for b in args.bags]
    except ValueError as err:  # BagError is a ValueError
        return _error(err)
    names = tunable_names(start, args.metric)
    if not names:
        return _error('no noise setting with a value > 0 to tune')
    nb = len(bags)
    modes = metric_modes(args.metric)
    ncol = nb * len(modes)
    objectives = [list(range(ncol))]
    if args.loo:
        objectives += [[c for c in range(ncol) if c % nb != i] for i in range(nb)]
    sizes = round_sizes(args.budget)
    total = (sizes[0] + len(objectives) * sum(sizes[1:])) * ncol
    print(f'tuning {", ".join(names)} on {nb} bag(s), metric {args.metric}, budget '
          f'{args.budget} (rounds {"/".join(map(str, sizes))}'
          + (f', {len(objectives) - 1} leave-one-out searches' if args.loo else '') + ')')
    try:
        from tqdm import tqdm
        bar = tqdm(total=total, unit='set-bag', file=sys.stderr, mininterval=1.0)
    except ImportError:  # pragma: no cover - tqdm is a pinned dependency
        bar = None
    t0 = time.perf_counter()
    ev = Evaluator(bags, args.metric, workers=min(args.workers, nb), bar=bar)
    try:
        results = search(ev, start, names, args.budget, objectives, seed=args.seed,
                         prior_weight=args.prior_weight)
    except KeyboardInterrupt:  # SIGINT or SIGTERM: nothing is written
        ev.abort()
        raise
    finally:
        ev.close()
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    best, after, before = results[0]
    tuned = {n: getattr(best, n) for n in names}
    if args.metric == '6d':
        tuned['use_mag'] = False
    names_of_bags = [b.name for b in bags]
    label = names_of_bags if len(modes) == 1 else [
        f'{n} {m}' for m in modes for n in names_of_bags]
    header = [f'Tuned by `estimator tune --metric {args.metric} --budget {args.budget} '
              f'--prior-weight {args.prior_weight:g}` on: '
              f'{", ".join(names_of_bags)}',
              f'mean {args.metric.upper()} RMSE {np.mean(before):.3f} deg (start) -> '
              f'{np.mean(after):.3f} deg (tuned)']
    write_params(out, params, tuned, header)
    print(f'searched {sum(sizes) if not args.loo else total // ncol} parameter sets in '
          f'{elapsed:.1f} s')
    print('tuned: ' + ', '.join(f'{n} {getattr(start, n):.4g} -> {tuned[n]:.4g}'
                                for n in names))
    print(f'{args.metric.upper()} RMSE, deg:')
    for line in format_table(label, before, after):
        print(line)
    if args.loo:
        print('leave-one-out (tuned on the other bags, scored on this one), deg:')
        loo = [results[1 + c % nb][1][c] for c in range(ncol)]
        for line in format_table(label, before, loo, 'loo'):
            print(line)
        for i in range(nb):
            s = results[1 + i][0]
            print(f'  {names_of_bags[i]}: '
                  + ', '.join(f'{n} {getattr(s, n):.4g}' for n in names))
    print(f'output: {out}')
    return 0
