"""Tune the noise settings on bags with ground truth (batched kernel, BROAD-style RMSE).

Searches the noise settings (in log space) that minimise the mean BROAD-style RMSE over the
given bags: the movement intervals of the sidecar ``<bag>.broad.json`` beside a bag, or the
whole bag after its first 10 s when there is none; ``--metric 9d`` scores the sign-invariant
attitude angle with the magnetometer, ``6d`` without it (``use_mag`` false) after removing one
constant heading offset per bag, ``both`` averages both over every bag (one settings file for
9D and 6D). The search runs many parameter sets at once through the compiled filter kernel
(``estimator.filter``, the node's filter and input rules). ``--search lhs`` (default): a
Latin-hypercube round over +-1.5 decades around the start settings (the start itself included),
then two refinement rounds (+-0.4 and +-0.1 decades) around the best so far. ``--search
optuna``: Optuna's ask-and-tell (log scale), ``--batch`` sets asked per round and scored in
one batched run per bag, with ``--sampler cmaes`` (CMA-ES over the same +-1.5 decades, one
generation per round, the first drawn around the start with lhs's first refinement's spread)
or ``tpe`` (over +-0.4 decades, the first round a Latin hypercube there); both are told the
start's score. ``--study FILE`` keeps the study in Optuna's journal file,
and ``--resume`` goes on with an interrupted one (the sets asked but not told are scored first;
nothing is lost). A set's objective is its mean RMSE plus a regularising penalty,
``--prior-weight`` degrees per squared decade it lies from the start (a log-space prior around
the start settings), so that a search on few bags keeps what the start was chosen for unless
the data asks clearly for something else. ``--out`` receives the start parameters with the
tuned values, as a ROS 2 parameter file the node and ``estimator replay`` accept; the
before/after table (per bag and mean) is printed. ``--loo`` also runs the cross-check: for each
bag, the same search on the other bags only (the first round is shared), then the left-out bag
scored with the result.

The work runs as tasks (a bag's path, a batch of parameter sets, a mode) on
``estimator.executor``: a local process pool (``--workers``, default every core) or a Ray
cluster (``--ray``); each worker reads the bags where they are and keeps the last few.

``--out`` is written under a temporary name and renamed when complete: a search stopped by
SIGINT or SIGTERM writes nothing (exit code 130 or 143) and leaves an existing file as it was.

Exit codes: 0 success, 2 bad arguments or unreadable input (one line on stderr), 130 after
SIGINT, 143 after SIGTERM.
"""

from collections import OrderedDict
from dataclasses import dataclass
import math
from pathlib import Path
import sys
import time
import warnings

import numpy as np

from estimator import interrupt, metrics
from estimator import quaternion as qm
from estimator.bag import load_arrays
from estimator.filter.kernel import Events, KernelFilter
from estimator.params import _yaml_scalar, merge_parameters
from estimator.replay import add_settings_arguments, parameter_scope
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
# Estimates (rows x sets) per block of score_estimates: temporaries of 512 KiB, in cache.
SCORE_BLOCK = 1 << 16


@dataclass
class TuneBag:
    """A bag prepared for scoring: inputs, which estimates to record, the reference.

    :param arrays: ``estimator.bag.BagArrays``.
    :param record: (R,) indices into the bag's estimates to record.
    :param ref_rows: (n,) row of the recorded estimates for each scored reference sample.
    :param ref_q: (n, 4) reference attitudes of the scored samples.
    :param n_missing: scored reference samples without an estimate of the same stamp.
    :param path: the bag folder as given (tasks name the bag by it).
    :param events: the bag's inputs as kernel ``Events``.
    :param record_events: (R,) event indices of the recorded estimates.
    :param node_settings: ``NodeSettings`` whose input rules the filter applies (or None).
    """

    name: str
    arrays: object
    record: np.ndarray
    ref_rows: np.ndarray
    ref_q: np.ndarray
    n_missing: int
    sidecar: bool
    path: str = ''
    events: object = None
    record_events: np.ndarray = None
    node_settings: object = None


def estimate_events(events, node_settings=None):
    """Return the indices of the IMU events that yield an estimate (as EstimatorCore), (E,).

    Which events these are follows the input rules (``node_settings``) and, only through a
    non-finite state, the filter settings: they are found with the default filter.
    """
    kf = KernelFilter([FilterSettings()], node_settings)
    res = kf.run(events, record='imu', record_mode='q')
    return res.record_events[~np.isnan(res.record[:, 0, 0])]


