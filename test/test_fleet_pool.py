"""The local pool started ahead of the work, and evaluate's per-bag settings made in the tasks."""

import gc
import json
import os
from pathlib import Path
import platform
import resource
import subprocess
import sys

import numpy as np
import pytest

from estimator import cli, evaluate, executor, malloc, replay, simulate
from estimator.params import load_settings


def _auv_bag(path, seed):
    """Write a short simulated AUV bag (its metadata declares NED) at ``path``."""
    simulate.write_scenario_bag(simulate.auv_scenario(seed=seed, duration=8.0), path)
    return str(path)


@pytest.fixture(scope='module')
def ned_bags(tmp_path_factory):
    """Two short simulated AUV bags whose metadata declares the NED world frame."""
    root = tmp_path_factory.mktemp('fleet_pool')
    return [_auv_bag(root / f'auv{seed}', seed) for seed in (3, 4)]


def _worker_state():
    return os.getpid(), gc.get_freeze_count()


def test_start_forks_the_workers_before_the_first_task():
    one = executor.LocalExecutor(1)
    one.start()
    assert one._pool is None  # one worker: the calling process, no pool
    pool = executor.LocalExecutor(2)
    try:
        pool.start()
        started = set(pool._pool._processes)
        assert len(started) == 2
        assert gc.get_freeze_count() == 0  # the calling process's objects are not left frozen
        got = pool.map(_worker_state, [()] * 6)
        assert {pid for pid, _ in got} <= started  # the tasks ran in the started processes
        assert all(frozen > 0 for _, frozen in got)  # what they inherited is out of the gc
        pool.start()  # started already: the same processes
        assert set(pool._pool._processes) == started
    finally:
        pool.close()


def _rows(capsys, argv):
    assert cli.main(argv) == 0
    return json.loads(capsys.readouterr().out)['bags']


def _faults_of_repeated_tasks():
    """Allocate, touch and free arrays of 1-20 MiB three times; return the later faults."""
    faults = []
    for _ in range(3):
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        arrays = [np.ones(n // 8) for n in (1 << 20, 3 << 20, 9 << 20, 20 << 20)]
        del arrays
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    return faults[1:]


@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='mallopt is a glibc call')
def test_pool_workers_keep_freed_memory_for_the_next_task():
    """A task's freed arrays are not faulted in again by the next (glibc's defaults: 1800)."""
    pool = executor.LocalExecutor(2)
    try:
        for later in pool.map(_faults_of_repeated_tasks, [()] * 2):
            # 32 MiB of arrays a task: 8192 pages if they were fresh; a few for Python's objects
            assert max(later) < 200, later
    finally:
        pool.close()


def test_the_estimator_command_keeps_freed_memory(monkeypatch, tmp_path, capsys):
    """The command sets the thresholds first; a caller passing arguments keeps its malloc."""
    calls = []
    monkeypatch.setattr(malloc, 'keep_freed_memory', lambda: calls.append(1) or True)
    assert cli.main(['evaluate', str(tmp_path / 'missing')]) == 2
    assert calls == []
    monkeypatch.setattr(sys, 'argv', ['estimator', 'evaluate', str(tmp_path / 'missing')])
    assert cli.main() == 2
    assert calls == [1]
    capsys.readouterr()


@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='mallopt is a glibc call')
def test_keep_freed_memory_takes_the_settings():
    code = 'from estimator import malloc; print(malloc.keep_freed_memory())'
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == 'True'


def test_evaluate_makes_each_bags_settings_in_its_task(ned_bags, capsys):
    fs, ns = load_settings([])
    assert fs.world_frame == 'enu'  # the default; the bags declare ned
    declared = [replay.settings_for_bag(b)[:2] for b in ned_bags]
    assert {f.world_frame for f, _ in declared} == {'ned'}
    want = evaluate.evaluate(ned_bags, fs, ns, per_bag=declared)
    default = evaluate.evaluate(ned_bags, fs, ns)
    assert [r['rmse_deg'] for r in want] != [r['rmse_deg'] for r in default]
    for workers in ('1', '2'):
        assert _rows(capsys, ['evaluate', *ned_bags, '--json', '--workers', workers]) == want
    # A world frame set by the parameters wins over the bag's, in the task as before.
    assert _rows(capsys, ['evaluate', *ned_bags, '--json', '--workers', '2',
                          '-p', 'world_frame:=enu']) == default
