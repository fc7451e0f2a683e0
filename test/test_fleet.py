"""Fleet scale: estimator evaluate, the executor (pool and Ray) and the Optuna search."""

import csv
import io
import json
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import CONFIG_DIR, REPO_ROOT
from estimator import bag as bagio
from estimator import cli, evaluate, executor, replay, simulate, tune
from estimator.params import load_settings

PARAMS = ['--params-file', str(CONFIG_DIR / 'auv_waves.yaml')]
# A deliberately poor start, so that the searches have something to find.
BAD = ['-p', 'accel_noise:=0.01', '-p', 'gyro_noise:=0.01', '-p', 'accel_nis_gate:=0.0']


@pytest.fixture(scope='module')
def fleet(tmp_path_factory):
    """Two short simulated AUV bags (the first with a BROAD sidecar) and one without truth."""
    root = tmp_path_factory.mktemp('fleet')
    paths = []
    for seed in (1, 2):
        p = root / f'auv{seed}'
        simulate.write_scenario_bag(simulate.auv_scenario(seed=seed, duration=16.0), p)
        paths.append(p)
    t0 = simulate.T0_NS
    (root / 'auv1.broad.json').write_text(json.dumps({'movement_intervals': [
        {'start_stamp_ns': t0 + 4_000_000_000, 'end_stamp_ns': t0 + 15_000_000_000}]}))
    no_truth = root / 'no_truth'
    with bagio.BagWriter(no_truth) as w:
        w.add_topic(replay.IMU_TOPIC, 'sensor_msgs/msg/Imu')
        for i in range(50):
            t = t0 + i * 10_000_000
            w.write(replay.IMU_TOPIC, t, bagio.imu_msg(t, 'imu_link', [0.0, 0.0, 0.0],
                                                       [0.0, 0.0, -9.81]))
    return paths, no_truth


def _run(capsys, argv):
    code = cli.main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_evaluate_table_json_and_csv_agree_with_the_replay(fleet, capsys):
    paths, _ = fleet
    bags = [str(p) for p in paths]
    code, text, _ = _run(capsys, ['evaluate', *bags, *PARAMS, '--workers', '1'])
    assert code == 0
    lines = text.splitlines()
    assert lines[0].split() == ['bag', 'samples', 'RMSE', 'incl', 'heading', 'BROAD',
                                'B-incl', 'NEES', 'in95', 'trace', 'rejected']
    assert [ln.split()[0] for ln in lines[1:]] == ['auv1', 'auv2', 'mean']
    code, out, _ = _run(capsys, ['evaluate', *bags, *PARAMS, '--workers', '1', '--json'])
    assert code == 0
    data = json.loads(out)
    fs, ns = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    for row, p in zip(data['bags'], paths):
        res = replay.replay_bag(p, None, fs, ns)  # the node's code path, one bag at a time
        assert row['samples'] == res.metrics['matched'] == 1600
        assert row['rmse_deg'] == res.metrics['angle_rmse_deg']
        assert row['inclination_rmse_deg'] == res.metrics['inclination_rmse_deg']
        assert row['heading_rmse_deg'] == res.metrics['heading_rmse_deg']
        assert row['rejected'] == sum(res.counters.values())
        assert row['error'] is None
        if res.broad is None:
            assert row['broad_rmse_deg'] is None
        else:
            assert row['broad_rmse_deg'] == res.broad['rmse_deg']
            assert row['broad_mode'] == '9D'
    assert data['bags'][0]['broad_rmse_deg'] is not None  # auv1 has the sidecar
    assert evaluate.evaluate(paths, fs, ns) == data['bags']  # the Python API
    mean = data['mean']
    assert mean['bags'] == 2
    assert mean['rmse_deg'] == pytest.approx(np.mean([r['rmse_deg'] for r in data['bags']]))
    assert mean['broad_rmse_deg'] == data['bags'][0]['broad_rmse_deg']  # one bag has it
    # The text table shows the same numbers, rounded.
    row1 = lines[1].split()
    assert float(row1[2]) == pytest.approx(data['bags'][0]['rmse_deg'], abs=5e-4)
    assert row1[5] != '-' and lines[2].split()[5] == '-'
    code, out, _ = _run(capsys, ['evaluate', *bags, *PARAMS, '--workers', '1', '--csv'])
    assert code == 0
    rows = list(csv.DictReader(io.StringIO(out)))
    assert [r['bag'] for r in rows] == ['auv1', 'auv2', 'mean']
    for r, j in zip(rows, data['bags'] + [mean]):
        assert float(r['rmse_deg']) == j['rmse_deg']  # repr of the float: exact
        assert (r['broad_rmse_deg'] == '') == (j['broad_rmse_deg'] is None)