def prepare_bag(path, node_settings=None):
    """Read a bag with ground truth and work out its scored samples (BROAD's matching rule).

    :param path: the bag folder; its sidecar is ``<folder>.broad.json`` beside it, if any.
    :param node_settings: ``NodeSettings`` (the input rules), default defaults.
    :raises ValueError: on an unreadable bag, one without ground truth or nothing to score.
    """
    path = Path(path)
    arrays = load_arrays(path)
    if arrays.gt_q is None or not len(arrays.gt_q):
        raise ValueError(f'{path}: no ground truth (/ground_truth/pose) to tune against')
    events = Events.from_arrays(arrays.kinds, arrays.stamps_ns, arrays.values)
    est = estimate_events(events, node_settings)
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
                   int(np.count_nonzero(~ok)), side.is_file(), str(path), events,
                   est[record], node_settings)


def _attitude_errors(q_rec, rows, q_ref):
    """Return the error quaternions ``e = q_est (x) q_ref^-1`` of recorded estimates.

    :param q_rec: (R, 4, M) recorded estimates x, y, z, w (unit, or NaN where none).
    :param rows: (n,) rows of ``q_rec`` to take.
    :param q_ref: (n, 4) unit reference attitudes x, y, z, w of those rows.
    :returns: ``(e1, e2, e3, e0)``, each (n, M), of the norm of the estimates (the angles
        taken of them below do not depend on it, so the estimates are not normalised again).
    """
    qe = q_rec[rows]  # (n, 4, M)
    # q_ref^-1 = [-v, w]
    a1, a2, a3, a0 = qe[:, 0], qe[:, 1], qe[:, 2], qe[:, 3]
    b1, b2, b3, b0 = (-q_ref[:, 0:1], -q_ref[:, 1:2], -q_ref[:, 2:3], q_ref[:, 3:4])
    return (a0 * b1 + b0 * a1 + a2 * b3 - a3 * b2,
            a0 * b2 + b0 * a2 + a3 * b1 - a1 * b3,
            a0 * b3 + b0 * a3 + a1 * b2 - a2 * b1,
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3)


