"""Optuna's search starts where lhs does: around the start settings, at lhs's scale."""

import math

import numpy as np
import pytest

from conftest import CONFIG_DIR
from estimator import tune
from estimator.params import load_settings

pytest.importorskip('optuna')

NAMES = ['gyro_noise', 'accel_noise', 'mag_noise']


def _start():
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    return fs.replaced(accel_noise=0.1, gyro_noise=1e-3, mag_noise=1e-6)


def _recorder(rounds):
    """Return an evaluator that records each call's sets and scores (M, 2): best away."""
    def evaluate(sets):
        rounds.append(sets)
        x = np.log10([[s.gyro_noise, s.accel_noise] for s in sets])
        d = np.sum((x - np.log10([3e-3, 0.03])) ** 2, axis=1)
        return np.stack([1.0 + d, 1.5 + d], axis=1)
    return evaluate


def _offsets(sets, start):
    """Return (M, len(NAMES)) log10 offsets of ``sets`` from ``start``, decades."""
    c = np.log10([getattr(start, n) for n in NAMES])
    return np.log10([[getattr(s, n) for n in NAMES] for s in sets]) - c


def test_cmaes_first_generation_is_centred_on_the_start_at_lhs_scale():
    start = _start()
    rounds = []
    tune.optuna_search(_recorder(rounds), start, NAMES, 1 + 2 * 64, [[0, 1]],
                       sampler='cmaes', batch=64)
    assert [len(r) for r in rounds] == [1 + 64, 64]
    assert rounds[0][0] == start  # the start is scored with the first generation
    x = _offsets(rounds[0][1:], start)
    sigma = tune.OPTUNA_SIGMA
    assert sigma == pytest.approx(0.4 / math.sqrt(3.0))
    # No random round over the +-1.5-decade box (its standard deviation: 0.87 decade).
    np.testing.assert_array_less(np.abs(x.mean(axis=0)), 3.0 * sigma / math.sqrt(64))
    std = x.std(axis=0)
    np.testing.assert_array_less(0.7 * sigma, std)
    np.testing.assert_array_less(std, 1.3 * sigma)
    # The second generation has moved towards the minimum (gyro up, accel down), a step of
    # the same order, not a jump across the box.
    step = _offsets(rounds[1], start).mean(axis=0)
    assert step[0] > 0.0 and step[1] < 0.0
    assert np.all(np.abs(step) < 3.0 * sigma)


def test_tpe_first_round_is_a_latin_hypercube_around_the_start():
    start = _start()
    rounds = []
    n = 16
    tune.optuna_search(_recorder(rounds), start, NAMES, 1 + 3 * n, [[0, 1]], sampler='tpe',
                       batch=n)
    assert [len(r) for r in rounds] == [1 + n, n, n]
    half = tune.ROUND_SPREADS[1]
    x = _offsets(rounds[0][1:], start)
    # One sample per stratum of the +-half box in each setting.
    strata = np.floor((x + half) / (2.0 * half) * n).astype(int)
    for column in strata.T:
        assert sorted(column) == list(range(n))
    # Every later set stays in TPE's box (+-half decades), and the model uses what it has
    # learned: the minimum lies outside, at the corner it moves to.
    later = _offsets(rounds[1] + rounds[2], start)
    assert np.all(np.abs(later) <= half + 1e-9)
    assert later[:, 0].mean() > 0.0 and later[:, 1].mean() < 0.0


@pytest.mark.parametrize('sampler', tune.SAMPLERS)
def test_the_start_is_told_once_and_not_counted_in_the_budget(tmp_path, sampler):
    start = _start()
    rounds = []
    studies = tune.open_studies(2, tmp_path / 's.journal')
    res = tune.optuna_search(_recorder(rounds), start, NAMES, 13, [[0, 1], [1]],
                             sampler=sampler, batch=4, studies=studies)
    assert [len(r) for r in rounds] == [1 + 8, 8, 8]  # 12 sets per study and the start
    for k, st in enumerate(studies):
        trials = [t for t in st.get_trials() if t.state.name == 'COMPLETE']
        marked = [t for t in trials if t.user_attrs.get('start')]
        assert len(trials) == 13 and len(marked) == 1
        assert marked[0].params == {n: getattr(start, n) for n in NAMES}
        assert marked[0].value == pytest.approx(np.mean(_recorder([])([start])[0][[0, 1][k:]]))
    # Going on with the finished studies scores nothing and tells the start no second time.
    again = tune.optuna_search(_recorder(rounds), start, NAMES, 13, [[0, 1], [1]],
                               sampler=sampler, batch=4,
                               studies=tune.open_studies(2, tmp_path / 's.journal',
                                                         resume=True))
    assert len(rounds) == 3
    for st in tune.open_studies(2, tmp_path / 's.journal', resume=True):
        assert sum(bool(t.user_attrs.get('start')) for t in st.get_trials()) == 1
    for (b1, s1, _), (b2, s2, _) in zip(res, again):
        assert b1 == b2
        np.testing.assert_array_equal(s1, s2)


class _Interrupt(Exception):
    pass


@pytest.mark.parametrize('sampler', tune.SAMPLERS)
def test_a_search_interrupted_in_its_first_round_resumes_to_the_same_trials(tmp_path, sampler):
    start = _start()
    kwargs = {'seed': 2, 'prior_weight': 0.05, 'sampler': sampler, 'batch': 4}
    ref = tune.open_studies(1, tmp_path / 'ref.journal')
    tune.optuna_search(_recorder([]), start, NAMES, 9, [[0, 1]], studies=ref, **kwargs)

    def dies(sets):
        raise _Interrupt

    path = tmp_path / 's.journal'
    with pytest.raises(_Interrupt):  # the first round asked (the start not yet scored)
        tune.optuna_search(dies, start, NAMES, 9, [[0, 1]], studies=tune.open_studies(1, path),
                           **kwargs)
    rounds = []
    got = tune.open_studies(1, path, resume=True)
    tune.optuna_search(_recorder(rounds), start, NAMES, 9, [[0, 1]], studies=got, **kwargs)
    assert [len(r) for r in rounds] == [1 + 4, 4]
    assert ([(t.number, t.params, t.value) for t in got[0].get_trials()]
            == [(t.number, t.params, t.value) for t in ref[0].get_trials()])