def test_evaluate_bad_bags_are_reported_and_the_others_kept(fleet, tmp_path, capsys):
    paths, no_truth = fleet
    code, _, err = _run(capsys, ['evaluate', str(tmp_path / 'missing'), *PARAMS])
    assert code == 2
    assert err.strip().splitlines() == [f'estimator evaluate: error: bag '
                                        f'{tmp_path / "missing"} does not exist']
    not_a_bag = tmp_path / 'empty'
    not_a_bag.mkdir()
    code, out, err = _run(capsys, ['evaluate', str(paths[0]), str(no_truth), str(not_a_bag),
                                   *PARAMS, '--workers', '1', '--json'])
    assert code == 2
    data = json.loads(out)
    assert [r['error'] is None for r in data['bags']] == [True, False, False]
    assert data['bags'][1]['error'] == 'no ground truth in the bag'
    assert data['mean']['bags'] == 1
    assert data['mean']['rmse_deg'] == data['bags'][0]['rmse_deg']
    errs = err.strip().splitlines()
    assert len(errs) == 2 and all(e.startswith('estimator evaluate: error: ') for e in errs)
    code, _, err = _run(capsys, ['evaluate', str(paths[0]), *PARAMS, '--workers', '0'])
    assert code == 2 and 'workers' in err


def _tune_args(paths, out, *extra):
    return ['tune', *[str(p) for p in paths], '--out', str(out), *PARAMS, *BAD,
            '--budget', '9', *extra]


def test_two_workers_give_the_same_table_and_tuned_file_as_one(fleet, tmp_path, capsys):
    paths, _ = fleet
    bags = [str(p) for p in paths]
    tables = [_run(capsys, ['evaluate', *bags, *PARAMS, '--json', '--workers', w])[1]
              for w in ('1', '2')]
    assert tables[0] == tables[1]
    for search in (['--search', 'lhs'], ['--search', 'optuna', '--batch', '4']):
        files = []
        for w in ('1', '2'):
            out = tmp_path / f'tuned_{search[1]}_{w}.yaml'
            code, text, _ = _run(capsys, _tune_args(paths, out, '--workers', w, *search))
            assert code == 0, text
            files.append(out.read_text())
        assert files[0] == files[1]
        # The search improved the poor start (the tuned values differ from it).
        row = re.search(r'^mean\s+([0-9.]+)\s+([0-9.]+)$', text, re.M)
        assert float(row.group(2)) < float(row.group(1))


def _score_or_die(marker, path, settings_list, mode):
    """Score like ``tune.score_task``, but kill this process the first time (no marker)."""
    marker = Path(marker)
    if not marker.exists():
        marker.write_text('died once')
        os.kill(os.getpid(), signal.SIGKILL)
    return tune.score_task(path, settings_list, mode)


def _always_die(x):
    os.kill(os.getpid(), signal.SIGKILL)


def test_pool_runs_the_tasks_of_a_killed_worker_again(fleet, tmp_path):
    paths, _ = fleet
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    sets = [fs, fs.replaced(accel_noise=0.05)]
    tasks = [(str(tmp_path / 'marker'), str(p), sets, '9d') for p in paths]
    pool = executor.LocalExecutor(2)
    try:
        got = pool.map(_score_or_die, tasks)
    finally:
        pool.close()
    assert pool.restarts == 1 and (tmp_path / 'marker').exists()
    for g, p in zip(got, paths):
        np.testing.assert_array_equal(g, tune.score_sets(tune.prepare_bag(p), sets, '9d'))
    pool = executor.LocalExecutor(2, retries=1)
    try:
        with pytest.raises(executor.ExecutorError, match='died 2 times'):
            pool.map(_always_die, [(1,), (2,)])
    finally:
        pool.close()


def _sleep(seconds):
    time.sleep(seconds)
    return os.getpid()


def test_ctrl_c_stops_the_pool_at_once():
    pool = executor.LocalExecutor(2)

    def interrupt(i, pid):
        raise KeyboardInterrupt

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        pool.map(_sleep, [(0.0,), (0.0,), (60.0,), (60.0,)], on_result=interrupt)
    assert time.monotonic() - t0 < 30.0  # the 60-s tasks were not waited for
    assert pool._pool is None
    assert pool.map(_sleep, [(0.0,)] * 2) and pool._pool is not None  # usable again
    pool.close()


