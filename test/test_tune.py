"""estimator tune: its score equals BROAD's rule, and it improves a deliberately bad start."""

import math
from pathlib import Path
import re
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import BAGS_DIR, CONFIG_DIR
from estimator import cli, metrics, replay, simulate, tune
from estimator.filter.kernel import KernelFilter
from estimator.params import load_settings


@pytest.fixture(scope='module')
def auv():
    return tune.prepare_bag(BAGS_DIR / 'auv_waves')


@pytest.mark.parametrize('mode', ['9d', '6d'])
def test_score_equals_broad_rmse(auv, mode):
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    sets = [fs, fs.replaced(accel_noise=0.05)]
    sets = [tune._mode_settings(s, mode) for s in sets]
    # every estimate of every set (the kernel with the core's rules), scored by BROAD's rule
    res = KernelFilter(sets).run(auv.events, record='imu', record_mode='q')
    ok = ~np.isnan(res.record[:, 0, 0])
    q_all = res.record[ok].transpose(0, 2, 1)  # (E, 4, M)
    stamps = auv.events.stamps[res.record_events[ok]]
    est = tune.estimate_events(auv.events)
    assert np.array_equal(res.record_events[ok], est)
    got = tune.score_estimates(q_all[auv.record], auv, mode)
    assert np.array_equal(got, tune.score_sets(auv, sets, mode))
    a = auv.arrays
    start = int(stamps[0]) + tune.SKIP_NO_SIDECAR_NS
    for k in range(len(sets)):
        ref = metrics.broad_rmse(stamps, q_all[:, :, k], a.gt_stamps_ns, a.gt_q,
                                 [(start, int(a.gt_stamps_ns.max()) + 1)], mode=mode)
        assert got[k] == pytest.approx(ref.rmse_deg, rel=1e-9, abs=1e-9)
    assert got[0] < got[1]  # the bag's own accel_noise is the better one


def _hamilton(a, b):
    """Return a (x) b for x, y, z, w quaternions broadcast over leading axes (score's product)."""
    a1, a2, a3, a0 = np.moveaxis(a, -1, 0)
    b1, b2, b3, b0 = np.moveaxis(b, -1, 0)
    return np.stack([a0 * b1 + b0 * a1 + a2 * b3 - a3 * b2, a0 * b2 + b0 * a2 + a3 * b1 - a1 * b3,
                     a0 * b3 + b0 * a3 + a1 * b2 - a2 * b1, a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3],
                    axis=-1)


@pytest.mark.parametrize('block', [tune.SCORE_BLOCK, 7, 1])
def test_score_estimates_of_known_errors(monkeypatch, block):
    """Errors R_z(psi_k) (x) R_x(theta_i): 9D scores the whole angle, 6D theta alone."""
    monkeypatch.setattr(tune, 'SCORE_BLOCK', block)
    rng = np.random.default_rng(3)
    n, psi = 50, np.array([0.3, -2.9, 0.0])  # a heading offset per set
    theta = rng.uniform(-0.2, 0.2, (n, 1)) * np.array([1.0, 2.0, 0.5])
    q_ref = rng.normal(size=(n, 4))
    q_ref /= np.linalg.norm(q_ref, axis=1, keepdims=True)
    e = _hamilton(np.stack([0 * psi, 0 * psi, np.sin(psi / 2), np.cos(psi / 2)], -1),
                  np.stack([np.sin(theta / 2), 0 * theta, 0 * theta, np.cos(theta / 2)], -1))
    q_est = _hamilton(e, q_ref[:, None])  # (n, M, 4); e = q_est (x) q_ref^-1
    rec = np.concatenate([np.full((1, 3, 4), np.nan), q_est])  # row 0 is never scored
    bag = SimpleNamespace(ref_rows=np.arange(1, n + 1), ref_q=q_ref)
    q_rec = rec.transpose(0, 2, 1)
    half = np.abs(np.arctan2(np.linalg.norm(e[..., :3], axis=-1), e[..., 3]))
    want_9d = np.degrees(np.sqrt(np.mean((2 * np.minimum(half, np.pi - half)) ** 2, axis=0)))
    np.testing.assert_allclose(tune.score_estimates(q_rec, bag, '9d'), want_9d, rtol=1e-12)
    want_6d = np.degrees(np.sqrt(np.mean(theta ** 2, axis=0)))
    np.testing.assert_allclose(tune.score_estimates(q_rec, bag, '6d'), want_6d, rtol=1e-9)
    # the estimates' scale does not matter; a NaN estimate makes its set's score NaN
    scaled = rec * 3.0
    np.testing.assert_allclose(tune.score_estimates(scaled.transpose(0, 2, 1), bag, '6d'),
                               want_6d, rtol=1e-9)
    rec[5, 1] = np.nan
    with np.errstate(invalid='ignore'):
        got = tune.score_estimates(rec.transpose(0, 2, 1), bag, '6d')
    assert np.isnan(got[1]) and np.isfinite(got[[0, 2]]).all()


