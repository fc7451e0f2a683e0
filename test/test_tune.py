"""estimator tune: its score equals BROAD's rule, and it improves a deliberately bad start."""

import re

import numpy as np
import pytest

from conftest import BAGS_DIR, CONFIG_DIR
from estimator import batched, cli, metrics, replay, simulate, tune
from estimator.params import load_settings


@pytest.fixture(scope='module')
def auv():
    return tune.prepare_bag(BAGS_DIR / 'auv_waves')


@pytest.mark.parametrize('mode', ['9d', '6d'])
def test_score_equals_broad_rmse(auv, mode):
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    sets = [fs, fs.replaced(accel_noise=0.05)]
    sets = [tune._mode_settings(s, mode) for s in sets]
    q_all = batched.run_arrays(auv.arrays, sets)
    got = tune.score_estimates(q_all[auv.record], auv, mode)
    stamps = auv.arrays.stamps_ns[batched.estimate_events(auv.arrays)]
    a = auv.arrays
    start = int(stamps[0]) + tune.SKIP_NO_SIDECAR_NS
    for k in range(len(sets)):
        ref = metrics.broad_rmse(stamps, q_all[:, :, k], a.gt_stamps_ns, a.gt_q,
                                 [(start, int(a.gt_stamps_ns.max()) + 1)], mode=mode)
        assert got[k] == pytest.approx(ref.rmse_deg, rel=1e-9, abs=1e-9)
    assert got[0] < got[1]  # the bag's own accel_noise is the better one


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