def score_estimates(q_rec, bag, mode):
    """Return BROAD RMSE in degrees per set of recorded estimates (as ``metrics.broad_rmse``).

    The angle of each error quaternion e is ``2 atan(|e_v| / |e0|)`` (sign-invariant); 6D
    first removes each set's mean heading offset, the circular mean of the error's heading
    ``psi = 2 atan2(e3, e0)``, whose sine and cosine are ``2 e3 e0 / d`` and
    ``(e0^2 - e3^2) / d`` with ``d = e0^2 + e3^2`` (where d = 0, atan2 gives a heading of 0,
    as ``metrics.broad_rmse`` takes it). The scored rows go in blocks of about ``SCORE_BLOCK``
    estimates, so that the arithmetic's temporaries stay in the core's cache: over all rows at
    once they are tens of MB per array at 256 sets, and the task was bound by memory, which
    the cores share. 6D passes twice (the offset, then the errors).

    :param q_rec: (R, 4, M) recorded estimates x, y, z, w (unit, or NaN where none).
    :param bag: ``TuneBag``.
    :param mode: ``9d`` (angle) or ``6d`` (after removing the mean heading offset).
    :returns: (M,) RMSE in degrees (nan when an estimate is not finite).
    """
    rows = bag.ref_rows
    n, m = len(rows), q_rec.shape[2]
    q_ref = qm.normalize(bag.ref_q)
    step = max(1, SCORE_BLOCK // max(1, m))
    blocks = [slice(j, j + step) for j in range(0, n, step)]
    turn = None
    if mode == '6d':
        sin_sum, cos_sum = np.zeros(m), np.zeros(m)
        for b in blocks:
            _, _, e3, e0 = _attitude_errors(q_rec, rows[b], q_ref[b])
            d = e0 * e0 + e3 * e3
            inv = 1.0 / np.where(d > 0.0, d, np.inf)
            sin_sum += (2.0 * e3 * e0 * inv).sum(axis=0)
            # d = 0: atan2(0, 0) = 0, a heading of 0 as metrics takes it (cos 1)
            cos_sum += np.where(d == 0.0, 1.0, (e0 * e0 - e3 * e3) * inv).sum(axis=0)
        off = np.arctan2(sin_sum, cos_sum)
        turn = np.cos(-0.5 * off), np.sin(-0.5 * off)  # [0, 0, s, c] (x) e
    square_sum = np.zeros(m)
    for b in blocks:
        e1, e2, e3, e0 = _attitude_errors(q_rec, rows[b], q_ref[b])
        if turn is not None:
            c, s = turn
            e1, e2, e3, e0 = c * e1 - s * e2, c * e2 + s * e1, c * e3 + s * e0, c * e0 - s * e3
        with np.errstate(divide='ignore'):  # e0 = 0: 180 deg, atan(inf) = pi / 2
            total = 2.0 * np.arctan(np.sqrt(e1 * e1 + e2 * e2 + e3 * e3) / np.abs(e0))
        square_sum += (total * total).sum(axis=0)
    return np.degrees(np.sqrt(square_sum / n))


def _mode_settings(s, mode):
    """Return the settings ``s`` scored in ``mode`` ('9d' or '6d': without the magnetometer).

    Only the estimates are scored: ``published_gyro_scale_sigma``'s consider term changes the
    published covariance alone (q and P stay: test_honesty_rules.py), so it is dropped, which
    lets the kernel's lane groups take the sets (they carry no gyro scale sensitivity).
    """
    if s.published_gyro_scale_sigma > 0.0:
        s = s.replaced(published_gyro_scale_sigma=0.0)
    return s.replaced(use_mag=False) if mode == '6d' and s.use_mag else s


def score_sets(bag, settings_list, mode='9d'):
    """Return the BROAD RMSE (deg) of each parameter set on one bag, (M,).

    The sets run at once through the compiled kernel (``estimator.filter``): the node's
    filter with ``EstimatorCore``'s input rules (the bag's ``node_settings``).
    """
    sets = [_mode_settings(s, mode) for s in settings_list]
    out = np.empty(len(sets))
    for i in range(0, len(sets), MAX_SETS_PER_RUN):
        chunk = sets[i:i + MAX_SETS_PER_RUN]
        kf = KernelFilter(chunk, bag.node_settings)
        res = kf.run(bag.events, record=bag.record_events, record_mode='q')
        with np.errstate(all='ignore'):
            q = res.record.transpose(0, 2, 1)  # (R, 4, M); NaN where no estimate
            out[i:i + len(chunk)] = score_estimates(q, bag, mode)
    return np.where(np.isfinite(out), out, np.inf)


# Prepared bags kept by each process (a worker of the pool or of Ray, or the calling process):
# the tasks name a bag by its path, the worker reads it once and keeps the last few. A search
# cycles through its bags every round, so with more bags than this every task of a worker
# reads its bag again (least recently used goes first): 16 keeps the ten BROAD trials (about
# 18 MB each prepared, 7 s of CPU to read), with 8 a ten-trial search read them every round.
BAG_CACHE_SIZE = 16
_BAG_CACHE = OrderedDict()


def _cache_key(path, node_settings=None):
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return (str(p), None, node_settings)
    return (str(p), st.st_mtime_ns, node_settings)


def remember_bag(bag):
    """Keep a prepared ``TuneBag`` in this process's cache (under its path)."""
    key = _cache_key(bag.path, bag.node_settings)
    _BAG_CACHE[key] = bag
    _BAG_CACHE.move_to_end(key)
    while len(_BAG_CACHE) > BAG_CACHE_SIZE:
        _BAG_CACHE.popitem(last=False)
    return bag


def cached_bag(path, node_settings=None):
    """Return the prepared bag at ``path``, from this process's cache or read now.

    :param node_settings: ``NodeSettings`` of the input rules (None: defaults).
    :raises ValueError: as ``prepare_bag``.
    """
    key = _cache_key(path, node_settings)
    bag = _BAG_CACHE.get(key)
    if bag is None:
        return remember_bag(prepare_bag(path, node_settings))
    _BAG_CACHE.move_to_end(key)
    return bag


def check_task(path, node_settings=None):
    """Prepare the bag at ``path`` in this worker; return ``(name, error or None)``."""
    try:
        return cached_bag(path, node_settings).name, None
    except ValueError as err:  # BagError is a ValueError
        return Path(path).name, ' '.join(str(err).split())


def score_task(path, settings_list, mode, node_settings=None):
    """Return ``score_sets`` of the bag at ``path`` (read where it is): the executor's task.

    :param path: bag folder every worker can read.
    :param settings_list: the ``FilterSettings`` of the batch; ``mode``: ``9d`` or ``6d``.
    :param node_settings: ``NodeSettings`` of the input rules (None: defaults).
    :returns: (M,) RMSE in degrees.
    """
    return score_sets(cached_bag(path, node_settings), settings_list, mode)


def metric_modes(metric):
    """Return the scoring modes of a ``--metric``: ``9d``, ``6d`` or ``both`` (9D and 6D)."""
    if metric not in METRICS:
        raise ValueError(f'metric must be one of {", ".join(METRICS)}, got {metric!r}')
    return ('9d', '6d') if metric == 'both' else (metric,)


class Evaluator:
    """Score parameter sets on every bag, as tasks on an executor (``estimator.executor``).

    A task is one bag (its path), a batch of at most ``MAX_SETS_PER_RUN`` parameter sets and
    a mode; it returns their RMSE. Columns of the result: bag ``b`` in the ``k``-th mode of
    ``metric_modes(metric)`` is column ``k * B + b`` (``both``: the 9D scores of all bags,
    then their 6D scores). The result does not depend on the executor or its workers.

    :param bags: ``TuneBag`` objects or bag paths.
    :param executor: ``LocalExecutor`` or ``RayExecutor`` (None: a local one of ``workers``).
    :param workers: processes of the default executor (1: this process).
    :param bar: a tqdm bar advanced by the set-bag pairs scored, or None.
    :param node_settings: ``NodeSettings`` of the input rules (None: those of the given
        ``TuneBag`` objects, or the defaults for paths).
    """

    def __init__(self, bags, mode, workers=2, bar=None, executor=None, node_settings=None):
        from estimator.executor import LocalExecutor
        self.paths = []
        for b in bags:
            if isinstance(b, TuneBag):
                remember_bag(b)
                if node_settings is None:
                    node_settings = b.node_settings
                b = b.path
            self.paths.append(str(b))
        self.node_settings = node_settings
        self.modes = metric_modes(mode)
        self.bar = bar
        self._own = executor is None
        self.executor = LocalExecutor(max(1, workers)) if executor is None else executor

    def check(self):
        """Read every bag on the executor; return their names or raise the first error.

        :raises ValueError: naming the first bag that cannot be scored.
        """
        names = []
        for name, err in self.executor.map(check_task,
                                           [(p, self.node_settings) for p in self.paths]):
            if err is not None:
                raise ValueError(err)
            names.append(name)
        return names

    def __call__(self, settings_list):
        """Return (M, B * number of modes) RMSE in degrees."""
        nb = len(self.paths)
        out = np.empty((len(settings_list), nb * len(self.modes)))
        slots = [(i, min(MAX_SETS_PER_RUN, len(settings_list) - i), k * nb + b)
                 for b in range(nb) for k in range(len(self.modes))
                 for i in range(0, len(settings_list), MAX_SETS_PER_RUN)]
        tasks = [(self.paths[c % nb], settings_list[i:i + n], self.modes[c // nb],
                  self.node_settings) for i, n, c in slots]

        def done(j, res):
            i, n, c = slots[j]
            out[i:i + n, c] = res
            self._advance(n)

        self.executor.map(score_task, tasks, on_result=done)
        return out

    def _advance(self, n):
        if self.bar is not None:
            self.bar.update(n)

    def close(self):
        """Stop the executor when this evaluator made it."""
        if self._own:
            self.executor.close()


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


SEARCHES = ('lhs', 'optuna')
SAMPLERS = ('cmaes', 'tpe')
# Parameter sets asked of Optuna per batch by default (one batched run per bag and mode).
OPTUNA_BATCH = 32
# An objective that is not finite (a diverged set) is told as this many degrees.
WORST_OBJECTIVE = 1e4
# Optuna's first step from the start, decades (log10): the standard deviation of lhs's first
# refinement (uniform over +-ROUND_SPREADS[1]). CMA-ES's first generation is drawn around the
# start with it; TPE's first round is a Latin hypercube over +-ROUND_SPREADS[1] around it.
# The prior makes the useful region around a good start this small: a step of OPTUNA_SIGMA
# in each of five settings costs PRIOR_WEIGHT * 5 * 0.23^2 = 0.013 deg.
OPTUNA_SIGMA = ROUND_SPREADS[1] / math.sqrt(3.0)


def search_box(start, names, spread=ROUND_SPREADS[0]):
    """Return ``{name: (low, high)}``: +-``spread`` decades around the start, within bounds.

    :param start: ``FilterSettings`` (the box's centre); ``names``: the tuned settings.
    :param spread: half-width in decades (log10), ``ROUND_SPREADS[0]`` by default.
    """
    box = {}
    for n in names:
        lo, hi = _bounds(n)
        c = math.log10(getattr(start, n))
        box[n] = (10.0 ** max(lo, c - spread), 10.0 ** min(hi, c + spread))
    return box


def first_step(box):
    """Return CMA-ES's initial standard deviation in Optuna's unit-cube coordinates.

    Optuna's CMA-ES works on each parameter's log range scaled to [0, 1]; ``OPTUNA_SIGMA``
    decades over the widest range of ``box`` gives no parameter a larger first step than that.

    :param box: ``{name: (low, high)}`` of ``search_box``.
    :returns: the standard deviation (> 0) as a fraction of the widest log range.
    """
    width = max(math.log10(hi / lo) for lo, hi in box.values())
    return OPTUNA_SIGMA / width if width > 0.0 else OPTUNA_SIGMA


def make_sampler(kind, seed, batch, start=None, box=None):
    """Return an Optuna sampler: ``cmaes`` (CMA-ES, one generation per batch) or ``tpe``.

    With ``start`` and ``box``, CMA-ES's first generation is drawn around the start with a
    standard deviation of ``OPTUNA_SIGMA`` decades (``first_step``) instead of at random over
    the box (Optuna's CMA-ES samples at random until a trial is complete: this one knows its
    search space, ``box``, from the first ask); TPE's first round is the caller's
    (``optuna_search`` enqueues a design around the start), its model takes over from the
    second.

    :param seed: its seed (the search gives each batch its own, so that a resumed study
        asks what an uninterrupted one would).
    :param batch: parameter sets asked per round (CMA-ES's population size).
    :param start: ``{name: value}`` of the start settings (CMA-ES's initial mean), or None
        for Optuna's default (the box's centre, after one random generation).
    :param box: ``{name: (low, high)}`` of ``search_box`` (needed with ``start``).
    """
    import optuna
    if kind == 'cmaes':
        if start is None:
            return optuna.samplers.CmaEsSampler(seed=seed, popsize=batch,
                                                warn_independent_sampling=False)
        dists = {n: optuna.distributions.FloatDistribution(lo, hi, log=True)
                 for n, (lo, hi) in box.items() if hi > lo}

        class StartCmaEs(optuna.samplers.CmaEsSampler):
            """CMA-ES whose search space is known before the first trial completes."""

            def infer_relative_search_space(self, study, trial):
                return dict(dists)

        # x0 and sigma0 are deprecated since Optuna 4.9 (removal planned for 6.0, no
        # replacement named; the pinned 5.1 has them): silence the FutureWarning.
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', FutureWarning)
            return StartCmaEs(seed=seed, popsize=batch, x0=dict(start),
                              sigma0=first_step(box), n_startup_trials=0,
                              warn_independent_sampling=False)
    if kind == 'tpe':
        return optuna.samplers.TPESampler(seed=seed, multivariate=True,
                                          n_startup_trials=0 if start is not None else 10)
    raise ValueError(f'sampler must be one of {", ".join(SAMPLERS)}, got {kind!r}')


def open_studies(count, storage_path=None, resume=False, config=None):
    """Create (or, with ``resume``, load) one Optuna study per objective.

    :param count: number of objectives.
    :param storage_path: the journal file (``--study``), or None to keep the studies in memory.
    :param config: dict stored with a new study and checked against a resumed one.
    :raises ValueError: when resuming without a study, or a new study would overwrite one,
        or the stored study was made with another ``config``.
    """
    import optuna
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if storage_path is None:
        if resume:
            raise ValueError('--resume needs --study FILE')
        storage = optuna.storages.InMemoryStorage()
    else:
        backend = optuna.storages.journal.JournalFileBackend(str(storage_path))
        storage = optuna.storages.JournalStorage(backend)
    existing = {s.study_name for s in optuna.get_all_study_summaries(storage)}
    studies = []
    for k in range(count):
        name = f'objective-{k}'
        if resume:
            if name not in existing:
                raise ValueError(f'--resume: no study {name} in {storage_path}')
            study = optuna.load_study(study_name=name, storage=storage)
            stored = study.user_attrs.get('config')
            if config is not None and stored != config:
                diff = sorted(k for k in set(stored or {}) | set(config)
                              if (stored or {}).get(k) != config.get(k))
                raise ValueError(f'--resume: the study in {storage_path} was made with other '
                                 f'arguments ({", ".join(diff)})')
        else:
            if name in existing:
                raise ValueError(f'the study file {storage_path} holds a study already: '
                                 'add --resume to go on with it, or name a new file')
            study = optuna.create_study(study_name=name, storage=storage,
                                        direction='minimize')
            if config is not None:
                study.set_user_attr('config', config)
        studies.append(study)
    return studies


def _settings_of(start, params):
    return start.replaced(**{n: float(v) for n, v in params.items()})


def optuna_search(evaluate, start, names, budget, objectives, seed=0, prior_weight=0.0,
                  sampler='cmaes', batch=OPTUNA_BATCH, studies=None):
    """Minimise each objective with Optuna's ask-and-tell; return the best per objective.

    Each objective has its own study (``open_studies``); every round asks up to ``batch``
    parameter sets of each study, scores all of them in one ``evaluate`` call (one batched
    run per bag) and tells each study its sets' objective: the mean RMSE over its bags plus
    ``prior_penalty`` (as ``search``). The start is scored in the first round, then told to
    every study as a completed trial (marked ``start``), and is the result when no set beats
    it. The search starts where ``search`` does: CMA-ES's first generation is drawn around
    the start (``make_sampler``: ``OPTUNA_SIGMA`` decades, no random round), TPE's first
    round is a Latin hypercube over +-``ROUND_SPREADS[1]`` decades around it; CMA-ES may
    then go anywhere in the +-1.5-decade ``search_box``, TPE within +-``ROUND_SPREADS[1]``
    (its kernels are as wide as the gaps between its best trials and the box's ends).
    ``budget`` counts the start, as in ``search``. A study
    interrupted between ask and tell keeps its asked sets as running trials: the next call
    on it scores those first, so a resumed search loses nothing and, resumed at a round's
    end, asks what an uninterrupted one would (each round's sampler is seeded from ``seed``,
    the objective and the trials done).

    :param evaluate: callable ``settings_list -> (M, B)`` RMSE.
    :param objectives: list of column-index lists.
    :param sampler: ``cmaes`` or ``tpe``.
    :param batch: parameter sets per study and round (>= 1).
    :param studies: from ``open_studies`` (None: new studies in memory).
    :returns: list per objective of ``(best FilterSettings, its (B,) RMSE, start (B,) RMSE)``.
    """
    import optuna
    from optuna.trial import TrialState
    if batch < 1:
        raise ValueError(f'batch must be >= 1, got {batch}')
    if studies is None:
        studies = open_studies(len(objectives))
    if len(studies) != len(objectives):
        raise ValueError('one study per objective is needed')
    # TPE's kernels are as wide as the gaps between its best trials and the box's ends, so
    # it gets the box lhs refines in first; CMA-ES adapts its step, so it gets lhs's first.
    box = search_box(start, names, ROUND_SPREADS[1] if sampler == 'tpe' else ROUND_SPREADS[0])
    dists = {n: optuna.distributions.FloatDistribution(lo, hi, log=True)
             for n, (lo, hi) in box.items()}
    x0 = {n: float(getattr(start, n)) for n in names}
    n_trials = budget - 1
    start_scores = studies[0].user_attrs.get('start_scores')
    while True:
        asked = []  # (study index, trial number, FilterSettings)
        for k, st in enumerate(studies):
            for t in st.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
                asked.append((k, t.number, _settings_of(start, t.params)))
        if not asked:
            for k, st in enumerate(studies):
                if start_scores is not None:
                    _tell_start(st, x0, dists, float(np.mean(np.asarray(start_scores)[
                        objectives[k]])))
                done = sum(1 for t in st.get_trials(deepcopy=False,
                                                    states=(TrialState.COMPLETE,))
                           if not t.user_attrs.get('start'))
                m = min(batch, n_trials - done)
                if m <= 0:
                    continue
                k_seed = (seed * 1009 + k) * 100003
                st.sampler = make_sampler(sampler, k_seed + done, batch, x0, box)
                if sampler == 'tpe' and not st.get_trials(deepcopy=False):
                    # TPE's first round: a Latin hypercube around the start, at lhs's first
                    # refinement's spread (enqueued at once: a study interrupted before all
                    # are asked asks the rest first).
                    rng = np.random.default_rng(k_seed)
                    for s in candidates(start, names, m, ROUND_SPREADS[1], rng):
                        st.enqueue_trial({n: float(getattr(s, n)) for n in names})
                for _ in range(m):
                    t = st.ask(dists)
                    asked.append((k, t.number, _settings_of(start, t.params)))
        if not asked and start_scores is not None:
            break
        sets = [s for _, _, s in asked]
        if start_scores is None:
            sets = [start] + sets
        sc = evaluate(sets)
        if start_scores is None:
            start_scores = [float(x) for x in sc[0]]
            studies[0].set_user_attr('start_scores', start_scores)
            sc = sc[1:]
        pen = prior_penalty(sets[-len(asked):] if asked else [], start, names, prior_weight)
        for (k, number, _), row, p in zip(asked, sc, pen):
            value = float(np.mean(row[objectives[k]]) + p)
            studies[k].set_user_attr(f'scores-{number}', [float(x) for x in row])
            studies[k].tell(number, value if math.isfinite(value) else WORST_OBJECTIVE)
    start_scores = np.asarray(start_scores)
    results = []
    for k, (st, obj) in enumerate(zip(studies, objectives)):
        best = (start, start_scores, float(np.mean(start_scores[obj])))
        attrs = st.user_attrs
        for t in st.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
            if t.value < best[2] and not t.user_attrs.get('start'):
                best = (_settings_of(start, t.params),
                        np.asarray(attrs[f'scores-{t.number}']), t.value)
        results.append((best[0], best[1], start_scores))
    return results


def _tell_start(study, x0, dists, value):
    """Add the start to ``study`` as a completed trial (once), so that TPE models it.

    :param x0: ``{name: value}`` of the start; ``dists``: the search's distributions.
    :param value: the start's objective (its mean RMSE; no prior penalty at the start).
    """
    import optuna
    from optuna.trial import TrialState
    if any(t.user_attrs.get('start')
           for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))):
        return
    value = value if math.isfinite(value) else WORST_OBJECTIVE
    study.add_trial(optuna.trial.create_trial(params=x0, distributions=dists, value=value,
                                              user_attrs={'start': True}))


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
    parser.add_argument('--seed', type=int, default=0, help='seed of the search')
    parser.add_argument('--search', choices=SEARCHES, default='lhs',
                        help='lhs: Latin hypercube and two refinement rounds; optuna: '
                             "Optuna's ask-and-tell with --sampler (needs optuna)")
    parser.add_argument('--sampler', choices=SAMPLERS, default='cmaes',
                        help='the Optuna sampler (default cmaes)')
    parser.add_argument('--batch', type=int, default=OPTUNA_BATCH, metavar='N',
                        help='Optuna: parameter sets asked per round and objective '
                             f'(default {OPTUNA_BATCH})')
    parser.add_argument('--study', metavar='FILE',
                        help='Optuna: keep the study in this journal file (resumable)')
    parser.add_argument('--resume', action='store_true',
                        help='Optuna: go on with the study in --study FILE')
    add_settings_arguments(parser)
    from estimator import executor
    executor.add_arguments(parser)