def test_score_6d_error_without_heading_part():
    """Errors of 180 deg about a horizontal axis (e0 = e3 = 0) count as heading 0 (atan2)."""
    psi = 0.6
    heading = [0.0, 0.0, np.sin(psi / 2), np.cos(psi / 2)]
    e = np.array([[1.0, 0.0, 0.0, 0.0]] + [heading] * 3)  # pi about x, then a heading error
    bag = SimpleNamespace(ref_rows=np.arange(4), ref_q=np.array([[0.0, 0.0, 0.0, 1.0]] * 4))
    got = tune.score_estimates(e[:, None, :].transpose(0, 2, 1), bag, '6d')
    # BROAD's rule as metrics writes it: headings 0, psi, psi, psi; their circular mean removed
    h = np.array([0.0, psi, psi, psi])
    off = np.arctan2(np.mean(np.sin(h)), np.mean(np.cos(h)))
    c, s = np.cos(-off / 2), np.sin(-off / 2)
    e1, e2, e3, e0 = e.T
    e1, e2, e3, e0 = c * e1 - s * e2, c * e2 + s * e1, c * e3 + s * e0, c * e0 - s * e3
    total = 2 * np.arctan2(np.sqrt(e1 ** 2 + e2 ** 2 + e3 ** 2), np.abs(e0))
    np.testing.assert_allclose(got, [np.degrees(np.sqrt(np.mean(total ** 2)))], rtol=1e-12)


def test_tune_improves_a_bad_start(tmp_path, capsys):
    out = tmp_path / 'tuned.yaml'
    bad = ['-p', 'accel_noise:=0.01', '-p', 'gyro_noise:=0.05', '-p', 'mag_noise:=1e-4']
    code = cli.main(['tune', str(BAGS_DIR / 'auv_waves'), '--out', str(out), '--budget', '30',
                     '--workers', '1', '--params-file', str(CONFIG_DIR / 'auv_waves.yaml')]
                    + bad)
    assert code == 0
    text = capsys.readouterr().out
    row = re.search(r'^mean\s+([0-9.]+)\s+([0-9.]+)$', text, re.M)
    before, after = float(row.group(1)), float(row.group(2))
    assert after < 0.5 * before
    # The written file is a valid params file; replaying it with the single filter (the
    # node's code path) gives the printed score.
    fs, _ = load_settings([out])
    assert fs.world_frame == 'ned'
    assert fs.accel_noise != 0.01
    res = replay.replay_bag(BAGS_DIR / 'auv_waves', filter_settings=fs, sidecar=None)
    start = int(res.stamps_ns[0]) + tune.SKIP_NO_SIDECAR_NS
    ref = metrics.broad_rmse(res.stamps_ns, res.q, res.gt_stamps_ns, res.gt_q,
                             [(start, int(res.gt_stamps_ns.max()) + 1)])
    assert ref.rmse_deg == pytest.approx(after, abs=1e-3)


def test_bad_arguments_exit_2(tmp_path, capsys):
    out = tmp_path / 'x.yaml'
    assert cli.main(['tune', str(BAGS_DIR / 'auv_waves'), '--out', str(out),
                     '--budget', '2']) == 2
    assert cli.main(['tune', str(tmp_path / 'missing'), '--out', str(out)]) == 2
    assert cli.main(['tune', str(BAGS_DIR / 'auv_waves'), '--out', str(out), '--loo']) == 2
    assert cli.main(['tune', str(BAGS_DIR / 'auv_waves'), '--out', str(out),
                     '--prior-weight', '-1']) == 2
    err = capsys.readouterr().err
    assert err.count('estimator tune: error:') == 4
    assert not out.exists()