def _fake_evaluate(sets):
    """Score (M, 2): bag 0 likes accel_noise 1e-3 a little, bag 1 does not care."""
    x = np.log10([s.accel_noise for s in sets])
    gain = 0.02 * np.minimum(np.abs(x + 3.0), 2.0)
    return np.stack([1.0 + gain, np.full(len(sets), 2.0)], axis=1)


def _quadratic(sets):
    """Score (M, 2): both bags best at accel_noise 0.03, gyro_noise 3e-3."""
    x = np.log10([[s.accel_noise, s.gyro_noise] for s in sets])
    d = np.sum((x - np.log10([0.03, 3e-3])) ** 2, axis=1)
    return np.stack([1.0 + d, 1.5 + 2.0 * d], axis=1)


@pytest.mark.parametrize('sampler', tune.SAMPLERS)
def test_optuna_search_finds_the_minimum_and_keeps_the_prior(sampler):
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    start = fs.replaced(accel_noise=0.1, gyro_noise=1e-3)
    names = ['accel_noise', 'gyro_noise']
    (best, after, before), = tune.optuna_search(_quadratic, start, names, 49, [[0, 1]],
                                                sampler=sampler, batch=8)
    assert np.mean(after) < np.mean(before) - 0.3
    assert abs(np.log10(best.accel_noise / 0.03)) < 0.3
    np.testing.assert_array_equal(after, _quadratic([best])[0])
    # With the prior, a gain of at most 0.02 deg per decade does not pay for moving.
    start = fs.replaced(accel_noise=0.1)
    (best, _, _), = tune.optuna_search(_fake_evaluate, start, ['accel_noise'], 25, [[0, 1]],
                                       prior_weight=0.05, sampler=sampler, batch=8)
    assert abs(np.log10(best.accel_noise) + 1.0) < 0.4


class _Interrupt(Exception):
    pass


def _trials(studies):
    return [[(t.number, t.params, t.value, t.state.name) for t in st.get_trials()]
            for st in studies]


@pytest.mark.parametrize('sampler', tune.SAMPLERS)
def test_an_interrupted_optuna_study_resumes_to_the_same_result(tmp_path, sampler):
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    start = fs.replaced(accel_noise=0.1, gyro_noise=1e-3)
    names = ['accel_noise', 'gyro_noise']
    objectives = [[0, 1], [0]]
    kwargs = {'seed': 3, 'prior_weight': 0.01, 'sampler': sampler, 'batch': 4}
    ref_studies = tune.open_studies(2, tmp_path / 'ref.journal')
    ref = tune.optuna_search(_quadratic, start, names, 17, objectives, studies=ref_studies,
                             **kwargs)
    calls = []

    def dies_on_the_third_call(sets):
        calls.append(len(sets))
        if len(calls) == 3:
            raise _Interrupt
        return _quadratic(sets)

    path = tmp_path / 'study.journal'
    with pytest.raises(_Interrupt):
        tune.optuna_search(dies_on_the_third_call, start, names, 17, objectives,
                           studies=tune.open_studies(2, path), **kwargs)
    assert calls == [1 + 8, 8, 8]  # start + 4 per study, then 4 per study
    with pytest.raises(ValueError, match='--resume'):
        tune.open_studies(2, path)  # would overwrite the study
    studies = tune.open_studies(2, path, resume=True)
    running = [t for st in studies for t in st.get_trials() if t.state.name == 'RUNNING']
    assert len(running) == 8  # the interrupted round's sets, asked but not told
    got = tune.optuna_search(_quadratic, start, names, 17, objectives, studies=studies,
                             **kwargs)
    assert _trials(studies) == _trials(ref_studies)  # every trial kept, the same ones
    for (b1, s1, t1), (b2, s2, t2) in zip(got, ref):
        assert b1 == b2
        np.testing.assert_array_equal(s1, s2)
        np.testing.assert_array_equal(t1, t2)


