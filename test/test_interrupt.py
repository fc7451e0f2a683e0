"""Interrupted offline jobs: real processes stopped by SIGINT, SIGTERM and SIGKILL.

``estimator replay`` and ``estimator tune`` run as subprocesses on a simulated bag long
enough to be caught mid-run (a 300-s AUV recording: a few seconds of replay); the signal is
sent once the run is writing (replay: its temporary bag exists; tune: it printed its first
line). Nothing may be left under the output name, and the exit code tells the signal.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

from conftest import BAGS_DIR, REPO_ROOT
from estimator import interrupt, simulate
from estimator.bag import BagWriter, IMU

SIM_S = 300.0


@pytest.fixture(scope='module')
def long_bag(tmp_path_factory):
    """Write a simulated AUV bag of ``SIM_S`` s (30 000 IMU messages); return its path."""
    path = tmp_path_factory.mktemp('sim') / 'auv_long'
    simulate.write_scenario_bag(simulate.auv_scenario(seed=3, duration=SIM_S), path)
    return path


def _start(args, cwd):
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env['PYTHONPATH'] = f'{REPO_ROOT}{os.pathsep}{env.get("PYTHONPATH", "")}'
    return subprocess.Popen([sys.executable, '-m', 'estimator.cli', *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc, timeout_s=60.0):
    """Return ``(stdout, stderr)`` of a process after it exits (killed after the timeout)."""
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f'still running {timeout_s:g} s after the signal; stderr:\n{err}')


def _partials(folder, name):
    return sorted(p for p in Path(folder).iterdir()
                  if p.name.startswith(interrupt.partial_prefix(name)))


def _wait_for(predicate, proc, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert proc.poll() is None, f'finished before the signal: {proc.communicate()}'
        assert time.monotonic() < deadline, 'timed out'
        time.sleep(0.02)


def _replay_until_writing(bag, tmp_path):
    proc = _start(['replay', str(bag), '--output', 'out'], tmp_path)
    # The temporary bag exists and holds its storage file: the replay is writing.
    _wait_for(lambda: any(any(p.iterdir()) for p in _partials(tmp_path, 'out')), proc)
    return proc


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_replay_stopped_by_signal_leaves_nothing(long_bag, tmp_path, sig):
    proc = _replay_until_writing(long_bag, tmp_path)
    proc.send_signal(sig)
    _, err = _finish(proc)
    assert proc.returncode == 128 + sig, err
    name = 'SIGINT' if sig == signal.SIGINT else 'SIGTERM'
    assert f'interrupted ({name})' in err and 'Traceback' not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_replay_killed_leaves_a_temporary_bag_the_next_run_removes(long_bag, tmp_path):
    proc = _replay_until_writing(long_bag, tmp_path)
    proc.send_signal(signal.SIGKILL)
    _finish(proc)
    assert proc.returncode == -signal.SIGKILL
    left = _partials(tmp_path, 'out')
    assert [p.name for p in tmp_path.iterdir()] == [left[0].name] and len(left) == 1
    killed = proc.pid
    assert left[0].name.startswith(f'.out.partial-{killed}-')
    # The next replay to the same output removes it, says so, and writes its bag.
    proc = _start(['replay', str(BAGS_DIR / 'auv_waves'), '--output', 'out'], tmp_path)
    out, err = _finish(proc, 120.0)
    assert proc.returncode == 0, err
    assert f'removed {left[0].name}' in err and f'(process {killed})' in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out']
    assert (tmp_path / 'out' / 'metadata.yaml').is_file()


def test_temporary_output_of_a_running_writer_is_kept(tmp_path):
    # A writer holds its temporary bag's lock: another run to the same output leaves it.
    with BagWriter(tmp_path / 'out') as w:
        w.add_topic('/imu/data_raw', IMU)
        (held,) = _partials(tmp_path, 'out')
        assert interrupt.stale_partials(tmp_path / 'out') == []
        assert interrupt.remove_stale_partials(tmp_path / 'out') == []
        assert held.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out']
    # One whose lock is free and whose writer is gone is stale (a dead process id).
    dead = subprocess.run([sys.executable, '-c', 'import os; print(os.getpid())'],
                          capture_output=True, text=True, check=True)
    orphan = tmp_path / f'.out.partial-{int(dead.stdout)}-x'
    orphan.mkdir()
    assert interrupt.stale_partials(tmp_path / 'out') == [(orphan, int(dead.stdout))]


def test_write_text_is_complete_or_absent(tmp_path, monkeypatch):
    target = tmp_path / 'p.yaml'
    target.write_text('old\n')
    (tmp_path / '.p.yaml.partial-abc').write_text('half')  # no writer's id, unlocked: stale

    def fail(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, 'fsync', fail)
    with pytest.raises(KeyboardInterrupt):
        interrupt.write_text(target, 'new\n')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['p.yaml']
    assert target.read_text() == 'old\n'
    monkeypatch.undo()
    interrupt.write_text(target, 'new\n')
    assert target.read_text() == 'new\n' and sorted(os.listdir(tmp_path)) == ['p.yaml']
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~interrupt._umask())


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_tune_stopped_by_signal_writes_nothing(tmp_path, sig):
    (tmp_path / 'tuned.yaml').write_text('# kept\n')
    bags = [str(BAGS_DIR / b) for b in ('auv_waves', 'seed_reference')]
    proc = _start(['tune', *bags, '--out', 'tuned.yaml',
                   '--budget', '3000', '--workers', '2'], tmp_path)
    first = proc.stdout.readline()
    assert first.startswith('tuning '), proc.communicate()
    time.sleep(0.5)  # in the search, the workers busy
    t0 = time.monotonic()
    proc.send_signal(sig)
    _, err = _finish(proc)
    assert proc.returncode == 128 + sig, err
    # The running tasks are not waited for (one takes tens of seconds at this budget).
    assert time.monotonic() - t0 < 15.0
    assert 'Traceback' not in err, err
    assert sorted(os.listdir(tmp_path)) == ['tuned.yaml']
    assert (tmp_path / 'tuned.yaml').read_text() == '# kept\n'


def test_cli_sigterm_handler_is_for_the_command_only(tmp_path, capsys):
    from estimator import cli

    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(['replay', str(tmp_path / 'missing')]) == 2
    assert signal.getsignal(signal.SIGTERM) is before
    assert 'no such bag' in capsys.readouterr().err


@pytest.mark.parametrize('ignores_sigint', [False, True])
def test_stop_process_interrupts_then_kills(ignores_sigint):
    """``stop_process``: SIGINT ends a child; one that ignores it is killed after the timeout."""
    from estimator.interrupt import stop_process

    ignore = 'signal.signal(signal.SIGINT, signal.SIG_IGN); ' if ignores_sigint else ''
    proc = subprocess.Popen([sys.executable, '-c', f'import signal, sys, time; {ignore}'
                             'print("ready", flush=True); time.sleep(60)'],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == 'ready'
    rc, killed = stop_process(proc, timeout=1.0)
    proc.stdout.close()
    assert killed is ignores_sigint
    # an uncaught KeyboardInterrupt ends Python by SIGINT itself (exit code -2)
    assert rc == (-signal.SIGKILL if ignores_sigint else -signal.SIGINT)
    assert stop_process(proc, timeout=1.0) == (rc, False)  # exited: only waited for