def test_candidates_stay_in_bounds_and_spread():
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    rng = np.random.default_rng(0)
    c = tune.candidates(fs, ['accel_noise', 'gyro_noise'], 20, 1.0, rng, include_center=True)
    assert c[0] == fs and len(c) == 20
    x = np.log10([s.accel_noise for s in c[1:]]) - np.log10(fs.accel_noise)
    assert x.min() >= -1.0 and x.max() <= 1.0 and x.max() - x.min() > 1.5
    assert tune.round_sizes(10) == [5, 3, 2]


def _fake_evaluate(sets):
    """Score (M, 2): bag 0 likes accel_noise 1e-3 a little, bag 1 does not care."""
    x = np.log10([s.accel_noise for s in sets])
    gain = 0.02 * np.minimum(np.abs(x + 3.0), 2.0)  # at most 0.04 deg better far from 0.1
    return np.stack([1.0 + gain, np.full(len(sets), 2.0)], axis=1)


@pytest.mark.parametrize('weight, moves', [(0.0, True), (0.05, False)])
def test_prior_keeps_the_start_against_a_small_gain(weight, moves):
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    start = fs.replaced(accel_noise=0.1)
    (best, after, before), = tune.search(_fake_evaluate, start, ['accel_noise'], 60, [[0, 1]],
                                         prior_weight=weight)
    moved = abs(np.log10(best.accel_noise) + 1.0)
    if moves:
        assert moved > 1.0 and after[0] < before[0] - 0.01
    else:
        # A move of d decades costs 0.05 d^2 and gains at most 0.02 d: staying within
        # 0.4 decades of the start is the only way to win.
        assert moved < 0.4
    pen = tune.prior_penalty([start, start.replaced(accel_noise=10.0)], start,
                             ['accel_noise'], weight)
    assert pen[0] == 0.0 and pen[1] == pytest.approx(weight * 4.0)


def test_metric_both_scores_9d_then_6d_columns(auv, tmp_path, capsys):
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    sets = [fs, fs.replaced(accel_noise=0.2)]
    both = tune.Evaluator([auv], 'both', workers=1)(sets)
    assert both.shape == (2, 2)
    np.testing.assert_array_equal(both[:, 0], tune.score_sets(auv, sets, '9d'))
    np.testing.assert_array_equal(both[:, 1], tune.score_sets(auv, sets, '6d'))
    assert both[0, 0] != both[0, 1]
    with pytest.raises(ValueError, match='metric'):
        tune.metric_modes('7d')
    # The command on a 30-s slice of the same scenario (the search's cost grows with the bag).
    bag = tmp_path / 'auv_short'
    simulate.write_scenario_bag(simulate.auv_scenario(seed=3, duration=30.0), bag)
    out = tmp_path / 'both.yaml'
    assert cli.main(['tune', str(bag), '--out', str(out), '--budget', '3',
                     '--workers', '1', '--metric', 'both',
                     '--params-file', str(CONFIG_DIR / 'auv_waves.yaml')]) == 0
    text = capsys.readouterr().out
    assert re.search(r'^auv_short 9d\s+[0-9.]+\s+[0-9.]+$', text, re.M)
    assert re.search(r'^auv_short 6d\s+[0-9.]+\s+[0-9.]+$', text, re.M)
    fs_out, _ = load_settings([out])
    assert fs_out.use_mag  # one file for both modes: 6D is -p use_mag:=false


@pytest.fixture(scope='module')
def small_bags(tmp_path_factory):
    """Two short simulated AUV bags (different seeds; one mcap, one sqlite3)."""
    root = tmp_path_factory.mktemp('tune_bags')
    bags = []
    for seed, storage in ((1, 'mcap'), (2, 'sqlite3')):
        path = root / f'auv_seed{seed}'
        assert cli.main(['simulate', 'auv', '--seed', str(seed), '--duration', '12',
                         '--storage', storage, '--output', str(path)]) == 0
        bags.append(path)
    return bags


def _tables(text):
    """Return {title: {bag: (start, after)}} of the score tables ``estimator tune`` prints."""
    tables, title = {}, None
    for line in text.splitlines():
        if line.endswith('deg:'):
            title = line
            tables[title] = {}
        m = re.match(r'^(\S+)\s+([0-9.]+)\s+([0-9.]+)$', line)
        if title is not None and m:
            tables[title][m.group(1)] = (float(m.group(2)), float(m.group(3)))
    return tables