def _error(message):
    print(f'estimator tune: error: {" ".join(str(message).split())}', file=sys.stderr)
    return 2


def _study_config(args, names, bags):
    return {'bags': [str(b) for b in bags], 'names': list(names), 'metric': args.metric,
            'budget': args.budget, 'loo': bool(args.loo), 'seed': args.seed,
            'sampler': args.sampler, 'batch': args.batch,
            'prior_weight': float(args.prior_weight), 'first_step': OPTUNA_SIGMA}


def run(args):
    """Run ``estimator tune``; return the exit code."""
    from estimator import executor as ex
    try:
        if args.budget < 3:
            raise ValueError(f'--budget must be >= 3, got {args.budget}')
        if not (args.prior_weight >= 0.0 and math.isfinite(args.prior_weight)):
            raise ValueError(f'--prior-weight must be >= 0, got {args.prior_weight}')
        if args.loo and len(args.bags) < 2:
            raise ValueError('--loo needs at least two bags')
        if args.search == 'lhs' and (args.study or args.resume):
            raise ValueError('--study and --resume need --search optuna')
        if args.resume and not args.study:
            raise ValueError('--resume needs --study FILE')
        if args.batch < 1:
            raise ValueError(f'--batch must be >= 1, got {args.batch}')
        if args.search == 'optuna':
            try:
                import optuna  # noqa: F401
            except ImportError:
                raise ValueError('--search optuna needs the optuna package '
                                 '(pip install -r requirements.txt)') from None
        out = Path(args.out)
        if not out.parent.is_dir():
            raise ValueError(f'the folder of --out {out} does not exist')
        params = merge_parameters(args.params_file, args.params, *parameter_scope(args))
        start, node = settings_from_parameters(params)
        start = _mode_settings(start, args.metric)
        for b in args.bags:
            if not Path(b).exists():
                raise ValueError(f'bag {b} does not exist')
        names = tunable_names(start, args.metric)
        if not names:
            raise ValueError('no noise setting with a value > 0 to tune')
        executor = ex.make_executor(args.workers, args.ray)
    except (ValueError, ex.ExecutorError) as err:  # BagError is a ValueError
        return _error(err)
    try:
        return _run(args, params, start, names, executor, node)
    except (ValueError, ex.ExecutorError) as err:
        return _error(err)
    finally:
        executor.close()