def test_tune_study_arguments_are_checked(fleet, tmp_path, capsys):
    paths, _ = fleet
    out = tmp_path / 'x.yaml'
    study = tmp_path / 's.journal'
    opt = ['--search', 'optuna', '--batch', '4', '--workers', '1']
    assert _run(capsys, _tune_args(paths, out, *opt, '--resume'))[0] == 2
    assert _run(capsys, _tune_args(paths, out, '--study', str(study)))[0] == 2  # lhs
    assert _run(capsys, _tune_args(paths, out, *opt, '--batch', '0'))[0] == 2
    code, text, _ = _run(capsys, _tune_args(paths, out, *opt, '--study', str(study)))
    assert code == 0
    first = out.read_text()
    code, _, err = _run(capsys, _tune_args(paths, out, *opt, '--study', str(study)))
    assert code == 2 and 'add --resume' in err
    code, _, err = _run(capsys, _tune_args(paths, out, *opt, '--study', str(study),
                                           '--resume', '--seed', '5'))
    assert code == 2 and 'other arguments (seed)' in err
    # Resuming a finished study scores nothing new and writes the same file.
    out.unlink()
    code, text, _ = _run(capsys, _tune_args(paths, out, *opt, '--study', str(study),
                                            '--resume'))
    assert code == 0 and out.read_text() == first
    err = capsys.readouterr().err
    assert err.count('error') == 0


def test_ray_missing_is_a_clear_error(fleet, monkeypatch, capsys):
    paths, _ = fleet
    monkeypatch.setitem(sys.modules, 'ray', None)  # import ray raises ImportError
    code, _, err = _run(capsys, ['evaluate', str(paths[0]), *PARAMS, '--ray', 'auto'])
    assert code == 2
    assert err.startswith('estimator evaluate: error: --ray needs the Ray package')
    assert "pip install '.[cluster]'" in err


def test_an_unreachable_ray_head_is_a_clear_error(fleet, capsys):
    pytest.importorskip('ray', reason='ray is not installed (the cluster extra)')
    paths, _ = fleet
    code, _, err = _run(capsys, ['evaluate', str(paths[0]), *PARAMS, '--ray', '127.0.0.1:1'])
    assert code == 2
    assert err.startswith('estimator evaluate: error: cannot reach the Ray head at 127.0.0.1:1')
    code, _, err = _run(capsys, ['evaluate', str(paths[0]), *PARAMS, '--ray', 'nowhere'])
    assert code == 2 and 'not auto, local or host:port' in err


def test_the_node_imports_neither_ray_nor_optuna():
    code = ('import sys, estimator.node, estimator.cli; '
            'print(sorted(m for m in ("ray", "optuna") if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=REPO_ROOT, timeout=120, check=True).stdout
    assert out.strip() == '[]'


# --- Ray: a local instance with two workers (skipped without ray) --------------------------

@pytest.fixture(scope='module')
def ray_local():
    ray = pytest.importorskip('ray', reason='ray is not installed (the cluster extra)')
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    # The test functions below are sent by value (the workers cannot import this module).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        yield ray
    finally:
        ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
        ray.shutdown()


def test_ray_gives_the_same_table_and_tuned_file_as_the_pool(
        ray_local, fleet, tmp_path, capsys):
    paths, _ = fleet
    bags = [str(p) for p in paths]
    tables = [_run(capsys, ['evaluate', *bags, *PARAMS, '--json', *how])[1]
              for how in (['--workers', '2'], ['--ray', 'auto'])]
    assert tables[0] == tables[1] and json.loads(tables[1])['mean']['bags'] == 2
    files = []
    for how in (['--workers', '2'], ['--ray', 'auto']):
        out = tmp_path / f'tuned_{how[0][2:]}.yaml'
        code, text, _ = _run(capsys, _tune_args(paths, out, '--search', 'optuna', '--batch',
                                                '4', *how))
        assert code == 0, text
        files.append(out.read_text())
    assert 'Ray cluster (2 CPUs)' in text
    assert files[0] == files[1]
    assert ray_local.is_initialized()  # the executor did not shut down what it did not start


def test_ray_runs_the_task_of_a_killed_worker_again(ray_local, fleet, tmp_path):
    paths, _ = fleet
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    sets = [fs, fs.replaced(accel_noise=0.05)]
    marker = tmp_path / 'marker'
    tasks = [(str(marker), str(p), sets, '9d') for p in paths]
    ex = executor.RayExecutor('auto')
    got = ex.map(_score_or_die, tasks)
    assert marker.exists()  # a worker did die
    for g, p in zip(got, paths):
        np.testing.assert_array_equal(g, tune.score_sets(tune.prepare_bag(p), sets, '9d'))
    ex = executor.RayExecutor('auto', retries=0)
    with pytest.raises(executor.ExecutorError, match='failed for good'):
        ex.map(_always_die, [(1,)])