def test_tune_in_parallel_on_several_bags_with_loo(small_bags, tmp_path, capsys):
    """Run ``--workers 2 --loo`` on two bags; replay what it printed with the single filter."""
    out = tmp_path / 'tuned.yaml'
    code = cli.main(['tune', *map(str, small_bags), '--out', str(out), '--budget', '6',
                     '--workers', '2', '--loo',
                     '--params-file', str(CONFIG_DIR / 'auv_waves.yaml')])
    assert code == 0
    text = capsys.readouterr().out
    tables = _tables(text)
    tuned = tables['9D RMSE, deg:']
    loo = tables['leave-one-out (tuned on the other bags, scored on this one), deg:']
    names = [b.name for b in small_bags]
    assert set(tuned) == set(loo) == set(names) | {'mean'}

    def replayed(bag, fs):
        """Score one bag with the single filter (the node's code path), as tune scores it."""
        res = replay.replay_bag(bag, filter_settings=fs, sidecar=None)
        start = int(res.stamps_ns[0]) + tune.SKIP_NO_SIDECAR_NS
        return metrics.broad_rmse(res.stamps_ns, res.q, res.gt_stamps_ns, res.gt_q,
                                  [(start, int(res.gt_stamps_ns.max()) + 1)]).rmse_deg

    # The written file scores what the table says on each bag (the pool's columns are the
    # right bags).
    fs, _ = load_settings([out])
    start_fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    for bag in small_bags:
        assert replayed(bag, fs) == pytest.approx(tuned[bag.name][1], abs=1.5e-3)
        assert replayed(bag, start_fs) == pytest.approx(tuned[bag.name][0], abs=1.5e-3)
    # Leave-one-out: each bag scored with the set tuned on the other bag (printed to 4
    # significant digits; test_loo_tunes_each_bag_on_the_others checks which bags it is
    # tuned on).
    lines = text.split('leave-one-out', 1)[1].splitlines()
    for bag in small_bags:
        (line,) = [ln for ln in lines if ln.strip().startswith(f'{bag.name}:')]
        values = dict(item.split() for item in line.split(':', 1)[1].split(','))
        loo_fs = start_fs.replaced(**{k: float(v) for k, v in values.items()})
        assert replayed(bag, loo_fs) == pytest.approx(loo[bag.name][1], abs=2e-3)
        assert loo[bag.name][0] == tuned[bag.name][0]


def test_loo_tunes_each_bag_on_the_others(small_bags, monkeypatch, capsys):
    """With made-up scores (bag 0 wants accel_noise 0.01, bag 1 wants 0.2), check the LOO sets.

    The Evaluator is replaced (no filter runs): this checks what ``estimator tune --loo``
    optimises for each left-out bag and what it prints.
    """
    targets = np.log10([0.01, 0.2])

    class FakeEvaluator:
        def __init__(self, bags, metric, workers=2, bar=None, executor=None,
                     node_settings=None):
            self.names = [Path(b).name for b in bags]
            assert self.names == [b.name for b in small_bags]

        def check(self):
            return self.names

        def __call__(self, sets):
            x = np.log10([s.accel_noise for s in sets])[:, None]
            return 1.0 + (x - targets[None, :]) ** 2

        def close(self):
            pass

    monkeypatch.setattr(tune, 'Evaluator', FakeEvaluator)
    out = small_bags[0].parent / 'loo.yaml'
    assert cli.main(['tune', *map(str, small_bags), '--out', str(out), '--budget', '40',
                     '--loo', '--prior-weight', '0', '-p', 'accel_noise:=0.05']) == 0
    text = capsys.readouterr().out.split('leave-one-out', 1)[1]
    for bag, other in ((0, 1), (1, 0)):
        line = re.search(rf'^  {small_bags[bag].name}: (.*)$', text, re.M).group(1)
        values = dict(item.split() for item in line.split(', '))
        # Left out, the bag gets the other bag's best value.
        assert abs(math.log10(float(values['accel_noise'])) - targets[other]) < 0.2, line
    fs, _ = load_settings([out])
    assert abs(math.log10(fs.accel_noise) - targets.mean()) < 0.2  # tuned on both