def _run(args, params, start, names, executor, node):
    nb = len(args.bags)
    modes = metric_modes(args.metric)
    ev = Evaluator(args.bags, args.metric, executor=executor, node_settings=node)
    names_of_bags = ev.check()
    ncol = nb * len(modes)
    objectives = [list(range(ncol))]
    if args.loo:
        objectives += [[c for c in range(ncol) if c % nb != i] for i in range(nb)]
    studies = None
    if args.search == 'optuna':
        studies = open_studies(len(objectives), args.study, args.resume,
                               _study_config(args, names, args.bags))
        total = (1 + len(objectives) * (args.budget - 1)) * ncol
        how = (f'optuna {args.sampler}, batches of {args.batch}'
               + (f', study {args.study}' + (' (resumed)' if args.resume else '')
                  if args.study else ''))
    else:
        sizes = round_sizes(args.budget)
        total = (sizes[0] + len(objectives) * sum(sizes[1:])) * ncol
        how = f'lhs rounds {"/".join(map(str, sizes))}'
    print(f'tuning {", ".join(names)} on {nb} bag(s), metric {args.metric}, budget '
          f'{args.budget} ({how}'
          + (f', {len(objectives) - 1} leave-one-out searches' if args.loo else '')
          + f'; {executor.describe()})')
    try:
        from tqdm import tqdm
        bar = tqdm(total=total, unit='set-bag', file=sys.stderr, mininterval=1.0,
                   disable=not sys.stderr.isatty())
    except ImportError:  # pragma: no cover - tqdm is a pinned dependency
        bar = None
    ev.bar = bar
    t0 = time.perf_counter()
    try:
        if args.search == 'optuna':
            results = optuna_search(ev, start, names, args.budget, objectives, seed=args.seed,
                                    prior_weight=args.prior_weight, sampler=args.sampler,
                                    batch=args.batch, studies=studies)
        else:
            results = search(ev, start, names, args.budget, objectives, seed=args.seed,
                             prior_weight=args.prior_weight)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    best, after, before = results[0]
    tuned = {n: getattr(best, n) for n in names}
    if args.metric == '6d':
        tuned['use_mag'] = False
    label = names_of_bags if len(modes) == 1 else [
        f'{n} {m}' for m in modes for n in names_of_bags]
    pw = prior_penalty([best], start, names, args.prior_weight)[0]
    header = [f'Tuned by `estimator tune --metric {args.metric} --budget {args.budget} '
              f'--prior-weight {args.prior_weight:g} --search {args.search}'
              + (f' --sampler {args.sampler} --batch {args.batch}'
                 if args.search == 'optuna' else '')
              + f'` on: {", ".join(names_of_bags)}',
              f'mean {args.metric.upper()} RMSE {np.mean(before):.3f} deg (start) -> '
              f'{np.mean(after):.3f} deg (tuned)']
    write_params(args.out, params, tuned, header)
    print(f'searched {total // ncol} parameter sets in {elapsed:.1f} s')
    print('tuned: ' + ', '.join(f'{n} {getattr(start, n):.4g} -> {tuned[n]:.4g}'
                                for n in names))
    print(f'objective (mean RMSE + prior): {np.mean(before):.4f} -> '
          f'{np.mean(after) + pw:.4f} deg')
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
    print(f'output: {args.out}')
    return 0
